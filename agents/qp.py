"""qpsolvers adapter for the quadratic baselines (SPEC §3).

    min_z  sum_k kappa_k(z)   s.t.  G z <= h

with the L1 terms in epigraph form (slacks `l`, `-l <= E z + e <= l`). The Hessian
`2 sum R_k' R_k` depends only on the structure, so it is formed once per program.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import qpsolvers
import scipy.sparse as sp

from .costs import Bounds, LsqCost

QP_SOLVER = "clarabel"


@dataclass(frozen=True)
class QPResult:
    found: bool
    z: np.ndarray | None
    objective: float
    detail: str = ""


class QuadProgram:
    def __init__(self, terms: list[LsqCost], bounds: Bounds, solver: str = QP_SOLVER):
        self.n = terms[0].R.shape[1]
        self.solver = solver
        self._p = [t.E.shape[0] if t.lam > 0 else 0 for t in terms]
        n_l = sum(self._p)
        H = sum(2.0 * t.R.T @ t.R for t in terms)
        P = np.zeros((self.n + n_l, self.n + n_l))
        P[: self.n, : self.n] = H
        self._P = sp.csc_matrix(P)
        rows = [np.hstack([bounds.G, np.zeros((bounds.G.shape[0], n_l))])]
        off = self.n
        for t, p in zip(terms, self._p):
            if not p:
                continue
            blk = np.zeros((2 * p, self.n + n_l))
            blk[:p, : self.n] = t.E
            blk[p:, : self.n] = -t.E
            blk[:p, off : off + p] = -np.eye(p)
            blk[p:, off : off + p] = -np.eye(p)
            rows.append(blk)
            off += p
        self._Gfull = sp.csc_matrix(np.vstack(rows))

    def solve(self, terms: list[LsqCost], bounds: Bounds) -> QPResult:
        q = np.zeros(self._P.shape[0])
        q[: self.n] = sum(2.0 * t.R.T @ t.d for t in terms)
        h_parts = [bounds.h]
        off = self.n
        for t, p in zip(terms, self._p):
            if p:
                q[off : off + p] = t.lam
                h_parts += [-t.e, t.e]
                off += p
        h = np.concatenate(h_parts)
        try:
            problem = qpsolvers.Problem(self._P, q, self._Gfull, h)
            sol = qpsolvers.solve_problem(problem, solver=self.solver)
        except (KeyboardInterrupt, SystemExit):
            raise
        except BaseException as exn:  # backend errors and panics become a result
            return QPResult(False, None, float("nan"), repr(exn))
        if not sol.found or sol.x is None:
            return QPResult(False, None, float("nan"), "not found")
        z = np.asarray(sol.x[: self.n])
        return QPResult(True, z, float(sum(t.value(z) for t in terms)))
