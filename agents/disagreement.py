"""Disagreement-point evolution (SPEC §4).

    beta <- max(beta - mu (beta - psi), psi + floor)   if beta >= psi
    beta <- psi + margin                               otherwise,  margin = max(eps_abs, eps_rel |psi|)

The paper's literal second branch lands beta on the boundary `beta = psi`, where the
next bargain has an empty interior; the margin keeps it non-empty. The floor,
`BETA_FLOOR` of the run's cost scale, keeps the first branch's geometric approach to psi
from reaching the bottom of the floating-point range: at steady state psi tends to zero
with beta, and after about six minutes of a paper preset beta was 1e-308, the bargain's
slack below what a float holds, and its certificate undefined. At 1e-100 of the scale the
floor holds only after some two minutes of agreement, far past any figure of a run.
"""

from __future__ import annotations


BETA_FLOOR = 1e-100  # of the run's cost scale: the least by which beta stays above psi


def update_beta(beta: float, psi: float, mu: float, eps_rel: float, eps_abs: float, scale: float = 1.0) -> float:
    """The next disagreement point; `scale`: the run's cost scale (the floor's unit)."""
    if beta >= psi:
        return max(beta - mu * (beta - psi), psi + BETA_FLOOR * scale)
    return psi + max(eps_abs, eps_rel * abs(psi))


def initial_beta(psi_dec: float, rho: float, eps_abs: float) -> float:
    """`beta(0) = (1 + rho) psi(u_dec) + eps_abs`."""
    return (1.0 + rho) * psi_dec + eps_abs
