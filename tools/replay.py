"""`coopcruise replay RUN.mcap --check`: every recorded decision re-executed offline.

A decision depends only on what its plan message names (`used`: the measured state, the
partners' plans, the other vehicles' states for the centralized kinds) and on the agent's
memory after its previous step, which its previous plan message carries (beta, every
beta for centralized-bargaining, the cost scale, the plan itself). `check` hands exactly
those messages to a fresh agent node, its memory its previous plan's, in its
`NodeDriver` on a virtual clock: the node and the driver of every engine decide again, so
a run of any engine (simulate, lockstep or real-time emulation, containers) replays with
no difference: a real-time run is not deterministic, but each decision given its
recorded inputs is.

With another controller (`counterfactual`) the same recorded inputs go to that
controller, whose own memory carries from step to step: an open-loop "what would it
have commanded".
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import partial

import numpy as np

from ..agents.controllers import make_controller
from ..agents.node import CENTRAL_KINDS, AgentNode
from ..agents.platoon import build_platoon
from ..bus.engine.driver import NodeDriver
from ..bus.engine.events import EventQueue
from ..bus.wire import topics
from ..bus.wire.messages import Command, Plan, PlantState
from ..plant.dynamics import VehicleModel
from ..scenarios.instants import step_instant, window
from ..scenarios.schema import BARGAINING_KINDS, Scenario

TOLERANCE = 1e-9


@dataclass
class VehicleReport:
    vehicle: int
    steps: int = 0
    max_command_diff: float = 0.0
    max_plan_diff: float = 0.0
    max_beta_diff: float = 0.0
    first_diff_step: int | None = None
    recorded_u: list[float] = field(default_factory=list)
    replayed_u: list[float] = field(default_factory=list)
    step_index: list[int] = field(default_factory=list)


@dataclass
class ReplayReport:
    controller: str
    recorded_controller: str
    vehicles: list[VehicleReport]

    @property
    def first_diff(self) -> dict | None:
        firsts = [(v.first_diff_step, v.vehicle) for v in self.vehicles if v.first_diff_step is not None]
        if not firsts:
            return None
        step, vehicle = min(firsts)
        return {"step": step, "vehicle": vehicle}

    @property
    def reproduced(self) -> bool:
        return self.first_diff is None

    def summary(self) -> dict:
        vs = self.vehicles
        return {
            "reproduced": self.reproduced,
            "controller": self.controller,
            "recorded_controller": self.recorded_controller,
            "decisions": sum(v.steps for v in vs),
            "max_command_diff": max((v.max_command_diff for v in vs), default=0.0),
            "max_plan_diff": max((v.max_plan_diff for v in vs), default=0.0),
            "max_beta_diff": max((v.max_beta_diff for v in vs), default=0.0),
            "first_diff": self.first_diff,
            "vehicles": [
                {"vehicle": v.vehicle, "steps": v.steps, "max_command_diff": v.max_command_diff,
                 "max_plan_diff": v.max_plan_diff, "max_beta_diff": v.max_beta_diff,
                 "first_diff_step": v.first_diff_step}
                for v in vs
            ],
        }


def _beta_diff(a: float | None, b: float | None) -> float:
    if a is None or b is None:
        return 0.0 if a is None and b is None else np.inf
    return abs(a - b) / max(1.0, abs(b))


def check(scenario: Scenario, run_id: str, messages, vehicle: int | None = None, from_step: int = 0,
          controller: str | None = None) -> ReplayReport:
    """Replay the decisions of `messages` (a log's, in order): each vehicle's (or only
    `vehicle`'s) from `from_step` on, with the recorded controller or `controller`."""
    kind = controller or scenario.controller.kind
    sc = scenario if kind == scenario.controller.kind else scenario.model_copy(
        update={"controller": scenario.controller.model_copy(update={"kind": kind})})
    platoon = build_platoon(sc)
    by_ref: dict[tuple[str, int], object] = {}
    plans_of: dict[int, list[Plan]] = {i: [] for i in range(sc.n_vehicles)}  # each vehicle's, in log order
    states_at: dict[tuple[int, int], PlantState] = {}
    for lm in messages:
        m = lm.msg
        if isinstance(m, Plan):
            by_ref[(lm.topic, m.header.seq)] = m
            plans_of[m.vehicle].append(m)
        elif isinstance(m, PlantState):
            by_ref[(lm.topic, m.header.seq)] = m
            states_at[(m.vehicle, m.header.step)] = m
    counterfactual = kind != scenario.controller.kind
    central = kind in CENTRAL_KINDS
    report = ReplayReport(kind, scenario.controller.kind, [])
    for i in range(sc.n_vehicles):
        if vehicle is not None and i != vehicle:
            continue
        v = sc.vehicles[i]
        ctrl = make_controller(kind, platoon, i, sc.controller, VehicleModel(v.a1, v.a2, v.b1), sc)
        reads = [j for j in (range(platoon.n) if central else platoon.reads(i)) if j != i]
        rep = VehicleReport(i)
        recorded = sorted(plans_of[i], key=lambda p: p.header.seq)
        before: Plan | None = None  # the plan whose memory the next decision starts from
        for n, p in enumerate(recorded):
            k = p.header.step
            if k < from_step:
                continue
            used = {(r.topic, r.seq) for r in p.used}
            logged = partial(_used_on, by_ref, used)
            heard: list[tuple[str, object]] = []  # what the node is handed: (topic, message)
            for j in reads:
                topic = topics.plan(run_id, j)
                hit = logged(topic)
                if hit is not None:
                    heard.append((topic, hit))
                elif counterfactual:  # a vehicle the run did not read: its latest earlier plan
                    older = [q for q in plans_of[j] if q.header.step < k]
                    if older:
                        heard.append((topic, max(older, key=lambda q: q.header.step)))
            if central:
                for j in reads:
                    topic = topics.state(run_id, j)
                    st = logged(topic) or (states_at.get((j, k)) if counterfactual else None)
                    if st is not None:
                        heard.append((topic, st))
            if not counterfactual:
                before = recorded[n - 1] if n > 0 else None
            own = logged(topics.state(run_id, i)) or PlantState(  # its measurement (or as its plan restates it)
                header=p.header.model_copy(update={"sender": topics.PLANT}), vehicle=i, x=p.x_measured,
                u_applied=0.0, speed=0.0)
            cmd, plan = _decide_again(sc, platoon, ctrl, i, run_id, before, own, heard)
            if counterfactual:
                before = plan
            du = abs(cmd.u - p.plan_u[0])
            dplan = max(float(np.max(np.abs(np.asarray(plan.plan_u) - np.asarray(p.plan_u)))),
                        float(np.max(np.abs(np.asarray(plan.plan_x) - np.asarray(p.plan_x)))))
            db = _beta_diff(plan.beta, p.beta) if not counterfactual else 0.0
            rep.steps += 1
            rep.max_command_diff = max(rep.max_command_diff, du)
            rep.max_plan_diff = max(rep.max_plan_diff, dplan)
            rep.max_beta_diff = max(rep.max_beta_diff, db)
            if rep.first_diff_step is None and max(du, dplan, db) > TOLERANCE:
                rep.first_diff_step = k
            rep.step_index.append(k)
            rep.recorded_u.append(p.plan_u[0])
            rep.replayed_u.append(cmd.u)
        report.vehicles.append(rep)
    return report


def _used_on(by_ref: dict, used: set, topic: str):
    """The message on `topic` that a decision used (`used`: its refs), as logged; None: none."""
    return next((by_ref[u] for u in used if u[0] == topic and u in by_ref), None)


def _decide_again(sc: Scenario, platoon, ctrl, i: int, run_id: str, before: Plan | None, own: PlantState,
                  heard: list[tuple[str, object]]) -> tuple[Command, Plan]:
    """One decision of vehicle i again: a fresh agent node around `ctrl`, its memory that
    of `before` (its previous plan; None: its first step), in its NodeDriver on a virtual
    clock, handed `heard` at their send times and its measurement `own` at a trigger
    instant in the window after the newest of them, so the node's visibility rule takes
    every one of them, as the recorded decision did."""
    node = AgentNode(sc, i, run_id, platoon, controller=ctrl)
    if before is not None:
        node.resume(before)
    sent: list = []
    driver = NodeDriver(node, EventQueue(), lambda topic, msg: sent.append(msg), log_net=None)
    k, dt = own.header.step, sc.dt
    newest = max((m.header.t for _, m in heard), default=None)
    T = step_instant(k, dt) if newest is None else max(step_instant(k, dt), step_instant(window(newest, dt) + 1, dt))
    for topic, msg in heard:  # (each sent before T)
        driver.deliver(topic, msg, msg.header.t)
    driver.deliver(topics.state(run_id, i), own, T)
    driver.run(lambda t: t <= T)
    cmd = next(m for m in sent if isinstance(m, Command))
    return cmd, next(m for m in sent if isinstance(m, Plan))


def format_report(r: ReplayReport) -> str:
    s = r.summary()
    head = (f"replay: {s['decisions']} decisions of {s['recorded_controller']}"
            + (f", replayed by {s['controller']}" if s["controller"] != s["recorded_controller"] else ""))
    lines = [head]
    betas = all(k in BARGAINING_KINDS for k in (s["controller"], s["recorded_controller"]))  # both keep one
    for v in s["vehicles"]:
        first = "" if v["first_diff_step"] is None else f", first difference at step {v['first_diff_step']}"
        beta = f", beta {v['max_beta_diff']:.3g}" if betas else ""
        lines.append(f"  vehicle {v['vehicle']}: {v['steps']} steps; max difference: command {v['max_command_diff']:.3g}, "
                     f"plan {v['max_plan_diff']:.3g}{beta}{first}")
    if s["controller"] == s["recorded_controller"]:
        f = s["first_diff"]
        lines.append("every decision reproduced (to 1e-9)" if f is None else
                     f"NOT reproduced: first at step {f['step']}, vehicle {f['vehicle']}")
    return "\n".join(lines)


def plot_counterfactual(r: ReplayReport, dt: float, path) -> None:
    """Recorded against replayed commands, one panel per vehicle."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(r.vehicles)
    fig, axes = plt.subplots(n, 1, figsize=(8, 1.8 * n + 0.8), sharex=True, squeeze=False)
    for ax, v in zip(axes[:, 0], r.vehicles):
        t = np.asarray(v.step_index) * dt
        ax.plot(t, v.recorded_u, label=f"recorded ({r.recorded_controller})", lw=1.2)
        ax.plot(t, v.replayed_u, "--", label=f"{r.controller}, same inputs", lw=1.2)
        ax.set_ylabel(f"u_{v.vehicle} (m/s^2)")
        ax.grid(alpha=0.3)
    axes[0, 0].legend(loc="upper right", fontsize=8)
    axes[-1, 0].set_xlabel("time (s)")
    fig.suptitle("Counterfactual: the commands another controller gives the recorded inputs", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
