"""Exact finish and certificates for the controllers' convex programs (SPEC §3).

Both kinds of program are posed over `x = [z, l]`: the free moves z, then one slack per
L1 row of each cost (`-l_k <= E_k z + e_k <= l_k`), so that every cost is smooth,

    kappa_k(x) = |R_k z + d_k|^2 + c_k + lam_k 1'l_k,

and every constraint is linear, `A x <= b` (the bounds `G z <= h`, then the L1 rows).

    weighted sum (the QPs, and the phase-one test):  min   sum_k w_k kappa_k(x)
    Nash product (the bargains):                     min  -sum_k w_k log(beta_k - kappa_k(x))

An interior-point solver (Clarabel) gets close; `active_set` finishes from there: a primal
active-set method whose inner steps are Newton steps on the working set's equality-
constrained problem (exact in one step for a quadratic; damped, inside the log's domain,
for the Nash product). `agents.certificate.kkt_residual` then certifies the answer.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from enum import Enum

import numpy as np

from .costs import Bounds, LsqCost

_TINY = 1e-300


class Outcome(str, Enum):
    """How a solve ended: an optimum certified by its KKT residual, a proof that the
    problem has no (interior) feasible point, or neither."""

    OPTIMAL = "optimal"
    INFEASIBLE = "infeasible"
    FAILED = "failed"


class Lifted:
    """The layout `x = [z, l]` and the constraint matrix `A` for costs whose `R` and `E`
    are fixed (built once per program); `b` and the cost vectors change per step."""

    def __init__(self, terms: list[LsqCost], G: np.ndarray):
        self.n = G.shape[1]
        self.l_sizes = [t.E.shape[0] if t.lam > 0 else 0 for t in terms]
        self.m = self.n + sum(self.l_sizes)
        rows = [np.hstack([G, np.zeros((G.shape[0], self.m - self.n))])]
        self.l_slices: list[slice] = []
        off = self.n
        for t, p in zip(terms, self.l_sizes):
            self.l_slices.append(slice(off, off + p))
            if p:
                blk = np.zeros((2 * p, self.m))
                blk[:p, : self.n] = t.E
                blk[p:, : self.n] = -t.E
                blk[:p, off : off + p] = -np.eye(p)
                blk[p:, off : off + p] = -np.eye(p)
                rows.append(blk)
            off += p
        self.A = np.vstack(rows)
        self.abs_A = np.abs(self.A)
        self.row_norm = self.abs_A.max(axis=1)
        self.RtR_flat = np.stack([(2.0 * t.R.T @ t.R).ravel() for t in terms])  # (K, n*n)
        # Iterations use each R_k reduced to its thin QR, R_k = Q_k T_k (90 rows -> 5 at
        # Np = 30): |R z + d|^2 = |T z + Q'd|^2 + |d - Q Q'd|^2. The certificate uses R.
        self.Q = [np.linalg.qr(t.R, mode="reduced")[0] if t.R.shape[0] > t.R.shape[1] else None for t in terms]
        Ts = [t.R if Q is None else Q.T @ t.R for t, Q in zip(terms, self.Q)]
        self.reduced = _Rows(Ts)
        self.full = _Rows([t.R for t in terms])
        self.R_all = self.reduced.R
        self.row_sizes = np.array([T.shape[0] for T in Ts])
        self.row_starts = _starts(list(self.row_sizes))
        self.rows = [slice(a, a + n) for a, n in zip(self.row_starts, self.row_sizes)]  # term k's reduced rows
        # Q_k' as one block-diagonal map from the costs' stacked d to the reduced ones
        # (an identity block where R_k is kept as is)
        self.QT_block = np.zeros((self.R_all.shape[0], sum(t.R.shape[0] for t in terms)))
        col = 0
        for k, (t, Q) in enumerate(zip(terms, self.Q)):
            rows, p = self.rows[k], t.R.shape[0]
            self.QT_block[rows, col : col + p] = np.eye(p) if Q is None else Q.T
            col += p
        # L1 slacks: each x_l entry's term, and the terms' weights lam_k
        self.lam = np.array([t.lam if p else 0.0 for t, p in zip(terms, self.l_sizes)])
        self.l_owner = np.repeat(np.arange(len(terms)), self.l_sizes)

    def b(self, terms: list[LsqCost], bounds: Bounds) -> np.ndarray:
        parts = [bounds.h]
        for t, p in zip(terms, self.l_sizes):
            if p:
                parts += [-t.e, t.e]
        return np.concatenate(parts)

    def lift(self, terms: list[LsqCost], z: np.ndarray) -> np.ndarray:
        """`[z, l]` with each slack at its least feasible value `|E z + e|`."""
        x = np.zeros(self.m)
        x[: self.n] = z
        for t, sl in zip(terms, self.l_slices):
            if sl.stop > sl.start:
                x[sl] = np.abs(t.E @ z + t.e)
        return x


class _Rows:
    """The costs' residual rows stacked, `R = [R_1; ...; R_K]`, with what evaluating them
    needs: `2R`, `|R|`, `2|R|`, and the selector `sel` (K, rows) whose product with a
    per-row vector sums it per term (`kappa = sel @ r^2 + c`, gradients `(sel * r) @ 2R`)."""

    def __init__(self, Rs: list[np.ndarray]):
        self.R = np.vstack(Rs)
        self.R2 = 2.0 * self.R
        self.abs_R = np.abs(self.R)
        self.abs_R2 = 2.0 * self.abs_R
        self.sel = np.zeros((len(Rs), self.R.shape[0]))
        a = 0
        for k, R in enumerate(Rs):
            self.sel[k, a : a + R.shape[0]] = 1.0
            a += R.shape[0]


try:  # the kernel behind np.linalg.solve(a, b) for a vector b (numpy >= 1.8 has it here)
    from numpy.linalg._umath_linalg import solve1 as _solve1
except ImportError:  # pragma: no cover - another numpy layout: the public function
    _solve1 = None


def _lin_solve(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """`np.linalg.solve(a, b)` for a square float64 `a` and a vector `b`: the same LAPACK
    call and so the same numbers, without the per-call checks that cost more than the
    solve at these sizes (5 x 5 to 30 x 30). A singular `a` gives NaNs where
    np.linalg.solve raises: both callers take a non-finite step as a failed solve."""
    if _solve1 is None:
        return np.linalg.solve(a, b)
    return _solve1(a, b, signature="dd->d")


def without_raising(failed):
    """Decorate a solve: a numerical error (an overflow at costs near the floating-point
    floor, an SVD that does not converge) returns `failed(detail)` instead of raising, so
    that a solver failure is a fallback, never a crash (SPEC §3)."""
    def wrap(solve):
        @functools.wraps(solve)
        def guarded(*args, **kwargs):
            try:
                with np.errstate(all="ignore"):
                    return solve(*args, **kwargs)
            except (ArithmeticError, ValueError, np.linalg.LinAlgError) as exn:
                return failed(f"numerical error: {exn!r}")
        return guarded
    return wrap


def _starts(sizes: list[int]) -> np.ndarray:
    return np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(int)


class Costs:
    """The K costs `kappa_k(x)` of one step over the lifted layout."""

    def __init__(self, lifted: Lifted, terms: list[LsqCost]):
        self.L = lifted
        self.K = len(terms)
        self.terms = terms
        self.full_d = np.concatenate([t.d for t in terms])
        self.full_c = np.array([t.c for t in terms])
        # reduced: d_k -> Q_k'd_k, and c_k gains |d_k - Q_k Q_k'd_k|^2 (no cancellation)
        self.d = lifted.QT_block @ self.full_d
        lost = self.full_d - lifted.QT_block.T @ self.d
        self.c = self.full_c + lifted.full.sel @ (lost * lost)

    def centre(self, weights: np.ndarray, exact: bool = True, refine: bool = False) -> np.ndarray:
        """The free moves minimising `sum_k w_k |R_k z + d_k|^2` (no bounds, no L1):
        by least squares, or (`exact=False`) from the normal equations, which square the
        condition number but cost a third (a starting point), and with `refine` one step
        of iterative refinement after them (a Newton step from their solution: the error
        back to about the condition number's, below 1/sqrt(eps)); a caller that takes it
        for the answer certifies it, and has least squares where that fails."""
        L = self.L
        if not exact:
            rows = L.reduced
            H = self.hessian_z(weights)
            try:
                z = _lin_solve(H, -(weights @ ((rows.sel * self.d) @ rows.R2)))
                if refine:
                    r = rows.R @ z + self.d
                    z = z - _lin_solve(H, weights @ ((rows.sel * r) @ rows.R2))
            except np.linalg.LinAlgError:  # singular (numpy's public solve raises): least squares
                z = np.full(L.n, np.nan)
            if np.isfinite(z).all():
                return z
        sw = np.repeat(np.sqrt(weights), L.row_sizes)
        return np.linalg.lstsq(L.R_all * sw[:, None], -sw * self.d, rcond=None)[0]

    def values(self, x: np.ndarray) -> np.ndarray:
        L = self.L
        r = L.R_all @ x[: L.n] + self.d
        out = L.reduced.sel @ (r * r) + self.c
        if L.m > L.n:
            out += L.lam * np.bincount(L.l_owner, weights=x[L.n :], minlength=self.K)
        return out

    def evaluate_full(self, x: np.ndarray):
        """`evaluate(x, sizes=True)` from the unreduced `R_k, d_k`: the certificate's."""
        return self._evaluate(x, True, self.L.full, self.full_d, self.full_c)

    def evaluate(self, x: np.ndarray, sizes: bool = False):
        """Values (K,), gradients (K, m) and, if asked, the gradients' floating-point
        sizes (K, m): `2|R|'(|R||z| + |d|)` and `lam`."""
        return self._evaluate(x, sizes, self.L.reduced, self.d, self.c)

    def _evaluate(self, x, sizes, rows: _Rows, d, c):
        L = self.L
        n, z = L.n, x[: L.n]
        r = rows.R @ z + d
        kap = rows.sel @ (r * r) + c
        g = _widen((rows.sel * r) @ rows.R2, L.m)
        s = None
        if sizes:
            rs = rows.abs_R @ np.abs(z) + np.abs(d)
            s = _widen((rows.sel * rs) @ rows.abs_R2, L.m)
        if L.m > n:
            kap += L.lam * np.bincount(L.l_owner, weights=x[n:], minlength=self.K)
            cols = np.arange(n, L.m)
            g[L.l_owner, cols] = L.lam[L.l_owner]
            if sizes:
                s[L.l_owner, cols] = L.lam[L.l_owner]
        return kap, g, s

    def hessian_z(self, weights: np.ndarray) -> np.ndarray:
        """`sum_k w_k 2 R_k'R_k`, over the free moves alone."""
        return (weights @ self.L.RtR_flat).reshape(self.L.n, self.L.n)

    def hessian(self, weights: np.ndarray) -> np.ndarray:
        L = self.L
        Hz = self.hessian_z(weights)
        if L.m == L.n:
            return Hz
        H = np.zeros((L.m, L.m))
        H[: L.n, : L.n] = Hz
        return H


def _widen(gz: np.ndarray, m: int) -> np.ndarray:
    """(K, n) gradients over z as (K, m) over `[z, l]` (zero in the slack columns)."""
    if gz.shape[1] == m:
        return gz
    g = np.zeros((gz.shape[0], m))
    g[:, : gz.shape[1]] = gz
    return g


class WeightedSum:
    """`f(x) = sum_k w_k kappa_k(x)`: the QPs (w = 1) and the phase-one test."""

    quadratic = True

    def __init__(self, costs: Costs, weights: np.ndarray):
        self.costs = costs
        self.w = np.asarray(weights, dtype=float)
        self._H = costs.hessian(self.w)

    def in_domain(self, x: np.ndarray) -> bool:
        return True

    def value(self, x: np.ndarray) -> float:
        return float(self.w @ self.costs.values(x))

    def derivatives(self, x: np.ndarray, sizes: bool = False, full: bool = False):
        """Gradient, Hessian and (if asked) the gradient's floating-point size; `full`
        from the unreduced costs (for the certificate)."""
        _, g, s = self.costs.evaluate_full(x) if full else self.costs.evaluate(x, sizes)
        return self.w @ g, self._H, (self.w @ s if sizes or full else None)


class NashProduct:
    """`f(x) = -sum_k w_k log(beta_k - kappa_k(x))` on the log's domain."""

    quadratic = False

    def __init__(self, costs: Costs, weights: np.ndarray, betas: np.ndarray):
        self.costs = costs
        self.w = np.asarray(weights, dtype=float)
        self.betas = np.asarray(betas, dtype=float)
        self.sc_weight = float(np.min(self.w))  # f / min(w) is self-concordant
        self._sqrt_w = np.sqrt(self.w)

    def slack(self, x: np.ndarray) -> np.ndarray:
        return self.betas - self.costs.values(x)

    def in_domain(self, x: np.ndarray) -> bool:
        return bool((self.slack(x) > 0).all())

    def value(self, x: np.ndarray) -> float:
        s = self.slack(x)
        return float(-self.w @ np.log(s)) if (s > 0).all() else np.inf

    def derivatives(self, x: np.ndarray, sizes: bool = False, full: bool = False):
        kap, g_k, sz_k = self.costs.evaluate_full(x) if full else self.costs.evaluate(x, sizes)
        s = self.betas - kap
        if full and not (s > 0).all():
            return None, None, None
        coef = self.w / s
        g = coef @ g_k
        H = None
        if not full:  # the certificate needs no Hessian
            v = g_k * (self._sqrt_w / s)[:, None]  # (w / s^2) g g' without forming s^2
            H = self.costs.hessian(coef) + v.T @ v
        size = None
        if sizes or full:
            # a term's size: its gradient's own, and the error of s_k = beta_k - kappa_k
            cond = (np.abs(self.betas) + np.abs(kap)) / s
            size = coef @ sz_k + (coef * cond) @ np.abs(g_k)
        return g, H, size


@dataclass(frozen=True)
class Finish:
    x: np.ndarray
    active: tuple[int, ...]
    multipliers: np.ndarray  # one per row of A (zero off the active set)
    iterations: int
    converged: bool
    initial: tuple[int, ...]  # the working set it started from

    @property
    def changed(self) -> bool:
        """The active set differs from the guess read off the starting point."""
        return set(self.active) != set(self.initial)


def guess_active(lifted: Lifted, b: np.ndarray, x: np.ndarray, rel: float = 1e-6) -> list[int]:
    """Rows tight (or violated) at x to within `rel` of their size: the starting working set."""
    size = lifted.abs_A @ np.abs(x) + np.abs(b)
    return [int(i) for i in np.nonzero(b - lifted.A @ x <= rel * np.maximum(size, _TINY))[0]]


def finish(obj, lifted: Lifted, b: np.ndarray, x0: np.ndarray) -> Finish:
    """`active_set` from x0, on the working set read off x0 (its independent rows)."""
    return active_set(obj, lifted, b, x0, independent_rows(lifted.A, guess_active(lifted, b, x0)))


def independent_rows(A: np.ndarray, rows: list[int], rel: float = 1e-9) -> list[int]:
    """`rows` without those that are combinations of the ones before them (to within `rel`
    of their norm), in their order: a degenerate vertex (a vehicle standing at its speed
    bound, whose rows over the horizon share a few moves) has far more rows tight than
    independent, and a singular working set has no KKT solution to step by. Rows that
    are independent already come back as they are."""
    if len(rows) < 2 or (len(rows) <= A.shape[1] and np.linalg.matrix_rank(A[rows]) == len(rows)):
        return rows
    basis: list[np.ndarray] = []
    kept = []
    for i in rows:
        r = A[i].astype(float).copy()
        norm = float(np.linalg.norm(r))
        for q in basis:
            r -= (q @ r) * q
        left = float(np.linalg.norm(r))
        if left > rel * norm:
            basis.append(r / left)
            kept.append(i)
    return kept


def _to_drop(lam: np.ndarray, row_norm: np.ndarray, W: list[int], tol: float) -> int | None:
    """The working-set position of the most negative multiplier, None if none is."""
    neg = lam * row_norm[W]
    j = int(np.argmin(neg))
    return None if neg[j] >= -tol else j


def active_set(obj, lifted: Lifted, b: np.ndarray, x0: np.ndarray, active: list[int], max_iter: int = 80) -> Finish:
    """Primal active-set method over `lifted.A x <= b` from `x0` (in the objective's
    domain, feasible up to the rows of `active`, which the first step makes tight).

    Each iteration solves the KKT system of the working set W,
    `[H A_W'; A_W 0] [p; lam] = [-g; b_W - A_W x]`. Where the step vanishes (relative to
    the gradient's floating-point size at x0; for a quadratic, right after a full step,
    whose lam are the multipliers at the new point) it drops the row of most negative
    multiplier or stops. Otherwise it steps: a full step for a quadratic, a Newton step
    with Armijo backtracking inside the domain otherwise, cut short by the first row it
    would cross, which joins W.
    """
    A, row_norm = lifted.A, lifted.row_norm
    m = x0.size
    x = x0.copy()
    W = list(dict.fromkeys(active))
    initial = tuple(W)
    if not obj.quadratic and not W and m == obj.costs.L.n:
        # most bargains: no bound binds. Newton on the log alone, then check the bounds
        free = _newton_free(obj, x)
        if free is not None and (A @ free[0] <= b).all():
            return Finish(free[0], (), np.zeros(A.shape[0]), free[1], True, initial)
    lam = np.zeros(0)
    f = obj.value(x)
    g, H, size = obj.derivatives(x, sizes=True)
    scale0 = max(float(size.max()), _TINY) if m else 1.0
    def bscale(x):  # the moves' scale, where a vertex is tested (seldom)
        return max(float(np.abs(b).max(initial=0.0)), float(np.abs(x).max(initial=0.0)), _TINY)
    it = 0
    met: set[tuple[int, ...]] = set()  # the working sets stepped from
    for it in range(1, max_iter + 1):
        if it > 1:
            g, H, _ = obj.derivatives(x)
        AW = A[W]
        nW = len(W)
        tight = b[W] - AW @ x
        sol = _kkt_solve(H, AW, g, tight)
        if sol is None:  # over- or underflow, or a system no solver takes: no finish
            return _finish(A, x, W, lam, it, False, initial)
        p, lam = sol[:m], sol[m:]
        pmax = float(np.abs(p).max()) if m else 0.0
        # a working set met again with a step that moves nothing the bounds can tell: at a
        # degenerate vertex, round-off's steps of 1e-14 cycle between two sets (a row
        # taken in, dropped again) where the method stands already
        again = tuple(sorted(W)) in met and pmax <= 1e-12 * bscale(x)
        met.add(tuple(sorted(W)))
        on_W = not nW or float((np.abs(tight) / (np.abs(AW) @ np.abs(x) + np.abs(b[W]) + _TINY)).max()) <= 1e-15
        # a working set of as many rows as moves is a vertex: once on it, no move is left
        # (a vehicle standing at its speed bound, whose rows read zero: the tests of size
        # after it have nothing to measure against there)
        stationary = (nW >= m and pmax <= 1e-15 * bscale(x)) or pmax <= 1e-15 * max(float(np.abs(x).max()), _TINY) \
            or (on_W and float(np.abs(H @ p).max()) <= 1e-14 * scale0) or again
        if stationary:
            j = _to_drop(lam, row_norm, W, 1e-13 * scale0) if nW else None
            if j is None:
                break
            W.pop(j)
            continue
        t = 1.0 if obj.quadratic else _newton_length(obj, x, p, g, f)
        if t is None:
            break  # no decrease left to find: round-off
        t, j = _first_blocking(A, b, x, p, W, t, lifted.abs_A)
        blocked = j is not None
        if blocked:
            W.append(j)
        x = x + t * p
        if obj.quadratic:
            if not blocked:  # at the working set's optimum: lam of this solve are the new point's
                j = _to_drop(lam, row_norm, W, 1e-13 * scale0) if nW else None
                if j is None:
                    break
                W.pop(j)
        else:
            f = obj.value(x)
    else:
        return _finish(A, x, W, lam, max_iter, False, initial)
    return _finish(A, x, W, lam, it, True, initial)


def settle(obj, lifted: Lifted, b: np.ndarray, fin: Finish) -> Finish | None:
    """A quadratic's point on `fin`'s working set solved for afresh,
    `[H A_W'; A_W 0] [x; lam] = [H x - g; b_W]`, where the method's steps reached it: their
    round-off is of the gradient's size (1e-14 at moves of order one), which at a degenerate
    vertex, where the tight rows read moves at zero (a vehicle standing at its speed
    bound), is far above the rows' own. None where the system cannot be solved. The
    caller keeps it only where it certifies and the stepped point does not. The working
    set's independent rows only: a step that a row blocks at such a vertex can leave it
    singular."""
    W = independent_rows(lifted.A, list(fin.active))
    g, H, _ = obj.derivatives(fin.x)
    sol = _kkt_solve(H, lifted.A[W], g - H @ fin.x, b[W])
    if sol is None:
        return None
    m = fin.x.size
    return _finish(lifted.A, sol[:m], W, sol[m:], fin.iterations, fin.converged, fin.initial)


def _kkt_solve(H: np.ndarray, AW: np.ndarray, g: np.ndarray, tight: np.ndarray) -> np.ndarray | None:
    """`[p; lam]` of the working set's KKT system `[H A_W'; A_W 0] [p; lam] = [-g; tight]`
    (least squares where it is singular), or None where it cannot be had."""
    m, nW = H.shape[0], AW.shape[0]
    K = np.zeros((m + nW, m + nW))
    K[:m, :m] = H
    K[:m, m:] = AW.T
    K[m:, :m] = AW
    rhs = np.concatenate([-g, tight])
    if not (np.isfinite(K).all() and np.isfinite(rhs).all()):
        return None
    try:
        sol = _lin_solve(K, rhs)
        if not np.isfinite(sol).all():
            raise np.linalg.LinAlgError
    except np.linalg.LinAlgError:
        try:
            sol = np.linalg.lstsq(K, rhs, rcond=None)[0]
        except np.linalg.LinAlgError:
            return None
    return sol


def _newton_length(obj: "NashProduct", x: np.ndarray, p: np.ndarray, g: np.ndarray, f: float) -> float | None:
    """The length of a Newton step along `p` from `x`: a full step inside the region of
    quadratic convergence (Newton decrement below 1/4 for the self-concordant -w log(s),
    w >= 1 after scaling), where the decrease is below f's round-off; Armijo backtracking
    inside the domain outside it. None: no decrease left to find (round-off)."""
    t = 1.0
    slope = float(g @ p)
    damped = -slope / obj.sc_weight >= 0.0625
    for _ in range(60):
        ft = obj.value(x + t * p)
        if np.isfinite(ft) and (not damped or ft <= f + 1e-4 * t * slope):
            return t
        t *= 0.5
    return None


def _first_blocking(A: np.ndarray, b: np.ndarray, x: np.ndarray, p: np.ndarray, W: list[int],
                    t: float, abs_A: np.ndarray) -> tuple[float, int | None]:
    """The step length along `p`, cut short by the first row outside `W` it would cross
    (that row's index), or `t` and None. A row that `p` moves along to within round-off
    (`A_j p` at most 1e-12 of `|A_j||p|`) does not block: at a degenerate vertex (more rows
    tight than moves: a vehicle standing at its speed bound) such a row is a combination
    of the working set's, and taking it in would make the set singular."""
    Ap = A @ p
    inW = np.zeros(A.shape[0], dtype=bool)
    inW[W] = True
    block = (~inW) & (Ap > 0)
    if block.any():
        rows = np.flatnonzero(block)
        block[rows[Ap[rows] <= 1e-12 * (abs_A[rows] @ np.abs(p))]] = False
    if block.any():
        slack = b - A @ x
        ratios = np.full(A.shape[0], np.inf)
        ratios[block] = np.maximum(slack[block], 0.0) / Ap[block]
        j = int(np.argmin(ratios))
        if ratios[j] < t:
            return float(ratios[j]), j
    return t, None


def _newton_free(obj: "NashProduct", x: np.ndarray, max_iter: int = 60) -> tuple[np.ndarray, int] | None:
    """Newton on `f` with no constraint but the log's domain, from x inside it: the step
    halved until it stays in the domain and, while the decrement `delta` (of the
    self-concordant f/min w) exceeds 1/4, decreases f by a quarter of what the slope
    promises (Armijo); full steps after. It stops one step after `delta^2 < 1e-14` (the
    next one is below 1e-28). None if it does not converge.

    Only for costs without L1 rows (x is z). The loop works on the reduced residuals
    `r = T z + d` directly, and carries each trial point's residuals and slacks over to
    the next iteration: the numbers of `NashProduct.derivatives`, without its layers. A
    non-finite gradient or Hessian shows as a non-finite decrement.

    Where the reduced rows are square (one cost, most often: its T is n x n), `T z = -d`
    zeroes every residual, so each cost is at its least at once, and so is f: that solve,
    once, is the answer (the certificate checks it as it checks Newton's), and Newton runs
    only if it is singular or outside the domain."""
    L, costs = obj.costs.L, obj.costs
    R, R2, sel, RtR, n = L.reduced.R, L.reduced.R2, L.reduced.sel, L.RtR_flat, L.n
    d, c, betas, w, sqrt_w, scw = costs.d, costs.c, obj.betas, obj.w, obj._sqrt_w, obj.sc_weight
    if R.shape[0] == n:
        z = _lin_solve(R, -d)
        r = R @ z + d
        if np.isfinite(z).all() and (betas - (sel @ (r * r) + c) > 0).all():
            return z, 1
    r = R @ x + d
    s = betas - (sel @ (r * r) + c)
    for it in range(1, max_iter + 1):
        gk = (sel * r) @ R2  # (K, n): each cost's gradient
        coef = w / s
        g = coef @ gk
        v = gk * (sqrt_w / s)[:, None]  # (w / s^2) g g' without forming s^2
        H = (coef @ RtR).reshape(n, n) + v.T @ v
        try:
            p = _lin_solve(H, -g)
        except np.linalg.LinAlgError:
            return None
        dec2 = -float(g @ p) / scw
        if not math.isfinite(dec2) or dec2 < 0:
            return None
        if dec2 <= 1e-28:
            return x, it
        t = 1.0
        damped = dec2 >= 0.0625
        f = -float(w @ np.log(s)) if damped else 0.0  # Armijo's reference, while damped
        for _ in range(60):
            xt = x + t * p
            rt = R @ xt + d
            st = betas - (sel @ (rt * rt) + c)
            if (st > 0).all() and (not damped or -float(w @ np.log(st)) <= f - 0.25 * t * dec2 * scw):
                break
            t *= 0.5
        else:
            return None
        x, r, s = xt, rt, st
        if dec2 < 1e-14:
            return x, it
    return None


def _finish(A, x, W, lam, iterations, converged, initial) -> Finish:
    full = np.zeros(A.shape[0])
    if len(W) and lam.size == len(W):
        full[W] = lam
    return Finish(x, tuple(W), full, iterations, converged, initial)
