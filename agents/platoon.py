"""What every controller knows of the platoon, built once from the scenario: each
vehicle's ZOH prediction matrices, the communication graph (in-neighbours `N_i`, weights
`w_ij`, pinning `g_i`, the bargaining sets `B_i = {i} u {r : i in N_r}`), the cost
weights and the bounds."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..plant.dynamics import VehicleModel, zoh
from ..scenarios.schema import Scenario
from .costs import CostWeights
from .prediction import Predictor, build_predictor


@dataclass(frozen=True)
class Platoon:
    n: int
    predictors: tuple[Predictor, ...]
    in_edges: tuple[tuple[tuple[int, float], ...], ...]  # in_edges[i] = ((j, w_ij), ...)
    pinned: tuple[float, ...]  # g_i
    weights: CostWeights
    u_max: float
    v_lo: float  # speed bounds as deviations from the cruise speed
    v_hi: float

    def w(self, i: int, j: int) -> float:
        """w_ij: weight of j's trajectory in psi_i (0 when i does not hear j)."""
        return dict(self.in_edges[i]).get(j, 0.0)

    def affected_by(self, i: int) -> tuple[int, ...]:
        """`B_i \\ {i}`: the vehicles whose cost depends on i's plan."""
        return tuple(r for r in range(self.n) if any(j == i for j, _ in self.in_edges[r]))

    def reads(self, i: int) -> tuple[int, ...]:
        """Vehicles whose plans agent i needs (SPEC §2): its in-neighbours, every r in B_i
        and the in-neighbours of each such r."""
        need = {j for j, _ in self.in_edges[i]}
        for r in self.affected_by(i):
            need.add(r)
            need.update(j for j, _ in self.in_edges[r])
        need.discard(i)
        return tuple(sorted(need))


def build_platoon(scenario: Scenario) -> Platoon:
    c = scenario.controller
    preds = tuple(
        build_predictor(zoh(VehicleModel(v.a1, v.a2, v.b1), scenario.dt), c.Np, c.Nu)
        for v in scenario.vehicles
    )
    n = scenario.n_vehicles
    weights = scenario.graph.weights or (1.0,) * len(scenario.graph.edges)
    in_edges: list[list[tuple[int, float]]] = [[] for _ in range(n)]
    for (j, i), w in zip(scenario.graph.edges, weights):
        in_edges[i].append((j, float(w)))
    return Platoon(
        n=n,
        predictors=preds,
        in_edges=tuple(tuple(sorted(e)) for e in in_edges),
        pinned=tuple(1.0 if i == 0 else 0.0 for i in range(n)),
        weights=CostWeights(Q=c.Q, r=c.r, lam=c.lam),
        u_max=scenario.u_max,
        v_lo=scenario.speed_min - scenario.cruise_speed,
        v_hi=scenario.speed_max - scenario.cruise_speed,
    )


def initial_plan(p: Predictor, x0: np.ndarray, tail: str = "hold", dt: float = 0.0,
                 step: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """The plan assumed at `step` for a vehicle whose first message has not arrived: its
    initial state (every agent knows the scenario's x0) held over the horizon (`tail`
    "hold"), or carried on at its speed from step 0 ("constant_speed": `x(k+1+m) =
    [s0 + (k+1+m) dt v0, v0]`); no input."""
    x0 = np.asarray(x0, dtype=float)
    X = np.tile(x0, (p.Np, 1))
    if tail == "constant_speed":
        X[:, 0] += np.arange(step + 1, step + 1 + p.Np, dtype=float) * dt * x0[1]
    return X, np.zeros(p.Np)


def initial_state_now(x0: np.ndarray, tail: str = "hold", dt: float = 0.0, step: int = 0) -> np.ndarray:
    """A vehicle's initial state as the others carry it to `step` (see `initial_plan`)."""
    x0 = np.asarray(x0, dtype=float)
    if tail == "constant_speed" and step:
        return np.array([x0[0] + step * dt * x0[1], x0[1]])
    return x0
