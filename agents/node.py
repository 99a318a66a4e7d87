"""The agent node: one vehicle's controller (SPEC §5).

A step function over explicit inputs: the shell hands in every message with its arrival
time (`on_message`). Arrival of the vehicle's own state for step k makes a step due at
that instant; the shell calls `step()` once every message arriving at the same instant
is in, and gets back the command (to the plant) and the plan (to everyone who reads this
vehicle).

Visibility, the one rule that makes the in-process engine and the lockstep emulator
agree: at a trigger time T of step k, a plan is usable if it arrived by T, was computed
at an earlier step (all agents of one step solve in parallel), and was sent in an
earlier sampling window than T (so a lockstep barrier per window has delivered it).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..bus.wire import topics
from ..scenarios.instants import step_instant, window
from ..bus.wire.messages import STALE_PLAN, STALE_STATE, Command, Header, MsgRef, Plan, PlantState
from ..plant.dynamics import VehicleModel
from ..scenarios.reference import horizon_reference, reference
from ..scenarios.schema import Scenario
from .controllers import Memory, PlanView, StepInputs, initial_plan_view, make_controller, plan_view
from .plugin import Guarded
from .platoon import Platoon, build_platoon

CENTRAL_KINDS = ("centralized", "centralized-bargaining")


agent_name = topics.agent  # the node name of vehicle i's agent (one home: bus.wire.topics)


@dataclass(frozen=True)
class _Heard:
    arrival: float
    topic: str
    msg: object


class AgentNode:
    def __init__(
        self,
        scenario: Scenario,
        i: int,
        run_id: str,
        platoon: Platoon | None = None,
        stopwatch: Callable[[], float] | None = None,
        controller=None,
    ):
        """`stopwatch` (monotonic seconds) times each decision for `solve_ms`; without one
        the solve time is reported as 0. `controller`: one made already for this vehicle
        (replay runs many nodes around one)."""
        self.sc = scenario
        self.i = i
        self.run_id = run_id
        self.name = agent_name(i)
        self.platoon = platoon or build_platoon(scenario)
        kind = scenario.controller.kind
        v = scenario.vehicles[i]
        self.controller = controller or make_controller(kind, self.platoon, i, scenario.controller,
                                                        VehicleModel(v.a1, v.a2, v.b1), scenario)
        self.central = kind in CENTRAL_KINDS
        others = range(self.platoon.n) if self.central else self.platoon.reads(i)
        self.reads = tuple(j for j in others if j != i)
        self.memory = Memory()
        self.plans: dict[int, list[_Heard]] = {j: [] for j in self.reads}
        self.states: dict[int, _Heard] = {}
        self.seq = 0
        self.last_step = -1
        self.pending: _Heard | None = None
        self.stopwatch = stopwatch
        # messages that came after a newer one of their sender (reordered by the network's
        # jitter, or late): kept out of every decision, counted by reason (the Zenoh shell
        # reports them with what it dropped on decoding)
        self.ignored: dict[str, int] = {}
        self.budget_s: float | None = None  # real time: a plug-in's decision past this is its step's fallback

    def keep_to_budget(self) -> None:
        """Real time: hold a plug-in to `controller.budget_ms` (default half the period)."""
        if isinstance(self.controller, Guarded):
            ms = self.sc.controller.budget_ms
            self.budget_s = (ms if ms is not None else 500.0 * self.sc.dt) / 1e3

    def resume(self, plan: Plan) -> None:
        """Go on from this vehicle's last plan of the run (a controller that rejoins after a
        restart): its memory, its next sequence number, the steps already decided."""
        self.memory = memory_from_plan(plan)
        self.seq = plan.header.seq + 1
        self.last_step = plan.header.step

    def subscriptions(self) -> list[str]:
        subs = [topics.state(self.run_id, self.i)]
        if self.central:
            subs += [topics.state(self.run_id, j) for j in self.reads]
        subs += [topics.plan(self.run_id, j) for j in self.reads]
        return subs

    def on_message(self, topic: str, msg: object, arrival: float) -> float | None:
        """Store a message. Returns the time at which `step()` is due when this is a new
        measurement of the agent's own vehicle: the shell runs the step once every message
        arriving at that same instant has been handed in."""
        if isinstance(msg, Plan):
            heard = self.plans[msg.vehicle]  # its newest plan is never pruned: the newest of all so far
            if msg.header.step < max((h.msg.header.step for h in heard), default=-1):
                self._ignore(STALE_PLAN)  # never visible before the newer one
            heard.append(_Heard(arrival, topic, msg))
            return None
        if isinstance(msg, PlantState):
            k = msg.header.step
            if msg.vehicle != self.i:
                prev = self.states.get(msg.vehicle)
                if prev is None or prev.msg.header.step < k:
                    self.states[msg.vehicle] = _Heard(arrival, topic, msg)
                else:
                    self._ignore(STALE_STATE)
                return None
            if k <= self.last_step or k >= self.sc.n_steps:
                if k < self.sc.n_steps:
                    self._ignore(STALE_STATE)
                return None  # overtaken by a newer measurement, or the final state
            if self.pending is None or self.pending.msg.header.step < k:
                self.pending = _Heard(arrival, topic, msg)
            else:
                self._ignore(STALE_STATE)
            return arrival
        return None

    def _ignore(self, reason: str) -> None:
        self.ignored[reason] = self.ignored.get(reason, 0) + 1

    def step(self, send_time: Callable[[], float] | None = None) -> list[tuple[str, object]]:
        """Run the step for the newest pending measurement (nothing if there is none).
        Messages are stamped with the trigger time, or with `send_time()` read after the
        decision (real time: the instant they actually leave)."""
        h, self.pending = self.pending, None
        if h is None or h.msg.header.step <= self.last_step:
            return []
        return self._step(h.topic, h.msg, h.arrival, send_time)

    # -- the step -----------------------------------------------------------------
    def _visible_plan(self, j: int, k: int, T: float) -> _Heard | None:
        dt = self.sc.dt
        best = None
        for h in self.plans[j]:
            p = h.msg
            if h.arrival <= T and p.header.step < k and window(p.header.t, dt) < window(T, dt):
                if best is None or p.header.step > best.msg.header.step:
                    best = h
        if best is not None:  # older plans can never be chosen again
            self.plans[j] = [h for h in self.plans[j] if h.msg.header.step >= best.msg.header.step]
        return best

    def _step(self, topic: str, st: PlantState, T: float, send_time=None) -> list[tuple[str, object]]:
        """Gather the step's inputs (which plans are visible at T, the latest states), then
        the pure decision over them (`decision_inputs`, `controller.decide`), which replay
        runs too."""
        k = st.header.step
        self.last_step = k
        used = [MsgRef(topic=topic, sender=st.header.sender, seq=st.header.seq)]
        plans: dict[int, Plan | None] = {}
        for j in self.reads:
            h = self._visible_plan(j, k, T)
            plans[j] = None if h is None else h.msg
            if h is not None:
                used.append(MsgRef(topic=h.topic, sender=h.msg.header.sender, seq=h.msg.header.seq))
        states: dict[int, PlantState | None] = {}
        if self.central:
            for j in self.reads:
                h = self.states.get(j)
                states[j] = None if h is None else h.msg
                if h is not None:
                    used.append(MsgRef(topic=h.topic, sender=h.msg.header.sender, seq=h.msg.header.seq))
        mem = self.memory
        x = np.asarray(st.x, dtype=float)
        inputs = decision_inputs(self.sc, self.platoon, self.i, k, x, plans, states, mem)
        t0 = self.stopwatch() if self.stopwatch else 0.0
        d = self.controller.decide(inputs, mem)
        solve_ms = 1e3 * (self.stopwatch() - t0) if self.stopwatch else d.solve_ms
        if self.budget_s is not None and solve_ms > 1e3 * self.budget_s:
            d = self.controller.fallback(inputs, mem, f"took {solve_ms:.1f} ms, past its budget of "
                                                     f"{1e3 * self.budget_s:.1f} ms")
        self.memory = d.memory
        header = Header(run_id=self.run_id, sender=self.name, seq=self.seq, step=k, t=send_time() if send_time else T)
        self.seq += 1
        cmd = Command(header=header, vehicle=self.i, u=d.u)
        m = d.memory
        # tolist() gives the same Python floats as float() per entry, without a numpy
        # scalar per entry; the (s, v) pairs become the model's tuples in its validation
        plan = Plan(
            header=header, vehicle=self.i, x_measured=st.x,
            plan_u=np.asarray(d.plan_u, dtype=float).tolist(),
            plan_x=np.asarray(d.plan_x, dtype=float).tolist(),
            beta=d.beta, psi=d.psi, status=d.status, certificate=d.certificate,
            kkt_residual=d.kkt_residual, detail=d.detail, solve_ms=solve_ms, used=used,
            controller=self.controller.kind, cost_scale=m.cost_scale,
            betas=None if m.betas is None else [float(b) for b in m.betas], left_out=list(d.left_out),
        )
        return [(topics.command(self.run_id, self.i), cmd), (topics.plan(self.run_id, self.i), plan)]


def state_estimate(platoon: Platoon, sc: Scenario, j: int, k: int, msg: PlantState | None) -> np.ndarray:
    """Vehicle j's state at step k from its latest measurement (propagated with its last
    applied input when older), or its initial state before any."""
    if msg is None:
        return np.asarray(sc.vehicles[j].x0, dtype=float)
    p = platoon.predictors[j]
    x = np.asarray(msg.x, dtype=float)
    for _ in range(max(0, k - msg.header.step)):
        x = p.Ad @ x + p.Bd * msg.u_applied
    return x


def decision_inputs(
    sc: Scenario, platoon: Platoon, i: int, k: int, x: np.ndarray, plans: dict[int, Plan | None],
    states: dict[int, PlantState | None], memory: Memory,
) -> StepInputs:
    """What agent i decides step k from: its measured state x, the latest plan of each
    vehicle it reads (None before its first: x0 carried on, `controller.plan_tail`), its own previous plan (from
    `memory`), the other vehicles' latest states (centralized kinds). Pure: the agent
    node and `coopcruise replay` both call it."""
    views: dict[int, PlanView] = {}
    tail, dt = sc.controller.plan_tail, sc.dt
    for j, p in plans.items():
        views[j] = initial_plan_view(platoon, j, sc.vehicles[j].x0, tail, dt, k) if p is None else plan_view(
            j, p.header.seq, p.header.step, k, p.plan_x, p.plan_u, p.beta, tail, dt)
    if memory.plan_x is None:
        views[i] = initial_plan_view(platoon, i, sc.vehicles[i].x0, tail, dt, k)
    else:
        views[i] = plan_view(i, -1, memory.plan_step, k, memory.plan_x, memory.plan_u, memory.beta, tail, dt)
    est = {j: state_estimate(platoon, sc, j, k, m) for j, m in states.items()}
    Np = sc.controller.Np
    return StepInputs(step=k, x=x, plans=views, Xref=horizon_reference(sc, k, Np),
                      xref_now=reference(sc, step_instant(k, sc.dt)), states=est)


def memory_from_plan(plan: Plan | None) -> Memory:
    """An agent's memory after the step that sent `plan` (Memory() before any): what a
    replay starts a step from."""
    if plan is None:
        return Memory()
    return Memory(
        beta=plan.beta, betas=None if plan.betas is None else tuple(plan.betas),
        plan_u=np.asarray(plan.plan_u, dtype=float), plan_x=np.asarray(plan.plan_x, dtype=float),
        plan_step=plan.header.step, cost_scale=plan.cost_scale,
    )
