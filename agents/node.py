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

import math
from dataclasses import dataclass, replace
from typing import Callable

import numpy as np

from ..bus import topics
from ..bus.messages import Command, Header, MsgRef, Plan, PlantState
from ..plant.dynamics import VehicleModel
from ..scenarios.reference import horizon_reference, reference
from ..scenarios.schema import Scenario
from .controllers import Memory, PlanView, StepInputs, initial_plan_view, make_controller, plan_view
from .platoon import Platoon, build_platoon

CENTRAL_KINDS = ("centralized", "centralized-bargaining")


def agent_name(i: int) -> str:
    return f"agent/{i}"


def window(t: float, dt: float) -> int:
    """Index of the sampling window `[k dt, (k+1) dt)` holding t (robust to round-off)."""
    return int(math.floor(t / dt + 1e-9))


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
    ):
        """`stopwatch` (monotonic seconds) times each decision for `solve_ms`; without one
        the solve time is reported as 0."""
        self.sc = scenario
        self.i = i
        self.run_id = run_id
        self.name = agent_name(i)
        self.platoon = platoon or build_platoon(scenario)
        kind = scenario.controller.kind
        v = scenario.vehicles[i]
        self.controller = make_controller(kind, self.platoon, i, scenario.controller, VehicleModel(v.a1, v.a2, v.b1))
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
            self.plans[msg.vehicle].append(_Heard(arrival, topic, msg))
            return None
        if isinstance(msg, PlantState):
            k = msg.header.step
            if msg.vehicle != self.i:
                prev = self.states.get(msg.vehicle)
                if prev is None or prev.msg.header.step < k:
                    self.states[msg.vehicle] = _Heard(arrival, topic, msg)
                return None
            if k <= self.last_step or k >= self.sc.n_steps:
                return None  # overtaken by a newer measurement, or the final state
            if self.pending is None or self.pending.msg.header.step < k:
                self.pending = _Heard(arrival, topic, msg)
            return arrival
        return None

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

    def _state_estimate(self, j: int, k: int) -> tuple[np.ndarray, MsgRef | None]:
        """Latest state of vehicle j, propagated with its last applied input if older."""
        h = self.states.get(j)
        if h is None:
            return np.asarray(self.sc.vehicles[j].x0, dtype=float), None
        p = self.platoon.predictors[j]
        x = np.asarray(h.msg.x, dtype=float)
        for _ in range(max(0, k - h.msg.header.step)):
            x = p.Ad @ x + p.Bd * h.msg.u_applied
        return x, MsgRef(topic=h.topic, sender=h.msg.header.sender, seq=h.msg.header.seq)

    def _step(self, topic: str, st: PlantState, T: float, send_time=None) -> list[tuple[str, object]]:
        k = st.header.step
        self.last_step = k
        used = [MsgRef(topic=topic, sender=st.header.sender, seq=st.header.seq)]
        views: dict[int, PlanView] = {}
        for j in self.reads:
            h = self._visible_plan(j, k, T)
            if h is None:
                views[j] = initial_plan_view(self.platoon, j, self.sc.vehicles[j].x0)
            else:
                p = h.msg
                views[j] = plan_view(j, p.header.seq, p.header.step, k, p.plan_x, p.plan_u, p.beta)
                used.append(MsgRef(topic=h.topic, sender=p.header.sender, seq=p.header.seq))
        mem = self.memory
        if mem.plan_x is None:
            views[self.i] = initial_plan_view(self.platoon, self.i, self.sc.vehicles[self.i].x0)
        else:
            views[self.i] = plan_view(self.i, -1, mem.plan_step, k, mem.plan_x, mem.plan_u, mem.beta)
        states: dict[int, np.ndarray] = {}
        if self.central:
            for j in self.reads:
                states[j], ref = self._state_estimate(j, k)
                if ref is not None:
                    used.append(ref)
        Np = self.sc.controller.Np
        x = np.asarray(st.x, dtype=float)
        inputs = StepInputs(
            step=k, x=x, plans=views, Xref=horizon_reference(self.sc, k, Np),
            xref_now=reference(self.sc, k * self.sc.dt), states=states,
        )
        t0 = self.stopwatch() if self.stopwatch else 0.0
        d = self.controller.decide(inputs, mem)
        if self.stopwatch:
            d = replace(d, solve_ms=1e3 * (self.stopwatch() - t0))
        self.memory = d.memory
        header = Header(run_id=self.run_id, sender=self.name, seq=self.seq, step=k, t=send_time() if send_time else T)
        self.seq += 1
        cmd = Command(header=header, vehicle=self.i, u=d.u)
        plan = Plan(
            header=header, vehicle=self.i, x_measured=(float(x[0]), float(x[1])),
            plan_u=[float(v) for v in d.plan_u], plan_x=[(float(a), float(b)) for a, b in d.plan_x],
            beta=d.beta, psi=d.psi, status=d.status, certificate=d.certificate,
            kkt_residual=d.kkt_residual, detail=d.detail, solve_ms=d.solve_ms, used=used,
            controller=self.controller.kind,
        )
        return [(topics.command(self.run_id, self.i), cmd), (topics.plan(self.run_id, self.i), plan)]
