"""Stacked prediction over the horizon (SPEC §2).

`X = Phi x(k) + G U`, `U = M u`: X stacks `x(k+1) .. x(k+Np)` as `[s1, v1, s2, v2, ...]`
(length 2 Np), U stacks the inputs `u(k) .. u(k+Np-1)`, and `M` (Np x Nu) holds the last
of the `Nu` free moves for the rest of the horizon. Built once per vehicle.
"""

from __future__ import annotations

import functools

from dataclasses import dataclass, field

import numpy as np

from ..plant.dynamics import Discrete


@dataclass(frozen=True)
class Predictor:
    Phi: np.ndarray  # (2Np, 2)
    G: np.ndarray  # (2Np, Np): response to the full input sequence
    M: np.ndarray  # (Np, Nu): free moves -> full input sequence
    Gu: np.ndarray  # (2Np, Nu) = G M
    Ad: np.ndarray
    Bd: np.ndarray
    # matrices the costs derive from these and reuse every step (costs.py); never compared
    derived: dict = field(default_factory=dict, compare=False, repr=False)

    def cached(self, key, make):
        """`make()` once per key for this predictor."""
        got = self.derived.get(key)
        if got is None:
            got = self.derived[key] = make()
        return got

    @property
    def Np(self) -> int:
        return self.M.shape[0]

    @property
    def Nu(self) -> int:
        return self.M.shape[1]

    def trajectory(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Predicted states `(Np, 2)` for free moves `u` (length Nu) from state x."""
        return (self.Phi @ x + self.Gu @ u).reshape(-1, 2)

    def inputs(self, u: np.ndarray) -> np.ndarray:
        """Full input sequence `(Np,)` for free moves u."""
        return self.M @ u


def build_predictor(d: Discrete, Np: int, Nu: int) -> Predictor:
    powers = [np.eye(2)]
    for _ in range(Np):
        powers.append(d.Ad @ powers[-1])
    Phi = np.vstack(powers[1:])
    G = np.zeros((2 * Np, Np))
    for t in range(Np):  # x(k+t+1) = sum_j Ad^(t-j) Bd u(k+j)
        for j in range(t + 1):
            G[2 * t : 2 * t + 2, j] = powers[t - j] @ d.Bd
    M = np.zeros((Np, Nu))
    for t in range(Np):
        M[t, min(t, Nu - 1)] = 1.0
    return Predictor(Phi=Phi, G=G, M=M, Gu=G @ M, Ad=d.Ad, Bd=d.Bd)


def shift_plan(plan_x: np.ndarray, plan_u: np.ndarray, age: int, tail: str = "hold",
               dt: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """A plan made `age` steps ago, re-indexed to predict from now (SPEC §2).

    `plan_x[m] = x(k'+1+m)`, `plan_u[m] = u(k'+m)`; the result predicts `x(k+1..k+Np)` and
    `u(k..k+Np-1)` with `k = k' + age`. The horizon is filled past the plan's last entry:
    its input repeated, and its state held (`tail` "hold") or carried on at its speed,
    `[s + q dt v, v]` q periods on ("constant_speed").
    """
    idx = _shifted(plan_x.shape[0], age)
    X, U = plan_x[idx], plan_u[idx]
    if tail == "constant_speed":
        past, q = _past(plan_x.shape[0], age)
        if q is not None:
            X[past, 0] += q * dt * X[past, 1]  # (the rows added: copies of the last state)
    return X, U


@functools.lru_cache(maxsize=256)
def _past(Np: int, age: int) -> tuple[np.ndarray, np.ndarray | None]:
    """The rows of a shifted plan past its last state, and how many periods past it each is."""
    q = np.arange(Np) + age - (Np - 1)
    past = q > 0
    if not past.any():
        return past, None
    q = q[past].astype(float)
    past.flags.writeable = q.flags.writeable = False
    return past, q


@functools.lru_cache(maxsize=256)
def _shifted(Np: int, age: int) -> np.ndarray:
    idx = np.minimum(np.arange(Np) + age, Np - 1)
    idx.flags.writeable = False
    return idx


def state_now(plan_x: np.ndarray, age: int, tail: str = "hold", dt: float = 0.0) -> np.ndarray:
    """What a plan made `age >= 1` steps ago predicts for the current state (past its
    horizon: filled as `shift_plan` fills it)."""
    Np = plan_x.shape[0]
    x = plan_x[min(age - 1, Np - 1)]
    if tail == "constant_speed" and age > Np:
        return np.array([x[0] + (age - Np) * dt * x[1], x[1]])
    return x
