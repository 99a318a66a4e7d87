"""Local costs of SPEC §2 in least-squares form.

    psi_i = sum_t [ sum_{j in N_i} w_ij |x_i(t) - x_j(t)|^2_Q + g_i |x_i(t) - x_ref(t)|^2_Q ]
            + r sum_t u_i(t)^2 + lam sum_t |v_ref(t) - v_i(t)|

with t over the horizon: states `x(k+1) .. x(k+Np)`, inputs `u(k) .. u(k+Np-1)` (held after
Nu). Every cost the controllers use is written as

    kappa(z) = |R z + d|^2 + c + lam |E z + e|_1

over a decision vector z. R and E depend only on the vehicles' models and the graph, so
they are built once; d, c and e carry the step's states and plans. `psi_value` evaluates
the same cost from trajectories and is the reference the least-squares forms are tested
against.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .prediction import Predictor


@dataclass(frozen=True)
class CostWeights:
    Q: tuple[float, float]
    r: float
    lam: float

    def q_sqrt(self, Np: int) -> np.ndarray:
        """`sqrt(Q)` repeated over the horizon, matching the `[s1, v1, s2, ...]` stacking."""
        return np.tile(np.sqrt(np.asarray(self.Q, dtype=float)), Np)


@dataclass(frozen=True)
class LsqCost:
    """`kappa(z) = |R z + d|^2 + c + lam |E z + e|_1` (E may have zero rows)."""

    R: np.ndarray
    d: np.ndarray
    c: float
    E: np.ndarray
    e: np.ndarray
    lam: float

    def value(self, z: np.ndarray) -> float:
        r = self.R @ z + self.d
        l1 = float(np.abs(self.E @ z + self.e).sum()) if self.lam > 0 else 0.0
        return float(r @ r) + self.c + self.lam * l1


@dataclass(frozen=True)
class Bounds:
    """Linear constraints `G z <= h` (input and speed bounds)."""

    G: np.ndarray
    h: np.ndarray


def psi_value(
    X: np.ndarray,
    U: np.ndarray,
    neighbours: list[tuple[float, np.ndarray]],
    g: float,
    Xref: np.ndarray,
    w: CostWeights,
) -> float:
    """psi of one vehicle from trajectories: X (Np, 2) own states, U (Np,) own inputs,
    neighbours `[(w_ij, X_j (Np, 2))]`, pinning gain g, reference Xref (Np, 2)."""
    Q = np.asarray(w.Q, dtype=float)
    total = 0.0
    for wij, Xj in neighbours:
        total += wij * float((((X - Xj) ** 2) * Q).sum())
    if g:
        total += g * float((((X - Xref) ** 2) * Q).sum())
    total += w.r * float(U @ U)
    if w.lam > 0:
        total += w.lam * float(np.abs(Xref[:, 1] - X[:, 1]).sum())
    return total


def _q_sqrt(p: Predictor, w: CostWeights) -> np.ndarray:
    return p.cached(("q_sqrt", w.Q), lambda: w.q_sqrt(p.Np))


def own_cost(
    p: Predictor,
    x: np.ndarray,
    neighbours: list[tuple[float, np.ndarray]],
    g: float,
    Xref: np.ndarray,
    w: CostWeights,
) -> LsqCost:
    """psi_i as a function of the vehicle's own free moves, neighbours' plans fixed.

    The neighbour and reference terms collapse into one, `W |X - cbar|^2 + spread` with
    `W = sum w_ij + g` and `cbar` the weighted mean target (a variance decomposition, no
    cancellation), so the cone has 3 Np rows however many neighbours there are.
    """
    Np = p.Np
    qs = _q_sqrt(p, w)
    targets = [*neighbours, (g, Xref)] if g else neighbours
    if len(targets) == 1:  # one target is its own mean, with nothing spread around it
        W, cbar, spread = targets[0][0], targets[0][1].reshape(-1), 0.0
    else:
        ws = np.array([t[0] for t in targets])
        T = np.stack([t[1].reshape(-1) for t in targets])
        W = float(ws.sum())
        cbar = ws @ T / W
        dev = qs * (T - cbar)
        spread = float(ws @ (dev * dev).sum(axis=1))
    sw = np.sqrt(W)
    R, sq = p.cached(("own_R", W, w), lambda: (np.vstack([sw * qs[:, None] * p.Gu, np.sqrt(w.r) * p.M]), sw * qs))
    free = p.Phi @ x
    d = np.zeros(3 * Np)  # the input rows' residual is the input itself
    d[: 2 * Np] = sq * (free - cbar)
    if w.lam > 0:
        E, e = p.cached("speed_rows", lambda: p.Gu[1::2]), free[1::2] - Xref[:, 1]
    else:
        E, e = _no_rows(p)
    return LsqCost(R=R, d=d, c=spread, E=E, e=e, lam=w.lam)


def _no_rows(p: Predictor) -> tuple[np.ndarray, np.ndarray]:
    """An L1 part with no rows (read-only, shared)."""
    def make():
        E, e = np.zeros((0, p.Nu)), np.zeros(0)
        E.flags.writeable = e.flags.writeable = False
        return E, e
    return p.cached("no_l1_rows", make)


def neighbour_cost(
    p: Predictor, x: np.ndarray, w_ri: float, X_r: np.ndarray, rest: float, w: CostWeights
) -> LsqCost:
    """kappa_r(u_i) for a vehicle r that hears i: r's plan X_r fixed, i's trajectory from
    its free moves. Only `w_ri |X_r - X_i|^2_Q` depends on u_i; `rest` is every other term
    of psi_r, evaluated on the plans."""
    qs = _q_sqrt(p, w)
    s = np.sqrt(w_ri)
    R, sq = p.cached(("neighbour_R", w_ri, w.Q), lambda: (s * qs[:, None] * p.Gu, s * qs))
    E, e = _no_rows(p)
    return LsqCost(R=R, d=sq * (p.Phi @ x - X_r.reshape(-1)), c=rest, E=E, e=e, lam=0.0)


def central_cost(
    i: int,
    preds: list[Predictor],
    xs: list[np.ndarray],
    in_edges: list[tuple[int, float]],
    g: float,
    Xref: np.ndarray,
    w: CostWeights,
) -> LsqCost:
    """psi_i over the stacked free moves of all vehicles `z = [u_0, .., u_{N-1}]`: every
    neighbour's trajectory is a prediction too (the centralized problems)."""
    Np, Nu = preds[i].Np, preds[i].Nu
    n = len(preds) * Nu
    qs = w.q_sqrt(Np)
    cols = lambda k: slice(k * Nu, (k + 1) * Nu)  # noqa: E731
    free_i = preds[i].Phi @ xs[i]
    blocks_R, blocks_d = [], []
    for j, wij in in_edges:
        Rb = np.zeros((2 * Np, n))
        Rb[:, cols(i)] = preds[i].Gu
        Rb[:, cols(j)] -= preds[j].Gu
        s = np.sqrt(wij)
        blocks_R.append(s * qs[:, None] * Rb)
        blocks_d.append(s * qs * (free_i - preds[j].Phi @ xs[j]))
    if g:
        Rb = np.zeros((2 * Np, n))
        Rb[:, cols(i)] = preds[i].Gu
        s = np.sqrt(g)
        blocks_R.append(s * qs[:, None] * Rb)
        blocks_d.append(s * qs * (free_i - Xref.reshape(-1)))
    Ru = np.zeros((Np, n))
    Ru[:, cols(i)] = np.sqrt(w.r) * preds[i].M
    blocks_R.append(Ru)
    blocks_d.append(np.zeros(Np))
    if w.lam > 0:
        E = np.zeros((Np, n))
        E[:, cols(i)] = preds[i].Gu[1::2]
        e = free_i[1::2] - Xref[:, 1]
    else:
        E, e = np.zeros((0, n)), np.zeros(0)
    return LsqCost(R=np.vstack(blocks_R), d=np.concatenate(blocks_d), c=0.0, E=E, e=e, lam=w.lam)


def vehicle_bounds(
    p: Predictor, x: np.ndarray, u_max: float, v_lo: float, v_hi: float
) -> Bounds:
    """`|u| <= u_max` on the free moves and `v_lo <= v(t) <= v_hi` on the predicted speed
    deviations (v_lo, v_hi already relative to the cruise speed)."""
    Nu = p.Nu
    Sv = p.cached("speed_rows", lambda: p.Gu[1::2])
    free_v = (p.Phi @ x)[1::2]
    G = p.cached("bound_rows", lambda: np.vstack([np.eye(Nu), -np.eye(Nu), Sv, -Sv]))
    h = np.concatenate([np.full(2 * Nu, u_max), v_hi - free_v, free_v - v_lo])
    return Bounds(G=G, h=h)


def stack_bounds(parts: list[Bounds]) -> Bounds:
    """Block-diagonal union of per-vehicle bounds (for the centralized problems)."""
    rows = sum(b.G.shape[0] for b in parts)
    cols = sum(b.G.shape[1] for b in parts)
    G = np.zeros((rows, cols))
    r = c = 0
    for b in parts:
        G[r : r + b.G.shape[0], c : c + b.G.shape[1]] = b.G
        r += b.G.shape[0]
        c += b.G.shape[1]
    return Bounds(G=G, h=np.concatenate([b.h for b in parts]))
