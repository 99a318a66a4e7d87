"""`coopcruise simulate`: plant, agents and recorder as nodes in one process over the
in-memory bus, in virtual time (SPEC §5). Fast and deterministic."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

from ..agents.node import AgentNode
from ..agents.platoon import build_platoon
from ..bus.wire import topics
from ..bus.run import new_run_id, run_meta
from ..bus.engine.clock import stopwatch
from ..bus.engine.events import PRIORITY_COMPUTE, PRIORITY_TIMER
from ..scenarios.instants import step_instant
from ..bus.engine.memory import MemoryBus, VirtualClock
from ..bus.wire.messages import Command, RunEnd
from ..bus.engine.network import NetworkModel
from ..plant.node import PlantNode
from ..scenarios.schema import Scenario


@dataclass(frozen=True)
class RunSummary:
    run_id: str
    steps: int
    reason: str
    detail: str
    messages: int
    wall_s: float


def simulate(
    scenario: Scenario,
    record: Callable[[str, object], None],
    run_id: str | None = None,
    progress: Callable[[int, int], None] | None = None,
    agent_hook: Callable[[AgentNode], None] | None = None,
) -> RunSummary:
    """Run a scenario to its end (or divergence); every message goes to `record`."""
    run_id = run_id or new_run_id()
    wall0 = stopwatch()
    clock = VirtualClock()
    count = [0]

    def rec(topic: str, msg) -> None:
        count[0] += 1
        record(topic, msg)

    bus = MemoryBus(run_id, clock, NetworkModel.of(scenario), rec)
    platoon = build_platoon(scenario)
    plant = PlantNode(scenario, run_id)
    agents = [AgentNode(scenario, i, run_id, platoon, stopwatch) for i in range(scenario.n_vehicles)]
    names = ["plant"] + [a.name for a in agents]
    rec(topics.meta(run_id), run_meta(scenario, run_id, "simulate", "virtual", names))
    ended: list[RunEnd] = []

    def publish_all(outs) -> None:
        for topic, msg in outs:
            bus.publish(topic, msg)
            if isinstance(msg, RunEnd):
                ended.append(msg)

    for a in agents:
        if agent_hook:
            agent_hook(a)
        def deliver(tp, m, t, a=a) -> None:
            due = a.on_message(tp, m, t)
            if due is not None:
                clock.at(due, PRIORITY_COMPUTE, lambda: publish_all(a.step()))

        for topic in a.subscriptions():
            bus.subscribe(topic, a.name, deliver)

    def on_command(topic: str, msg: Command, arrival: float) -> None:
        plant.on_command(msg, arrival)

    for i in range(scenario.n_vehicles):
        bus.subscribe(topics.command(run_id, i), "plant", on_command)

    n = scenario.n_steps

    def period_end() -> None:
        publish_all(plant.end_period())
        if progress:
            progress(plant.k, n)
        if not plant.done:
            clock.at(step_instant(plant.k + 1, scenario.dt), PRIORITY_TIMER, period_end)

    publish_all(plant.start())
    clock.at(step_instant(1, scenario.dt), PRIORITY_TIMER, period_end)
    clock.run(until=lambda: plant.done)
    end = ended[-1] if ended else None
    return RunSummary(
        run_id=run_id, steps=plant.k, reason=end.reason if end else "interrupted",
        detail=end.detail if end else "", messages=count[0], wall_s=stopwatch() - wall0,
    )
