"""The bargaining solve (SPEC §3): exact, certified, Clarabel as the last resort.

    max_z  sum_k lam_k log(beta_k - kappa_k(z))   s.t.  G z <= h

with `kappa_k(z) = |R_k z + d_k|^2 + c_k + mu_k |E_k z + e_k|_1` (see `costs.LsqCost`).
`solve` finishes with the active-set method of `exact` from the previous plan shifted or
the costs' centre when either lies in the log's domain (most steps: Newton on the log);
otherwise the exact phase-one test decides whether the domain is empty, or gives the
interior point to start from; Clarabel's conic program is the last resort. Every answer
is certified by its KKT residual, or is a proof of infeasibility.

Clarabel's program, in epigraph form over `x = [z, s, t, l]`:

    max sum_k lam_k s_k
    (s_k, 1, t_k) in K_exp                       i.e. s_k <= log t_k
    |R_k z + d_k|^2 <= beta_k - c_k - t_k - mu_k sum l_k    (as a second-order cone,
                                                             R_k reduced to its thin QR)
    -l_k <= E_k z + e_k <= l_k,  G z <= h

The quadratic constraint `|a|^2 <= q` is the cone `|((q-1)/2, a)| <= (q+1)/2`. Each term k
is divided by its own `S_k = beta_k` and the decision posed in `z' = z / sigma` with
`sigma = sqrt(max_k S_k)`, so the solver sees numbers of order one however small the
costs become. The structure is built once per set of terms; each step rescales the
values in place and replaces the right-hand side.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from .costs import Bounds, LsqCost
from .certificate import CERTIFIED, kkt_residual
from .exact import Costs, Lifted, NashProduct, Outcome, finish, without_raising
from .qp import QPResult, QuadProgram


@dataclass(frozen=True)
class BargainResult:
    """Outcome of one bargaining solve: OPTIMAL (z certified by its KKT residual),
    INFEASIBLE (no point has every `kappa_k < beta_k`, shown by the exact test in
    `detail`), or FAILED (neither could be shown). `finished`: more than Newton steps
    from the start was needed (the active set changed, or the phase-one test or Clarabel
    ran)."""

    outcome: Outcome
    z: np.ndarray | None
    objective: float
    residual: float = np.inf
    finished: bool = False
    detail: str = ""
    first_alone: QPResult | None = None  # INFEASIBLE: term 0's certified minimum over the bounds, where the test solved it

    @property
    def found(self) -> bool:
        return self.outcome is Outcome.OPTIMAL


# Bounds far outside the scaled problem (|u| <= 30 when the costs are 1e-11) are capped at
# this distance in scaled units for Clarabel: the interior-point method stalls on such
# ranges. The cap never changes the answer: the finish works on the true bounds, and a
# capped point is inside them.
BOUND_CAP = 1e4


class BargainProgram:
    """A bargaining conic program whose structure is fixed by the terms' `R`, `E` and
    the bound matrix `G`; `solve` takes the step's numbers."""

    def __init__(self, terms: list[LsqCost], weights: np.ndarray, bounds: Bounds):
        self.n = terms[0].R.shape[1]
        self.K = len(terms)
        self.weights = np.asarray(weights, dtype=float)
        self.L = Lifted(terms, bounds.G)  # the layout [z, l], A, and each R_k's thin QR
        self._nG = bounds.G.shape[0]
        self._terms = terms  # the structure Clarabel's layout is built from, on its first use
        self._built = False
        self._solver = None  # clarabel.DefaultSolver
        self._qp: QuadProgram | None = None  # the phase-one test's weighted QPs

    def _build(self, terms: list[LsqCost]) -> None:
        """Clarabel's layout `[z, s, t, l]`: the lifted rows `A [z; l] <= b` as a
        nonnegative cone, then per term the exponential cone `(s_k, 1, t_k)` and the
        second-order cone of `|T_k z + e_k|^2 <= beta_k - c_k - t_k - lam 1'l_k` on the
        thin-QR factor `T_k` (rank(R) + 2 rows, not one per predicted state). Built on
        Clarabel's first use (most runs never need it; clarabel and scipy.sparse are
        imported here)."""
        import clarabel
        import scipy.sparse as sp

        L, n, K = self.L, self.n, self.K
        nl = L.m - n
        nx = n + 2 * K + nl
        s_col, t_col = n, n + K  # s_k, t_k at s_col + k, t_col + k; l after them
        # dense row blocks with, per entry, how it scales: 0 constant, 1 the residual
        # T_k (x sigma / sqrt(S_k)), 2 the L1 weight of term k (x sigma / S_k)
        blocks, kinds, owners = [], [], []

        def add(blk, kind=None, owner=None):
            blocks.append(blk)
            kinds.append(np.zeros_like(blk, dtype=int) if kind is None else kind)
            owners.append(np.zeros_like(blk, dtype=int) if owner is None else owner)

        lin = np.zeros((L.A.shape[0], nx))
        lin[:, :n] = L.A[:, :n]
        lin[:, n + 2 * K :] = L.A[:, n:]
        add(lin)
        cones: list = [clarabel.NonnegativeConeT(L.A.shape[0])]
        for k in range(K):
            blk = np.zeros((3, nx))
            blk[0, s_col + k] = -1.0
            blk[2, t_col + k] = -1.0
            add(blk)
            cones.append(clarabel.ExponentialConeT())
        for k, t in enumerate(terms):
            Tk = L.R_all[L.rows[k]]
            m = Tk.shape[0]
            blk = np.zeros((2 + m, nx))
            kind = np.zeros((2 + m, nx), dtype=int)
            blk[0:2, t_col + k] = 0.5
            blk[2:, :n] = -Tk
            kind[2:, :n] = 1
            sl = L.l_slices[k]
            if sl.stop > sl.start:
                cols = slice(sl.start + 2 * K, sl.stop + 2 * K)
                blk[0:2, cols] = 0.5 * t.lam
                kind[0:2, cols] = 2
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

    def _rhs(self, costs: Costs, lifted_b: np.ndarray, betas, sigma: float, S: np.ndarray) -> np.ndarray:
        b = np.zeros(self._m)
        nA = lifted_b.size
        b[:nA] = lifted_b / sigma
        b[: self._nG] = np.minimum(b[: self._nG], BOUND_CAP)
        row = nA
        for k in range(self.K):
            b[row + 1] = 1.0
            row += 3
        for k in range(self.K):
            d = costs.d[self.L.rows[k]]
            slack = (betas[k] - costs.c[k]) / S[k]
            b[row] = (slack + 1.0) / 2.0
            b[row + 1] = (slack - 1.0) / 2.0
            b[row + 2 : row + 2 + d.size] = d / np.sqrt(S[k])
            row += 2 + d.size
        return b

    @without_raising(lambda detail: BargainResult(Outcome.FAILED, None, float("nan"), detail=detail))
    def solve(self, terms: list[LsqCost], betas: np.ndarray, bounds: Bounds, warm: np.ndarray | None = None) -> BargainResult:
        """The certified bargain, or a certified empty domain (see the module doc).
        `warm` (free moves, e.g. the previous plan's, shifted) is where the finish starts
        if it lies in the log's domain and the bounds; Clarabel runs only otherwise, or
        when that finish does not certify. A numerical error is FAILED, never raised."""
        betas = np.asarray(betas, dtype=float)
        L = self.L
        nash = NashProduct(Costs(L, terms), self.weights, betas)
        b = L.b(terms, bounds)
        start = None
        costs = nash.costs

        def starts():  # the centre's least squares only when the warm start did not finish
            if warm is not None:
                yield warm
            yield costs.centre(1.0 / np.abs(betas), exact=False)  # a start: the finish makes it exact

        for z0 in starts():
            x0 = L.lift(terms, np.asarray(z0, dtype=float))
            if (L.A @ x0 <= b).all():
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
        z, how = self._clarabel(nash.costs, b, betas)
        if z is not None:
            x0 = L.lift(terms, z)
            if nash.in_domain(x0):
                got = self._finish(nash, b, x0)
                if got.found:
                    return replace(got, finished=True)
        return BargainResult(Outcome.FAILED, None, float("nan"), detail=f"Clarabel {how}; phase one: {verdict.detail if isinstance(verdict, BargainResult) else 'interior point did not finish'}")

    def _finish(self, nash: NashProduct, b: np.ndarray, x0: np.ndarray) -> BargainResult:
        L = self.L
        fin = finish(nash, L, b, x0)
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
        K = len(terms)
        S = np.abs(betas)
        qp = self._qp or QuadProgram(terms, bounds, lifted=self.L)
        self._qp = qp
        worst = -np.inf

        def trial(theta, warm):
            r = qp.solve(terms, bounds, weights=theta / S, warm=warm, costs=nash.costs, b=b)
            if not r.found:
                return r, None, None
            v = (np.array([t.value(r.z) for t in terms]) - betas) / S
            return r, v, float(theta @ v)

        x = None if start is None else start[: self.n]
        order = range(K)
        if x is not None:  # the cost furthest above its beta at the start first: most often the proof
            order = np.argsort([-(t.value(x) - bk) / sk for t, bk, sk in zip(terms, betas, S)], kind="stable")
        first = None
        ends = {}  # K = 2: (theta_1, g, g') at theta = e_k
        for k in order:
            k = int(k)
            theta = np.zeros(K)
            theta[k] = 1.0
            r, v, g = trial(theta, x)
            if v is None:
                return BargainResult(Outcome.FAILED, None, float("nan"), detail=f"phase one: {r.detail}")
            if k == 0:
                first = r  # the same optimum as term 0's own program (the weight only scales it)
            if g >= 0:
                return BargainResult(Outcome.INFEASIBLE, None, float("nan"), first_alone=first, detail=(
                    f"term {k}: beta {betas[k]:.6g} <= min kappa {betas[k] + g * S[k]:.6g}"))
            if (v < 0).all():
                return r.x
            x = r.z
            worst = max(worst, g)
            ends[k] = (float(k), g, float(v[-1] - v[0]))
        # every cost alone can get below its beta, not all at once at their minimisers
        theta = np.full(K, 1.0 / K)
        if K == 2:
            search = _Bracket(ends[0], ends[1])
            t1 = search.next()
            theta = np.array([1.0 - t1, t1])
        for it in range(100):
            r, v, g = trial(theta, x)
            if v is None:
                break
            if (v < 0).all():
                return r.x
            worst = max(worst, g)
            if g > 0:
                return BargainResult(Outcome.INFEASIBLE, None, float("nan"), first_alone=first, detail=(
                    f"weights {np.round(theta, 6).tolist()}: min over the bounds of "
                    f"sum theta_k (kappa_k - beta_k) / beta_k = {g:.3g} > 0"))
            x = r.z
            if K == 2:
                search.add(float(theta[1]), g, float(v[1] - v[0]))
                if search.closed():
                    break
                t1 = search.next()
                theta = np.array([1.0 - t1, t1])
            else:  # mirror ascent on the simplex
                theta = theta * np.exp(v / max(float(np.max(np.abs(v))), 1e-300) / np.sqrt(it + 1))
                theta /= theta.sum()
        if worst >= -CERTIFIED:
            return BargainResult(Outcome.INFEASIBLE, None, float("nan"), first_alone=first, detail=(
                f"no interior: min_x max_k (kappa_k - beta_k) / beta_k = {worst:.2e} to within {CERTIFIED:g}"))
        return BargainResult(Outcome.FAILED, None, float("nan"), detail="phase one: undecided")

    def clarabel_point(self, terms: list[LsqCost], betas: np.ndarray, bounds: Bounds) -> tuple[np.ndarray | None, str]:
        """Clarabel's answer alone, unfinished and uncertified: the last resort of `solve`,
        and a second solver to check it against."""
        betas = np.asarray(betas, dtype=float)
        return self._clarabel(Costs(self.L, terms), self.L.b(terms, bounds), betas)

    def _clarabel(self, costs: Costs, lifted_b: np.ndarray, betas) -> tuple[np.ndarray | None, str]:
        """Clarabel on the scaled program: its z (or None) and how it ended."""
        import clarabel
        import scipy.sparse as sp

        if not self._built:
            self._build(self._terms)
            self._built = True
        S = np.maximum(np.abs(betas), 1e-300)
        sigma = float(np.sqrt(np.max(S)))
        values = self._values(sigma, S)
        b = self._rhs(costs, lifted_b, betas, sigma, S)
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
        how = "solved" if sol.status in (clarabel.SolverStatus.Solved, clarabel.SolverStatus.AlmostSolved) else str(sol.status)
        return (z if np.all(np.isfinite(z)) else None), how


class _Bracket:
    """K = 2: the search for `max_t g(t)`, `t = theta_1`, of the concave `g`, between an
    end of positive slope (`lo`) and one of negative slope (`hi`), each `(t, g(t), g'(t))`
    with `g' = v_1 - v_0` at the trial's minimiser (Danskin). The next `t` is where the
    ends' tangents meet, the top of the upper bound on g they make (a cutting plane, kept
    off the ends by a twentieth of the bracket); after the same end moved twice in a row
    (the planes closing in from one side, slowly where g bends), the midpoint. Against
    bisection from the midpoint: 3.3 QPs per test instead of 3.6 over a 3 x 3 delay x jitter
    grid of paper-emu-nonsymmetric (the floor, every test decided at its first cut: 2.6)."""

    def __init__(self, lo: tuple[float, float, float], hi: tuple[float, float, float]):
        self.lo, self.hi = lo, hi
        self._moved: list[bool] = []  # True: lo moved

    def next(self) -> float:
        (t0, g0, s0), (t1, g1, s1) = self.lo, self.hi
        if len(self._moved) >= 2 and self._moved[-1] == self._moved[-2]:
            return 0.5 * (t0 + t1)
        t = (g1 - g0 + s0 * t0 - s1 * t1) / (s0 - s1) if s0 > s1 else math.nan
        if not math.isfinite(t):
            return 0.5 * (t0 + t1)
        w = t1 - t0
        return min(max(t, t0 + 0.05 * w), t1 - 0.05 * w)

    def add(self, t: float, g: float, slope: float) -> None:
        if slope > 0:
            self.lo = (t, g, slope)
        else:
            self.hi = (t, g, slope)
        self._moved.append(slope > 0)

    def closed(self) -> bool:
        """No room left between the ends: the trials would repeat."""
        return self.hi[0] - self.lo[0] <= 1e-15


def _csc_positions(A) -> tuple[np.ndarray, np.ndarray]:
    cols = np.repeat(np.arange(A.shape[1]), np.diff(A.indptr))
    return A.indices.copy(), cols
