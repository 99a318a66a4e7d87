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

from dataclasses import dataclass, replace

import clarabel
import numpy as np
import scipy.sparse as sp

from .costs import Bounds, LsqCost
from .exact import CERTIFIED, Costs, Lifted, NashProduct, Outcome, active_set, guess_active, kkt_residual
from .qp import QuadProgram


@dataclass(frozen=True)
class BargainResult:
    """Outcome of one bargaining solve: OPTIMAL (z certified by its KKT residual),
    INFEASIBLE (no point has every `kappa_k < beta_k`, shown by the exact test in
    `detail`), or FAILED (neither could be shown). `finished`: Clarabel's own point was
    not certified and the active-set finish (or the phase-one search) was needed."""

    outcome: Outcome
    z: np.ndarray | None
    objective: float
    residual: float = np.inf
    finished: bool = False
    detail: str = ""

    @property
    def found(self) -> bool:
        return self.outcome is Outcome.OPTIMAL


# Bounds far outside the scaled problem (|u| <= 30 when the costs are 1e-11) are capped at
# this distance in scaled units for Clarabel: the interior-point method stalls on such
# ranges. The cap never changes the answer: the finish works on the true bounds, and a
# capped point is inside them.
BOUND_CAP = 1e4

_SOLVED = {clarabel.SolverStatus.Solved, clarabel.SolverStatus.AlmostSolved}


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
        self._build(terms)
        self._solver: clarabel.DefaultSolver | None = None
        self.L = Lifted(terms, bounds.G)
        self._qp: QuadProgram | None = None  # the phase-one test's weighted QPs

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

    def solve(self, terms: list[LsqCost], betas: np.ndarray, bounds: Bounds, warm: np.ndarray | None = None) -> BargainResult:
        """The certified bargain, or a certified empty domain (see the module doc).
        `warm` (free moves, e.g. the previous plan's, shifted) is where the finish starts
        if it lies in the log's domain and the bounds; Clarabel runs only otherwise, or
        when that finish does not certify."""
        betas = np.asarray(betas, dtype=float)
        L = self.L
        nash = NashProduct(Costs(L, terms), self.weights, betas)
        b = L.b(terms, bounds)
        start = None
        costs = nash.costs
        for z0 in (warm, costs.centre(1.0 / np.abs(betas))):
            if z0 is None:
                continue
            x0 = L.lift(terms, np.asarray(z0, dtype=float))
            if np.all(L.A @ x0 <= b):
                start = x0
                if nash.in_domain(x0):
                    got = self._finish(nash, b, x0)
                    if got.found:
                        return got
        # neither start lies in the domain (or finished): decide feasibility exactly
        verdict = self._phase_one(terms, betas, bounds, nash, b, start)
        if not isinstance(verdict, BargainResult):
            got = self._finish(nash, b, verdict)
            if got.found:
                return replace(got, finished=True)
        elif verdict.outcome is Outcome.INFEASIBLE:
            return verdict
        # the phase one was undecided, or its point did not finish: Clarabel's point
        z, how = self._clarabel(terms, betas, bounds)
        if z is not None:
            x0 = L.lift(terms, z)
            if nash.in_domain(x0):
                got = self._finish(nash, b, x0)
                if got.found:
                    return replace(got, finished=True)
        return BargainResult(Outcome.FAILED, None, float("nan"), detail=f"Clarabel {how}; phase one: {verdict.detail if isinstance(verdict, BargainResult) else 'interior point did not finish'}")

    def _finish(self, nash: NashProduct, b: np.ndarray, x0: np.ndarray) -> BargainResult:
        L = self.L
        fin = active_set(nash, L.A, b, x0, guess_active(L.A, L.abs_A, b, x0))
        res = kkt_residual(nash, L, b, fin)
        if res > CERTIFIED:
            return BargainResult(Outcome.FAILED, None, float("nan"), res, True,
                                 f"finish: KKT residual {res:.2e} after {fin.iterations} iterations")
        z = fin.x[: self.n].copy()
        return BargainResult(Outcome.OPTIMAL, z, -nash.value(fin.x), res, fin.changed)

    def _phase_one(self, terms, betas, bounds, nash: NashProduct, b, start):
        """Is there a point inside the bounds with every `kappa_k < beta_k`? With
        `v_k = (kappa_k - beta_k) / beta_k` and `g(theta) = min_bounds sum theta_k v_k`
        (theta on the simplex), the answer is no exactly when some `g(theta) > 0`
        (`max_theta g = min_x max_k v_k` for these convex costs). The exact test tries
        each `theta = e_k` (one cost alone cannot get below its beta), then searches
        theta. Returns an interior point, or the INFEASIBLE/FAILED result."""
        K, L = len(terms), self.L
        S = np.abs(betas)
        qp = self._qp or QuadProgram(terms, bounds)
        self._qp = qp
        worst = -np.inf

        def trial(theta, warm):
            r = qp.solve(terms, bounds, weights=theta / S, warm=warm)
            if not r.found:
                return r, None, None
            v = (np.array([t.value(r.z) for t in terms]) - betas) / S
            return r, v, float(theta @ v)

        x = None if start is None else start[: self.n]
        for k in range(K):
            theta = np.zeros(K)
            theta[k] = 1.0
            r, v, g = trial(theta, x)
            if v is None:
                return BargainResult(Outcome.FAILED, None, float("nan"), detail=f"phase one: {r.detail}")
            if g >= 0:
                return BargainResult(Outcome.INFEASIBLE, None, float("nan"), detail=(
                    f"term {k}: beta {betas[k]:.6g} <= min kappa {betas[k] + g * S[k]:.6g}"))
            if np.all(v < 0):
                return r.x
            x = r.z
            worst = max(worst, g)
        # every cost alone can get below its beta, not all at once at their minimisers
        theta = np.full(K, 1.0 / K)
        lo, hi = 0.0, 1.0
        for it in range(100):
            r, v, g = trial(theta, x)
            if v is None:
                break
            if np.all(v < 0):
                return L.lift(terms, r.z)
            worst = max(worst, g)
            if g > 0:
                return BargainResult(Outcome.INFEASIBLE, None, float("nan"), detail=(
                    f"weights {np.round(theta, 6).tolist()}: min over the bounds of "
                    f"sum theta_k (kappa_k - beta_k) / beta_k = {g:.3g} > 0"))
            x = r.z
            if K == 2:  # bisection on g'(theta_1) = v_1 - v_0 (Danskin)
                if v[1] > v[0]:
                    lo = theta[1]
                else:
                    hi = theta[1]
                t1 = 0.5 * (lo + hi)
                theta = np.array([1.0 - t1, t1])
            else:  # mirror ascent on the simplex
                theta = theta * np.exp(v / max(float(np.max(np.abs(v))), 1e-300) / np.sqrt(it + 1))
                theta /= theta.sum()
        if worst >= -CERTIFIED:
            return BargainResult(Outcome.INFEASIBLE, None, float("nan"), detail=(
                f"no interior: min_x max_k (kappa_k - beta_k) / beta_k = {worst:.2e} to within {CERTIFIED:g}"))
        return BargainResult(Outcome.FAILED, None, float("nan"), detail="phase one: undecided")

    def _clarabel(self, terms, betas, bounds) -> tuple[np.ndarray | None, str]:
        """Clarabel on the scaled program: its z (or None) and how it ended."""
        S = np.maximum(np.abs(betas), 1e-300)
        sigma = float(np.sqrt(np.max(S)))
        values = self._values(sigma, S)
        b = self._rhs(terms, betas, bounds, sigma, S, BOUND_CAP)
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
            return None, repr(exn)
        z = np.asarray(sol.x[: self.n]) * sigma
        how = "solved" if sol.status in _SOLVED else str(sol.status)
        return (z if np.all(np.isfinite(z)) else None), how


def _csc_positions(A: sp.csc_matrix) -> tuple[np.ndarray, np.ndarray]:
    cols = np.repeat(np.arange(A.shape[1]), np.diff(A.indptr))
    return A.indices.copy(), cols
