"""`coopcruise simulate`: the plant and the agents, each in its `NodeDriver`, in one
process over the in-memory bus, on one virtual clock (SPEC §5): the `virtual` clock
policy. Fast and deterministic; every message goes to the recorder's `record`."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

from ..agents.node import AgentNode
from ..agents.platoon import build_platoon
from ..bus.wire import topics
from ..bus.run import new_run_id, run_meta
from ..bus.engine.clock import stopwatch
from ..bus.engine.delivery import Receiver
from ..bus.engine.driver import NodeDriver
from ..bus.engine.events import PRIORITY_TIMER
from ..scenarios.instants import step_instant
from ..bus.engine.memory import MemoryBus, VirtualClock
from ..bus.wire.messages import RunEnd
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

    bus = MemoryBus(clock, rec)
    network = NetworkModel.of(scenario)
    platoon = build_platoon(scenario)
    plant = PlantNode(scenario, run_id)
    agents = [AgentNode(scenario, i, run_id, platoon, stopwatch) for i in range(scenario.n_vehicles)]
    names = ["plant"] + [a.name for a in agents]
    rec(topics.meta(run_id), run_meta(scenario, run_id, "simulate", "virtual", names))
    ended: list[RunEnd] = []

    def publish(topic: str, msg) -> None:
        bus.publish(topic, msg)
        if isinstance(msg, RunEnd):
            ended.append(msg)

    def driver(node, name: str) -> NodeDriver:  # the virtual clock policy: one queue for all
        return NodeDriver(node, clock.queue, publish, rec, Receiver(run_id, name, network))

    for a in agents:
        if agent_hook:
            agent_hook(a)
        d = driver(a, a.name)
        for topic in a.subscriptions():
            bus.subscribe(topic, d)
    d = driver(plant, "plant")
    for i in range(scenario.n_vehicles):
        bus.subscribe(topics.command(run_id, i), d)

    n = scenario.n_steps

    def period_end(t: float) -> None:
        for topic, msg in plant.end_period():
            publish(topic, msg)
        if progress:
            progress(plant.k, n)
        if not plant.done:
            clock.at(step_instant(plant.k + 1, scenario.dt), PRIORITY_TIMER, period_end)

    for topic, msg in plant.start():
        publish(topic, msg)
    clock.at(step_instant(1, scenario.dt), PRIORITY_TIMER, period_end)
    clock.run(until=lambda: plant.done)
    end = ended[-1] if ended else None
    return RunSummary(
        run_id=run_id, steps=plant.k, reason=end.reason if end else "interrupted",
        detail=end.detail if end else "", messages=count[0], wall_s=stopwatch() - wall0,
    )
