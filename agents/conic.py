"""Clarabel adapter: the log bargaining problem as a conic program (SPEC §3).

    max_z  sum_k lam_k log(beta_k - kappa_k(z))   s.t.  G z <= h

with `kappa_k(z) = |R_k z + d_k|^2 + c_k + mu_k |E_k z + e_k|_1` (see `costs.LsqCost`).
Epigraph form over `x = [z, s, t, l]`:

    max sum_k lam_k s_k
    (s_k, 1, t_k) in K_exp                       i.e. s_k <= log t_k
    |R_k z + d_k|^2 <= beta_k - c_k - t_k - mu_k sum l_k    (as a second-order cone,
                                                             R_k reduced to its thin QR)
    -l_k <= E_k z + e_k <= l_k,  G z <= h

The quadratic constraint `|a|^2 <= q` is the cone `|((q-1)/2, a)| <= (q+1)/2`.

Scaling: near convergence every cost tends to zero, and the betas of one problem can
differ by orders of magnitude. Each term k is divided by its own `S_k = beta_k` (this adds
`log S_k` to the objective and changes nothing else), and the decision is posed in
`z' = z / sigma` with `sigma = sqrt(max_k S_k)`, so the solver sees numbers of order one
however small the costs become. The structure (sparsity, cones) is built once per set of
terms; each step rescales the values in place and replaces the right-hand side.
"""

from __future__ import annotations

from dataclasses import dataclass

import clarabel
import numpy as np
import scipy.sparse as sp

from .costs import Bounds, LsqCost


class SolverError(RuntimeError):
    """The conic solver failed (a panic, a numerical error); never a crash upstream."""


@dataclass(frozen=True)
class BargainResult:
    """Outcome of one bargaining solve. `status` is `solved`, `infeasible` (the log's
    domain is empty: some beta_k <= min kappa_k) or `failed`."""

    status: str
    z: np.ndarray | None
    objective: float
    solve_s: float  # the solver's own time (Clarabel's report), no Python overhead
    iterations: int
    detail: str = ""

    @property
    def found(self) -> bool:
        return self.status == "solved"


# Bounds far outside the scaled problem (|u| <= 30 when the costs are 1e-11) are capped at
# this distance in scaled units: the interior-point method stalls on such ranges. When
# the cap might matter (an infeasible answer, or a solution near a capped bound) and the
# log's domain does not provably lie inside the capped bounds, the problem is solved again
# without the cap.
BOUND_CAP = 1e4

_SOLVED = {clarabel.SolverStatus.Solved, clarabel.SolverStatus.AlmostSolved}
_INFEASIBLE = {clarabel.SolverStatus.PrimalInfeasible, clarabel.SolverStatus.AlmostPrimalInfeasible}


class BargainProgram:
    """A bargaining conic program whose structure is fixed by the terms' `R`, `E` and
    the bound matrix `G`; `solve` takes the step's numbers."""

    def __init__(self, terms: list[LsqCost], weights: np.ndarray, bounds: Bounds):
        self.n = terms[0].R.shape[1]
        self.K = len(terms)
        self.weights = np.asarray(weights, dtype=float)
        self._G = bounds.G
        self._l_sizes = [t.E.shape[0] if t.lam > 0 else 0 for t in terms]
        # |R z + d|^2 = |T z + Q'd|^2 + |d - Q Q'd|^2 with R = Q T (thin QR): the cone of a
        # term needs rank(R) + 2 rows, not one per predicted state (62 -> 7 at Np = 20)
        self._qr = [np.linalg.qr(t.R, mode="reduced") if t.R.shape[0] > t.R.shape[1] else None for t in terms]
        # for the cap test: |g . T^-1 w| <= |w| |T^-T g| for each bound row g and term
        self._row_gain = [_row_gain(qr[1], self._G) if qr is not None else None for qr in self._qr]
        self._build(terms)
        self._solver: clarabel.DefaultSolver | None = None

    # layout of x = [z, s, t, l]
    def _s(self, k: int) -> int:
        return self.n + k

    def _t(self, k: int) -> int:
        return self.n + self.K + k

    def _l(self, k: int) -> slice:
        start = self.n + 2 * self.K + sum(self._l_sizes[:k])
        return slice(start, start + self._l_sizes[k])

    def _build(self, terms: list[LsqCost]) -> None:
        n, K = self.n, self.K
        nx = n + 2 * K + sum(self._l_sizes)
        # dense row blocks with, per entry, how it scales: 0 constant, 1 the residual
        # R_k (x sigma / sqrt(S_k)), 2 the L1 weight of term k (x sigma / S_k)
        blocks, kinds, owners = [], [], []

        def add(blk, kind=None, owner=None):
            blocks.append(blk)
            kinds.append(np.zeros_like(blk, dtype=int) if kind is None else kind)
            owners.append(np.zeros_like(blk, dtype=int) if owner is None else owner)

        Gb = np.zeros((self._G.shape[0], nx))
        Gb[:, :n] = self._G
        add(Gb)
        n_nonneg = self._G.shape[0]
        for k, t in enumerate(terms):
            p = self._l_sizes[k]
            if not p:
                continue
            blk = np.zeros((2 * p, nx))
            blk[:p, :n] = t.E
            blk[p:, :n] = -t.E
            blk[:p, self._l(k)] = -np.eye(p)
            blk[p:, self._l(k)] = -np.eye(p)
            add(blk)
            n_nonneg += 2 * p
        cones: list = [clarabel.NonnegativeConeT(n_nonneg)]
        for k in range(K):
            blk = np.zeros((3, nx))
            blk[0, self._s(k)] = -1.0
            blk[2, self._t(k)] = -1.0
            add(blk)
            cones.append(clarabel.ExponentialConeT())
        for k, t in enumerate(terms):
            Rk = t.R if self._qr[k] is None else self._qr[k][1]
            m = Rk.shape[0]
            blk = np.zeros((2 + m, nx))
            kind = np.zeros((2 + m, nx), dtype=int)
            blk[0:2, self._t(k)] = 0.5
            blk[2:, :n] = -Rk
            kind[2:, :n] = 1
            if self._l_sizes[k]:
                blk[0:2, self._l(k)] = 0.5 * t.lam
                kind[0:2, self._l(k)] = 2
            add(blk, kind, np.full((2 + m, nx), k))
            cones.append(clarabel.SecondOrderConeT(2 + m))
        F, Kd, Ow = np.vstack(blocks), np.vstack(kinds), np.vstack(owners)
        rows, cols = np.nonzero(F)
        A = sp.csc_matrix((np.ones(rows.size), (rows, cols)), shape=F.shape)
        A.sort_indices()
        r_idx, c_idx = _csc_positions(A)
        self._base = F[r_idx, c_idx]
        self._kind = Kd[r_idx, c_idx]
        self._owner = Ow[r_idx, c_idx]
        self._A_pattern = A
        self._cones = cones
        self._m = F.shape[0]
        self._nx = nx
        self._q = np.zeros(nx)
        self._q[n : n + K] = -self.weights

    def _values(self, sigma: float, S: np.ndarray) -> np.ndarray:
        factor = np.stack([np.ones(self.K), sigma / np.sqrt(S), sigma / S])
        return self._base * factor[self._kind, self._owner]

    def _rhs(self, terms, betas, bounds: Bounds, sigma: float, S: np.ndarray, cap: float) -> np.ndarray:
        b = np.zeros(self._m)
        b[: self._G.shape[0]] = np.minimum(bounds.h / sigma, cap)
        row = self._G.shape[0]
        for k, t in enumerate(terms):
            p = self._l_sizes[k]
            if p:
                b[row : row + p] = -t.e / sigma
                b[row + p : row + 2 * p] = t.e / sigma
                row += 2 * p
        for k in range(self.K):
            b[row + 1] = 1.0
            row += 3
        for k, (d, c) in enumerate(self._reduced(terms)):
            slack = (betas[k] - c) / S[k]
            b[row] = (slack + 1.0) / 2.0
            b[row + 1] = (slack - 1.0) / 2.0
            b[row + 2 : row + 2 + d.size] = d / np.sqrt(S[k])
            row += 2 + d.size
        return b

    def _reduced(self, terms: list[LsqCost]) -> list[tuple[np.ndarray, float]]:
        """Each term's `(d, c)` with R reduced to its thin QR: `|R z + d|^2 + c` equals
        `|T z + Q'd|^2 + c + |d - Q Q'd|^2` (the part of d no z can reach)."""
        out = []
        for t, qr in zip(terms, self._qr):
            if qr is None:
                out.append((t.d, t.c))
            else:
                d = qr[0].T @ t.d
                out.append((d, t.c + float(np.sum((t.d - qr[0] @ d) ** 2))))
        return out

    def _cap_inactive(self, terms, betas: np.ndarray, bounds: Bounds, sigma: float) -> bool:
        """True when the log's domain provably lies inside the capped bounds, so that the
        capped problem is the problem. Any point of the domain has, for every term k,
        `|T_k z + e_k| < r_k = sqrt(beta_k - c_k)`: z lies in an ellipsoid centred at
        `-T_k^-1 e_k`, on which `g . z <= g . centre + r_k |T_k^-T g|` for each bound row g."""
        capped = bounds.h / sigma > BOUND_CAP
        reach = np.full(self._G.shape[0], np.inf)
        for k, (e, c) in enumerate(self._reduced(terms)):
            if self._row_gain[k] is None:
                continue
            r2 = betas[k] - c
            if r2 <= 0:
                return True  # the domain is empty whatever the bounds
            centre = -np.linalg.solve(self._qr[k][1], e)
            reach = np.minimum(reach, self._G @ centre + np.sqrt(r2) * self._row_gain[k])
        return bool(np.all(reach[capped] / sigma <= BOUND_CAP))

    def solve(self, terms: list[LsqCost], betas: np.ndarray, bounds: Bounds) -> BargainResult:
        betas = np.asarray(betas, dtype=float)
        S = np.maximum(np.abs(betas), 1e-300)
        sigma = float(np.sqrt(np.max(S)))
        values = self._values(sigma, S)
        res = self._solve(terms, betas, bounds, sigma, S, values, BOUND_CAP)
        near_cap = res.z is not None and np.any(bounds.G @ res.z / sigma > 0.5 * BOUND_CAP)
        if np.any(bounds.h / sigma > BOUND_CAP) and (
            res.status == "failed"
            or ((near_cap or res.status == "infeasible") and not self._cap_inactive(terms, betas, bounds, sigma))
        ):
            res = self._solve(terms, betas, bounds, sigma, S, values, np.inf)  # the cap may matter
        return res

    def _solve(self, terms, betas, bounds, sigma, S, values, cap) -> BargainResult:
        reused = self._solver is not None
        res = self._solve_once(terms, betas, bounds, sigma, S, values, cap)
        if reused and (res.status == "failed" or res.detail.startswith("stalled")):
            # a solver updated in place now and then stalls where a fresh one does not
            # (seen: 0.04 short of the optimum in log units); one more try from scratch
            self._solver = None
            again = self._solve_once(terms, betas, bounds, sigma, S, values, cap)
            if res.status == "failed" or (again.found and again.objective >= res.objective):
                res = again  # (a stalled iterate inside the domain proves a bargain exists)
        return res

    def _solve_once(self, terms, betas, bounds, sigma, S, values, cap) -> BargainResult:
        b = self._rhs(terms, betas, bounds, sigma, S, cap)
        try:
            if self._solver is None:
                A = self._A_pattern.copy()
                A.data = values
                settings = clarabel.DefaultSettings()
                settings.verbose = False
                settings.presolve_enable = False
                P = sp.csc_matrix((self._nx, self._nx))
                self._solver = clarabel.DefaultSolver(P, self._q, A, b, self._cones, settings)
            else:
                self._solver.update(A=values, b=b)
            sol = self._solver.solve()
        except (KeyboardInterrupt, SystemExit):
            raise
        except BaseException as exn:  # a Rust panic surfaces as BaseException
            self._solver = None
            return BargainResult("failed", None, float("nan"), 0.0, 0, repr(exn))
        elapsed = float(sol.solve_time)
        status = sol.status
        if status in _INFEASIBLE:
            return BargainResult("infeasible", None, float("nan"), elapsed, sol.iterations, str(status))
        z = np.asarray(sol.x[: self.n]) * sigma
        kappas = np.array([t.value(z) for t in terms]) if np.all(np.isfinite(z)) else None
        inside = kappas is not None and bool(np.all(kappas < betas))
        if inside:
            # Solved, or a stalled solve (InsufficientProgress near the round-off floor)
            # whose iterate is strictly inside the log's domain: a valid bargain.
            obj = float(self.weights @ np.log(betas - kappas))
            detail = "" if status in _SOLVED else f"stalled: {status}"
            return BargainResult("solved", z, obj, elapsed, sol.iterations, detail)
        if status in _SOLVED:
            return BargainResult("infeasible", z, float("nan"), elapsed, sol.iterations, "boundary")
        return BargainResult("failed", None, float("nan"), elapsed, sol.iterations, str(status))


def _row_gain(T: np.ndarray, G: np.ndarray) -> np.ndarray | None:
    """`|T^-T g|` for every row g of G (None when T is singular: no bound from it)."""
    if T.shape[0] != T.shape[1] or abs(np.linalg.det(T)) < 1e-300 or np.linalg.cond(T) > 1e12:
        return None
    return np.linalg.norm(np.linalg.solve(T.T, G.T), axis=0)


def _csc_positions(A: sp.csc_matrix) -> tuple[np.ndarray, np.ndarray]:
    cols = np.repeat(np.arange(A.shape[1]), np.diff(A.indptr))
    return A.indices.copy(), cols
