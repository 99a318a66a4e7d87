"""An independent KKT check of a decision, written from the optimality conditions alone:
it sees only the problem (the costs, the bounds, the betas) and the answer z, and finds
its own multipliers (non-negative least squares on the rows tight at z). It shares no
code with `coopcruise.agents.exact`. Smooth costs only (no L1 term)."""

from __future__ import annotations

import numpy as np
from scipy.optimize import nnls


def gradient_and_size(terms, z, weights, betas=None):
    """The objective's gradient at z, and the floating-point size of its pieces:
    `sum w_k grad kappa_k` (QP) or `sum w_k grad kappa_k / (beta_k - kappa_k)` (bargain)."""
    g = np.zeros(z.size)
    size = np.zeros(z.size)
    for k, t in enumerate(terms):
        assert t.lam == 0, "smooth costs only"
        r = t.R @ z + t.d
        gk = 2.0 * t.R.T @ r
        sk = 2.0 * np.abs(t.R).T @ (np.abs(t.R) @ np.abs(z) + np.abs(t.d))
        if betas is None:
            g += weights[k] * gk
            size += weights[k] * sk
        else:
            kap = float(r @ r) + t.c
            s = betas[k] - kap
            assert s > 0, f"term {k} outside the log's domain: beta - kappa = {s:.3g}"
            g += weights[k] * gk / s
            size += weights[k] * (sk / s + np.abs(gk) * (abs(betas[k]) + abs(kap)) / s**2)
    return g, size


def kkt_violation(terms, bounds, z, weights=None, betas=None) -> float:
    """Largest relative violation of the KKT conditions at z: primal feasibility
    (relative to |G||z| + |h|) and stationarity with the best non-negative multipliers on
    the rows tight at z (relative to the size of the gradient's pieces)."""
    weights = np.ones(len(terms)) if weights is None else np.asarray(weights, dtype=float)
    G, h = bounds.G, bounds.h
    rows = np.abs(G) @ np.abs(z) + np.abs(h)
    gap = (G @ z - h) / rows
    primal = max(0.0, float(gap.max()))
    tight = np.nonzero(gap >= -1e-9)[0]
    g, size = gradient_and_size(terms, z, weights, betas)
    if tight.size:
        lam, _ = nnls(G[tight].T, -g, maxiter=2000)
        resid = g + G[tight].T @ lam
        size = size + np.abs(G[tight]).T @ lam
    else:
        resid = g
    stat = float(np.max(np.abs(resid) / np.maximum(size, 1e-14 * size.max())))
    return max(primal, stat)
