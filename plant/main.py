"""`coopcruise node plant`: the plant node on Zenoh, the clock master of the run.

* lockstep: for each window k it publishes the states with `clock/go` riding on them
  (the messages every agent must have before it runs), waits until every agent has
  reported the window done, waits for the commands they report, integrates the period
  and moves on. Virtual time.
* realtime: it ticks every dt of run time on a monotonic clock, takes commands as they
  arrive (each effective from its arrival instant, the network model's delay included),
  logs how late each tick woke and which vehicles' commands missed it.
"""

from __future__ import annotations

from ..bus.wire import topics
from ..bus.engine.clock import RunClock
from ..scenarios.instants import step_instant
from ..bus.wire.messages import ClockDone, ClockGo, Command, Header, PlantState, Tick
from ..bus.zenoh.runtime import NodeRuntime, zenoh_node
from ..bus.engine.trace import Trace
from ..bus.zenoh.bus import ZenohEndpoints
from ..scenarios.schema import Scenario
from .node import PlantNode

NAME = "plant"


def main(run_id: str, endpoints: ZenohEndpoints, timeout: float = 60.0) -> int:
    """The plant of the run that the coordinator's run/meta describes."""
    def keys(meta, sc):
        return [*(topics.command(run_id, i) for i in range(sc.n_vehicles)), topics.dones(run_id)]

    # the clock starts once every node has what it needs (zenoh_node: they all acknowledged the start)
    with zenoh_node(endpoints, run_id, NAME, keys, timeout) as (rt, rc, meta, scenario):
        plant = PlantNode(scenario, run_id)
        try:
            if meta.clock == "lockstep":
                _lockstep(plant, rt, scenario, run_id, timeout)
            else:
                rc.set_origin(rt.t0_unix)  # the start the coordinator announced
                _realtime(plant, rt, rc, scenario)
        finally:
            rt.bye(rc.now() if meta.clock == "realtime" else step_instant(plant.k, scenario.dt))
    return 0


def _handle_command(plant: PlantNode, rt: NodeRuntime, inc, now: float) -> None:
    if isinstance(inc.msg, Command):
        for at in rt.arrivals(inc, now):
            plant.on_command(inc.msg, at)


def _lockstep(plant: PlantNode, rt: NodeRuntime, sc: Scenario, run_id: str, timeout: float) -> None:
    """Window k: the states of step k go out with `clock/go` for k riding on each of them
    (so every agent gets it with its own state), listing every state and plan sent so
    far; then the plant waits until each agent has reported window k done (a `clock/done`
    riding on its last command, or sent alone when it sent no command) and for the
    commands reported, integrates the period, and goes on; the network events of the
    commands ride on the next tick. At the end a `clock/go` marked final goes out alone."""
    rt.held = []  # its network events ride on the next tick
    with Trace(NAME) as trace:
        _lockstep_windows(plant, rt, sc, run_id, timeout, trace)


def _lockstep_windows(plant: PlantNode, rt: NodeRuntime, sc: Scenario, run_id: str, timeout: float, trace) -> None:
    agents = [topics.agent(i) for i in range(sc.n_vehicles)]
    dead: set[str] = set()  # agents declared dead: the barrier goes on without them
    plan_topics = {topics.plan(run_id, i) for i in range(sc.n_vehicles)}
    expect: dict[str, int] = {}
    out = plant.start()
    k = 0
    while True:
        states = [(t, m) for t, m in out if isinstance(m, PlantState)]
        expect.update({t: m.header.seq for t, m in states})
        go = ClockGo(header=Header(run_id=run_id, sender=NAME, seq=k, step=k, t=step_instant(k, sc.dt)),
                     expect=dict(expect), final=plant.done)
        trace.mark("publish", k)
        for topic, msg in out:
            rt.bus.publish(topic, msg, barrier=go if isinstance(msg, PlantState) and not plant.done else None,
                           riders=rt.riders() if isinstance(msg, Tick) else ())
        if plant.done:
            rt.flush_held()
            rt.bus.publish(topics.go(run_id), go)
            return
        reported: dict[str, int] = {}
        waiting = set(agents) - dead

        def take(inc, k=k) -> None:
            _handle_command(plant, rt, inc, inc.msg.header.t)
            done = inc.msg if isinstance(inc.msg, ClockDone) else inc.barrier
            if isinstance(done, ClockDone) and done.header.step == k:
                waiting.discard(done.header.sender)
                reported.update(done.sent)

        lost: tuple[int, ...] = ()
        if not rt.within(lambda: not waiting, sc.faults.lockstep_dead_s, take):
            # an agent that has not finished its window by now is dead: go on without it
            lost = tuple(sorted(int(a.rsplit("/", 1)[1]) for a in waiting))
            dead.update(waiting)
            print(f"plant: window {k}: no clock/done from {sorted(waiting)} within "
                  f"{sc.faults.lockstep_dead_s:g} s: going on without them", flush=True)
        trace.mark("dones", k)
        commands = {t: s for t, s in reported.items() if t.endswith("/command")}
        rt.wait_for(commands, timeout, lambda inc: _handle_command(plant, rt, inc, inc.msg.header.t))
        expect.update({t: s for t, s in reported.items() if t in plan_topics})
        out = plant.end_period(lost)
        k += 1


def _realtime(plant: PlantNode, rt: NodeRuntime, rc: RunClock, sc: Scenario) -> None:
    rc.sleep_until(0.0)
    for topic, msg in plant.start():
        rt.bus.publish(topic, msg)
    k = 0
    while not plant.done:
        target = step_instant(k + 1, sc.dt)
        while True:
            left = target - rc.now()
            if left <= 0:
                break
            inc = rt.get(timeout=left)
            if inc is not None:
                _handle_command(plant, rt, inc, inc.wall)
        for inc in rt.drain():  # whatever came in the last instant
            _handle_command(plant, rt, inc, inc.wall)
        late_s = max(0.0, rc.now() - target)
        for topic, msg in plant.end_period():
            if isinstance(msg, Tick):
                msg = msg.model_copy(update={"tick_error_ms": late_s * 1e3})
            rt.bus.publish(topic, msg)
        k += 1
