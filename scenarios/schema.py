"""Scenario schema: frozen, strict pydantic models validated once at the edge.

Field names `dt`, `duration_s`, `seed`, `controller.kind`, `vehicles[*].{a1,a2,b1,x0}`
and `network.<sensor|actuation|v2v>.{delay_ms,jitter_ms,loss}` are a public contract.
Units: seconds, metres, m/s, milliseconds where the name says `_ms`.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import Field, ValidationError, ValidationInfo, field_validator, model_serializer, model_validator

from .instants import instant
from .leader import Leader
from .links import LINK_CLASSES, Blackout, DelayTrace, GilbertElliott, Link, LinkOverride, Network  # noqa: F401 - the schema
from .strict import Strict as _Strict, without_defaults

ControllerKind = Literal[
    "bargaining", "centralized-bargaining", "centralized", "decentralized", "linear-consensus"
]
CONTROLLER_KINDS: tuple[str, ...] = ControllerKind.__args__  # type: ignore[attr-defined]
BARGAINING_KINDS = ("bargaining", "centralized-bargaining")  # the controllers that keep a disagreement point


class Uncertainty(_Strict):
    """Matched uncertainty `f(x)` added to the input in the plant (the controllers do
    not model it): `sin` is `gain sin(s)`, `drag` is `gain v|v|`."""

    kind: Literal["none", "sin", "drag"] = "none"
    gain: float = 0.0


class Vehicle(_Strict):
    a1: float
    a2: float
    b1: float
    x0: tuple[float, float] = Field(description="initial [s, v] deviation (m, m/s)")
    uncertainty: Uncertainty = Uncertainty()

    @field_validator("b1")
    @classmethod
    def _b1_nonzero(cls, v: float) -> float:
        if v == 0.0:
            raise ValueError("b1 must be non-zero (the input must act on the vehicle)")
        return v


TOPOLOGIES = ("pf", "plf", "bd", "all")


def topology_edges(topology: str, n: int) -> tuple[tuple[int, int], ...]:
    """The `[sender, receiver]` edges of a named topology on vehicles 0..n-1 (0 the leader,
    i following i - 1 on the road): `pf` predecessor-following (i-1 -> i), `plf`
    predecessor-leader-following (pf and 0 -> i), `bd` bidirectional (i-1 <-> i), `all`
    all-to-all."""
    if topology == "pf":
        return tuple((i - 1, i) for i in range(1, n))
    if topology == "plf":
        return tuple((i - 1, i) for i in range(1, n)) + tuple((0, i) for i in range(2, n))
    if topology == "bd":
        return tuple(e for i in range(1, n) for e in ((i - 1, i), (i, i - 1)))
    return tuple((j, i) for i in range(n) for j in range(n) if i != j)


class Graph(_Strict):
    """Communication digraph. `edges` are `[sender, receiver]` pairs: the receiver hears
    the sender, so the sender is one of the receiver's in-neighbours `N_i` (SPEC §2).
    `topology` (pf, plf, bd, all: `topology_edges`) names the edges instead of listing them;
    the scenario resolves it into `edges` for its vehicles. `weights` (default all 1) are
    `w_ij`, one per edge. Vehicle 0 is the leader."""

    topology: Literal["pf", "plf", "bd", "all"] | None = None
    edges: tuple[tuple[int, int], ...] = ()
    weights: tuple[float, ...] | None = None

    @model_serializer(mode="wrap")
    def _dump(self, handler):
        return without_defaults(self, handler(self), ("topology",))

    @model_validator(mode="after")
    def _weights_match(self) -> "Graph":
        if self.weights is not None:
            if len(self.weights) != len(self.edges):
                raise ValueError("weights: need one weight per edge")
            if any(w <= 0 for w in self.weights):
                raise ValueError("weights: every weight must be positive")
        for j, i in self.edges:
            if i == j:
                raise ValueError(f"edges: self-loop on vehicle {i}")
        return self


class Controller(_Strict):
    kind: str = Field("bargaining", description="a built-in controller (" + ", ".join(CONTROLLER_KINDS) + "), or a "
                      "plug-in: package.module:Class, path/to/file.py:Class, or an entry point's name "
                      "(scenarios.plugins)")
    params: dict[str, Any] = Field(default_factory=dict, description="a plug-in's parameters, validated by its own "
                                   "Params model")
    budget_ms: float | None = Field(None, gt=0, description="real time: a plug-in's decision later than this is its "
                                    "step's fallback (default half the period)")
    Np: int = Field(20, description="prediction horizon (steps)")
    Nu: int = Field(5, description="control horizon (steps); inputs after Nu are held")
    Q: tuple[float, float] = Field((1.0, 1.0), description="diagonal of the state weight")
    r: float = Field(0.1, description="input weight")
    lam: float = Field(0.0, description="weight of the L1 speed-tracking term")
    mu: float = Field(0.5, description="disagreement-point step, 0 <= mu <= 1")
    rho: float = Field(0.5, description="initial beta = (1 + rho) psi(u_dec) + eps_abs")
    eps_rel: float = 1e-3
    eps_abs: float = Field(1e-9, description="absolute floor of the beta margin")
    beta0: tuple[float, ...] | None = Field(None, description="initial beta per vehicle")
    bargain_weights: tuple[float, ...] | None = Field(
        None, description="lam_i of centralized-bargaining (default 1/N each)"
    )
    kp: float = Field(1.0, description="linear-consensus position gain")
    kd: float = Field(2.0, description="linear-consensus speed gain")
    agreement_delta: float = Field(0.05, description="Delta of the agreement test")
    bargain_tol: float = Field(1e-3, description="relative beta change of a reached bargain")
    max_plan_age_steps: int = Field(10, ge=1, description="a partner's plan older than this many steps is stale: "
                                    "the bargain goes on without that partner (its controller is presumed dead)")
    feasibility_tol: float = Field(
        1e-7, description="infeasibility below this, relative to the run's initial cost, counts as agreed"
    )
    plan_tail: Literal["constant_speed", "hold"] = Field(
        "constant_speed", description="how a shifted plan's horizon is filled (SPEC §2): each added state the one "
        "before advanced a period at its speed, or (hold, the earlier rule) the last state held; the same for a "
        "vehicle's initial state before its first plan")

    @model_serializer(mode="wrap")
    def _dump(self, handler):
        """A built-in controller's dump has no `params` nor `budget_ms` unless set (the
        resolved scenario reads as before plug-ins: its digest, and every sweep keyed by
        it, are unchanged)."""
        data = handler(self)
        if not self.params:
            data.pop("params", None)
        if self.budget_ms is None:
            data.pop("budget_ms", None)
        return data

    @model_validator(mode="after")
    def _plugin(self, info: ValidationInfo) -> "Controller":
        if self.kind in CONTROLLER_KINDS:
            if self.params:
                raise ValueError("params: only a plug-in takes params (the built-in controllers' are fields of "
                                 "controller)")
            return self
        if not (info.context or {}).get("plugins", True):  # read back from a log (scenarios.load.validate)
            return self
        from .plugins import PluginError, resolve

        try:
            cls = resolve(self.kind)
        except PluginError as exn:
            raise ValueError(f"kind: {exn}") from None
        try:
            cls.Params.model_validate(self.params)
        except ValidationError as exn:
            err = exn.errors()[0]
            where = ".".join(str(p) for p in err["loc"])
            raise ValueError(f"params{'.' + where if where else ''}: {err['msg']}") from None
        return self

    @model_validator(mode="after")
    def _check(self) -> "Controller":
        if self.Np < 1:
            raise ValueError("Np: must be at least 1")
        if not 1 <= self.Nu <= self.Np:
            raise ValueError("Nu: must satisfy 1 <= Nu <= Np")
        if not 0.0 <= self.mu <= 1.0:
            raise ValueError("mu: must lie in [0, 1]")
        if self.r <= 0 or min(self.Q) < 0 or self.lam < 0:
            raise ValueError("r must be positive, Q and lam non-negative")
        return self


class Faults(_Strict):
    """What the nodes do when another node stops answering (a controller that reboots, a
    plant that dies)."""

    fallback: Literal["hold", "coast", "brake"] = Field(
        "hold", description="the plant's input for a vehicle without a fresh command: hold the last, coast (0), "
        "or brake at brake_decel")
    fallback_after_periods: int = Field(3, ge=1, description="periods without a fresh command before the fallback")
    brake_decel: float = Field(3.0, gt=0, description="deceleration of the brake fallback (m/s^2)")
    plant_silence_periods: int = Field(10, ge=1, description="real time: an agent that has heard no state for this "
                                       "many periods is cut off (the bus or the plant is gone): it waits for the "
                                       "states to come back")
    bus_lost_s: float = Field(30.0, gt=0, description="real time: an agent cut off for this long (s) gives up and "
                              "exits with status 1 (a restart policy brings it back into the run)")
    lockstep_dead_s: float = Field(10.0, gt=0, description="lockstep: an agent whose window is not done after "
                                   "this many seconds of wall time is dead; the barrier goes on without it")
    collision_gap_m: float = Field(0.0, description="a follower's gap to the vehicle ahead at or below this (m) is "
                                   "a collision (a safety distance, or 0: the bumpers touch)")
    on_collision: Literal["stop", "continue"] = Field(
        "stop", description="stop: a collision ends the run as collided; continue: the run goes on (each one is "
        "still logged on its tick and counted)")
    uncontrolled_s: float = Field(10.0, gt=0, description="a vehicle on the fallback for longer than this (s) has "
                                  "lost its controller: logged on its tick, and the end of the run with "
                                  "on_uncontrolled = stop")
    on_uncontrolled: Literal["stop", "continue"] = Field(
        "stop", description="stop: a vehicle without its controller for longer than uncontrolled_s ends the run as "
        "uncontrolled; continue: the run goes on (it is still logged on its tick)")

    @model_serializer(mode="wrap")
    def _dump(self, handler):
        return without_defaults(self, handler(self),
                                ("collision_gap_m", "on_collision", "uncontrolled_s", "on_uncontrolled", "bus_lost_s"))


class Scenario(_Strict):
    name: str = "custom"
    dt: float = Field(0.1, description="sampling period (s)")
    duration_s: float = Field(60.0, description="length of the run (s)")
    seed: int = 0
    cruise_speed: float = Field(25.0, description="v_c (m/s)")
    spacing_m: float = Field(20.0, description="desired gap between consecutive vehicles (m)")
    speed_max: float = Field(32.6, description="absolute speed bound (m/s), the paper's comfort limit")
    speed_min: float = 0.0
    u_max: float = Field(30.0, description="input bound |u| <= u_max")
    divergence_bound: float = Field(1e4, description="|x| beyond this stops the run as diverged")
    controller: Controller = Controller()
    vehicles: tuple[Vehicle, ...]
    graph: Graph
    network: Network = Network()
    leader: Leader = Leader()
    faults: Faults = Faults()

    @model_validator(mode="before")
    @classmethod
    def _resolve_topology(cls, data):
        """A graph named by its topology gets that topology's edges for these vehicles (a
        graph that lists edges too must list those)."""
        if not isinstance(data, dict) or not isinstance(data.get("graph"), dict):
            return data
        graph, vehicles = data["graph"], data.get("vehicles")
        topo = graph.get("topology")
        if topo in TOPOLOGIES and isinstance(vehicles, (list, tuple)):
            edges = [list(e) for e in topology_edges(topo, len(vehicles))]
            given = graph.get("edges")
            if given and [list(e) for e in given] != edges:
                raise ValueError(f"graph.edges: not the edges of topology {topo!r} for {len(vehicles)} vehicles "
                                 "(give one or the other)")
            data = {**data, "graph": {**graph, "edges": edges}}
        return data

    @model_validator(mode="after")
    def _check(self) -> "Scenario":
        if self.dt <= 0:
            raise ValueError("dt: must be positive")
        if instant(self.dt) != self.dt:  # instants add up only then
            raise ValueError("dt: must be a whole number of nanoseconds (0.1, 0.05, 0.02)")
        if self.duration_s < self.dt:
            raise ValueError("duration_s: must be at least one period dt")
        if self.u_max <= 0:
            raise ValueError("u_max: must be positive")
        if not self.speed_min < self.cruise_speed < self.speed_max:
            raise ValueError("cruise_speed: must lie strictly between speed_min and speed_max")
        n = len(self.vehicles)
        if n < 1:
            raise ValueError("vehicles: need at least one vehicle")
        for k, (j, i) in enumerate(self.graph.edges):
            for v in (j, i):
                if not 0 <= v < n:
                    raise ValueError(f"graph.edges.{k}: vehicle {v} does not exist ({n} vehicles)")
        if len(set(self.graph.edges)) != len(self.graph.edges):
            raise ValueError("graph.edges: duplicate edge")
        reached = _reachable_from_leader(n, self.graph.edges)
        if n > 1 and len(reached) == 1:
            raise ValueError("graph.edges: the leader (vehicle 0) reaches nobody")
        missing = sorted(set(range(n)) - reached)
        if missing:
            raise ValueError(f"graph.edges: vehicles {missing} are not reached from the leader")
        self._check_leader()
        for where, v in self.network.nodes_named():
            if v != "plant" and not 0 <= v < n:
                raise ValueError(f"{where}: vehicle {v} does not exist ({n} vehicles)")
        c = self.controller
        if c.beta0 is not None and len(c.beta0) != n:
            raise ValueError("controller.beta0: need one value per vehicle")
        if c.bargain_weights is not None and len(c.bargain_weights) != n:
            raise ValueError("controller.bargain_weights: need one value per vehicle")
        return self

    def _check_leader(self) -> None:
        """The leader's reference speed stays within the speed bounds, and a brake within
        what the leader's input bound can do."""
        ld = self.leader
        for t, dv in ld.profile:
            if not self.speed_min <= self.cruise_speed + dv <= self.speed_max:
                raise ValueError(
                    f"leader.profile: reference speed {self.cruise_speed + dv:g} m/s at {t:g} s lies outside "
                    f"[speed_min, speed_max] = [{self.speed_min:g}, {self.speed_max:g}] m/s"
                )
        if ld.kind == "brake":
            if ld.target_speed_mps is not None and not self.speed_min <= ld.target_speed_mps < self.cruise_speed:
                raise ValueError(f"leader.target_speed_mps: {ld.target_speed_mps:g} m/s: a brake ends at a speed in "
                                 f"[speed_min, cruise_speed) = [{self.speed_min:g}, {self.cruise_speed:g}) m/s")
            can = abs(self.vehicles[0].b1) * self.u_max
            if ld.decel_mps2 > can:
                raise ValueError(f"leader.decel_mps2: {ld.decel_mps2:g} m/s^2 is beyond the leader's input bound "
                                 f"(|b1| u_max = {can:g} m/s^2)")
        lo, hi, t = ld.speed_range(self.cruise_speed, self.speed_min)
        if lo < self.speed_min - 1e-9 or hi > self.speed_max + 1e-9:
            bad = lo if lo < self.speed_min - 1e-9 else hi
            raise ValueError(f"leader: reference speed {bad:g} m/s (at {t:g} s) lies outside [speed_min, speed_max] "
                             f"= [{self.speed_min:g}, {self.speed_max:g}] m/s")

    @property
    def n_vehicles(self) -> int:
        return len(self.vehicles)

    @property
    def n_steps(self) -> int:
        return int(round(self.duration_s / self.dt))


def _reachable_from_leader(n: int, edges: tuple[tuple[int, int], ...]) -> set[int]:
    out: dict[int, list[int]] = {k: [] for k in range(n)}
    for j, i in edges:
        out[j].append(i)
    seen, todo = {0}, [0]
    while todo:
        for i in out[todo.pop()]:
            if i not in seen:
                seen.add(i)
                todo.append(i)
    return seen
