"""The certificate of an answer to the controllers' convex programs (SPEC §3;
`agents.exact` poses them and finishes the answer).

`kkt_residual` is the largest of the stationarity, primal, complementarity and dual-sign
residuals, each relative to the floating-point size of the numbers it is made of
(`|A||x| + |b|` for a constraint, the sum of the magnitudes of the gradient's terms for
stationarity); at most `CERTIFIED` certifies an optimum. A constraint whose size is below
`ROW_FLOOR` of the program's largest is measured against that floor instead: a row tight
at `b = 0` with the moves it reads at zero (a vehicle at its speed bound, standing still)
has no size of its own, and its round-off (1e-17) would otherwise read as a relative gap
of 1.
"""

from __future__ import annotations

import numpy as np

from .exact import _TINY, Finish, Lifted

CERTIFIED = 1e-9  # a KKT residual at most this (relative) certifies an optimum
ROW_FLOOR = 1e-7  # a constraint's size, relative to the program's largest, below which the largest's share counts


def kkt_residual(obj, lifted: Lifted, b: np.ndarray, fin: Finish) -> float:
    """The certificate's residual at `fin.x` with `fin.multipliers` (see the module doc);
    infinite outside the objective's domain."""
    x, lam = fin.x, fin.multipliers
    A, aA = lifted.A, lifted.abs_A
    g, _, size = obj.derivatives(x, full=True)
    if g is None:
        return np.inf  # outside the log's domain
    rows = aA @ np.abs(x) + np.abs(b)
    rows = np.maximum(rows, max(ROW_FLOOR * float(rows.max(initial=0.0)), _TINY))
    gap = (A @ x - b) / rows
    primal = max(float(gap.max(initial=0.0)), 0.0)
    if not lam.any():  # no multiplier: stationarity is the gradient alone
        smax = max(float(size.max()), _TINY)
        stat = np.abs(g) / np.maximum(size, 1e-14 * smax)
        return max(float(stat.max(initial=0.0)), primal)
    scale = size + aA.T @ np.abs(lam)
    smax = max(float(scale.max()), _TINY)
    stat = np.abs(g + A.T @ lam) / np.maximum(scale, 1e-14 * smax)
    on = lam != 0
    compl = float(np.abs(gap[on]).max(initial=0.0))
    dual = max(float((-lam * lifted.row_norm).max(initial=0.0)) / smax, 0.0)
    return max(float(stat.max(initial=0.0)), primal, compl, dual)
