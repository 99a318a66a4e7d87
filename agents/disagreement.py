"""Disagreement-point evolution (SPEC §4).

    beta <- beta - mu (beta - psi)      if beta >= psi
    beta <- psi + margin                otherwise,  margin = max(eps_abs, eps_rel |psi|)

The paper's literal second branch lands beta on the boundary `beta = psi`, where the
next bargain has an empty interior; the margin keeps it non-empty.
"""

from __future__ import annotations


def update_beta(beta: float, psi: float, mu: float, eps_rel: float, eps_abs: float) -> float:
    if beta >= psi:
        return beta - mu * (beta - psi)
    return psi + max(eps_abs, eps_rel * abs(psi))


def initial_beta(psi_dec: float, rho: float, eps_abs: float) -> float:
    """`beta(0) = (1 + rho) psi(u_dec) + eps_abs`."""
    return (1.0 + rho) * psi_dec + eps_abs
