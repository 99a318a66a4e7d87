"""`coopcruise node agent --vehicle I`: one vehicle's controller on Zenoh.

Messages are queued by Zenoh's callbacks and handed to the `AgentNode` in arrival order
(the network model's delay included) by this loop, never inside a callback. A step runs
once every message arriving at its instant is in, exactly as in `simulate`:

* lockstep: on `clock/go` for window k (and once the messages it lists are in), every
  event of the window is processed in virtual-time order; then what it sent, with
  `clock/done`.
* realtime: events are processed when their (run-clock) time comes.
"""

from __future__ import annotations

import os

from ..bus.wire import topics
from ..settings import settings
from ..bus.engine.clock import RunClock, stalls_count, stopwatch
from ..bus.engine.events import PRIORITY_COMPUTE, EventQueue, delivery_priority
from ..scenarios.instants import step_instant
from ..bus.wire.messages import ClockDone, ClockGo, Header, Plan, PlantState, RunEnd
from ..bus.zenoh.runtime import NodeRuntime, NodeTimeout, zenoh_node
from ..bus.engine.trace import Trace
from ..bus.zenoh.bus import ZenohEndpoints, open_session
from ..scenarios.schema import Scenario
from .node import AgentNode, agent_name, window

FORKED = "COOPCRUISE_FORKED"  # set in every node the node starter forked (tools.starter)


def main(run_id: str, vehicle: int, endpoints: ZenohEndpoints, timeout: float = 60.0, rejoin: bool = False) -> int:
    """Vehicle `vehicle`'s controller in the run that the coordinator's run/meta describes;
    with `rejoin`, in a run that is already going (after a restart). A client (compose,
    where the restart policy starts a dead agent's container again with the same command)
    first asks the bus whether its run is going, and rejoins it if it is."""
    if rejoin or (endpoints.mode == "client" and _going(run_id, endpoints, agent_name(vehicle))):
        return _rejoin(run_id, vehicle, endpoints, timeout)
    if not settings("forked").forked:
        # started cold (a container, COOPCRUISE_WARM_START=0): the imports go with the
        # process's own, before the run's start handshake, whatever its clock
        import_solvers()
    name = agent_name(vehicle)
    found: dict = {}

    def keys(meta, sc):
        if not 0 <= vehicle < sc.n_vehicles:
            raise NoSuchVehicle(f"node agent: --vehicle {vehicle}: the run has vehicles 0..{sc.n_vehicles - 1}")
        if stalls_count(meta.clock):
            import_solvers()  # before the start is acknowledged (forked with them, a no-op)
        node = found["node"] = AgentNode(sc, vehicle, run_id, stopwatch=stopwatch)
        found["topics"] = set(node.subscriptions())
        return [*sorted(found["topics"]), topics.go(run_id)]

    with zenoh_node(endpoints, run_id, name, keys, timeout) as (rt, rc, meta, scenario):
        node, my_topics = found["node"], found["topics"]
        try:
            if meta.clock == "lockstep":
                _lockstep(node, rt, scenario, run_id, my_topics, timeout)
            else:
                rc.set_origin(rt.t0_unix)  # the start the coordinator announced
                _realtime(node, rt, rc)
        finally:
            rt.count(node.ignored)  # reported with what was dropped on decoding
            rt.bye(rc.now() if meta.clock == "realtime" else 0.0)
    return 0


def import_solvers() -> None:
    """The solvers' backends, which the programs import on first use (a run seldom needs
    them), imported now: in real time, an agent's first fallback to Clarabel must not stall
    its step for the imports (0.2-0.4 s). In lockstep a stall costs no virtual time, so an
    agent the starter forked for a lockstep run leaves them for their first use; one forked
    for a real-time run has them already (tools.starter)."""
    import clarabel  # noqa: F401
    import qpsolvers  # noqa: F401
    import scipy.sparse  # noqa: F401


class NoSuchVehicle(ValueError):
    """The run has no vehicle of that index (one line)."""


def _ingest(ev: EventQueue, rt: NodeRuntime, inc, now: float) -> None:
    if isinstance(inc.msg, (Plan, PlantState)):
        for at in rt.arrivals(inc, now):
            ev.push(at, delivery_priority(inc.topic), inc)


def _run_events(node: AgentNode, ev: EventQueue, rt: NodeRuntime, ok, send_time=None, out=None) -> None:
    """Process the queued events up to `ok`; what a step sends is published at once, or
    collected in `out` (lockstep: sent at the end of the window)."""
    for t, item in ev.pop_until(ok):
        if item == "step":
            for topic, msg in node.step(send_time):
                if out is None:
                    rt.bus.publish(topic, msg)
                else:
                    out.append((topic, msg))
        else:
            due = node.on_message(item.topic, item.msg, t)
            if due is not None:
                ev.push(due, PRIORITY_COMPUTE, "step")  # after every delivery of the instant


def _lockstep(node: AgentNode, rt: NodeRuntime, sc: Scenario, run_id: str, my_topics: set[str], timeout: float) -> None:
    """Window k starts with `clock/go` for k, which rides on the agent's own state (or
    comes alone: the final one). Once every message it lists is in, the window's events
    run in virtual-time order; what they send goes out at the end: first the plans and the
    rest, then the last command with `clock/done` riding on it (alone when there is none),
    listing all the agent has sent, this window's plans included, and the network events
    of the window."""
    rt.held = []  # its network events ride on its last put of each window
    with Trace(node.name) as trace:
        _lockstep_windows(node, rt, sc, run_id, my_topics, timeout, trace)


def _lockstep_windows(node: AgentNode, rt: NodeRuntime, sc: Scenario, run_id: str, my_topics: set[str],
                      timeout: float, trace) -> None:
    ev = EventQueue()
    dt = sc.dt
    k_next = 0
    while True:
        got: list[ClockGo] = []

        def take(inc) -> None:
            if isinstance(inc.msg, ClockGo):
                got.append(inc.msg)
                return
            _ingest(ev, rt, inc, inc.msg.header.t)
            if isinstance(inc.barrier, ClockGo) and inc.barrier.header.step >= k_next:
                got.append(inc.barrier)

        rt.until(lambda: bool(got), timeout, take, lambda: f"for clock/go {k_next}")
        go = got[0]
        need = {t: s for t, s in go.expect.items() if t in my_topics}
        rt.wait_for(need, timeout, lambda inc: _ingest(ev, rt, inc, inc.msg.header.t))
        if go.final:
            rt.flush_held()
            return
        k = go.header.step
        k_next = k + 1
        trace.mark("go", k)
        out: list = []
        _run_events(node, ev, rt, lambda t: window(t, dt) <= k, out=out)
        trace.mark("stepped", k)
        header = Header(run_id=run_id, sender=node.name, seq=k, step=k, t=step_instant(k, dt))
        sent = dict(rt.bus.sent)
        for topic, msg in out:
            sent[topic] = max(sent.get(topic, -1), msg.header.seq)
        done = ClockDone(header=header, sent=sent)
        last = max((n for n, (topic, _) in enumerate(out) if topic.endswith("/command")), default=None)
        # the done goes last: it lists this window's plans, and a node killed between the
        # done and a plan would leave the agents that wait for that plan stuck (the plant
        # would declare them dead with it). The bus keeps a node's puts in order.
        for n, (topic, msg) in enumerate(out):
            if n != last:
                rt.bus.publish(topic, msg)
        if last is None:
            rt.bus.publish(topics.done(run_id, node.name), done, riders=rt.riders())
        else:
            rt.bus.publish(*out[last], barrier=done, riders=rt.riders())
        trace.mark("sent", k)


def _realtime(node: AgentNode, rt: NodeRuntime, rc: RunClock) -> None:
    """Events when their time comes, until run/end; or until `faults.plant_silence_periods`
    periods pass without any state (the plant is gone): then the agent stops commanding."""
    ev = EventQueue()
    sc = node.sc
    node.keep_to_budget()  # a plug-in's decision that comes too late is a fallback
    silence = sc.faults.plant_silence_periods * sc.dt
    last_state = None  # the silence counts from the first state (the plant may start late)
    while True:
        now = rc.now()
        _run_events(node, ev, rt, lambda t: t <= now, send_time=rc.now)
        # judged only with nothing waiting to be read: a node that was off the CPU for a
        # while has states queued, and the plant is not gone
        if last_state is not None and now - last_state > silence and not rt.waiting():
            print(f"{node.name}: no state for {sc.faults.plant_silence_periods} periods "
                  f"({silence:.1f} s) at t={now:.1f} s: the plant is gone; stopping", flush=True)
            return
        nxt = ev.next_time()
        wait = (nxt - rc.now()) if nxt is not None else 0.2
        inc = rt.get(timeout=max(0.0, min(wait, 0.2, silence)))
        if inc is None:
            continue
        if isinstance(inc.msg, RunEnd):
            return
        if isinstance(inc.msg, PlantState):
            last_state = inc.wall if last_state is None else max(last_state, inc.wall)
        _ingest(ev, rt, inc, inc.wall)


def _going(run_id: str, endpoints: ZenohEndpoints, name: str) -> bool:
    """Does the run's catch-up store (bus.zenoh.catchup: the coordinator's, once the run has
    started) answer? At a first start it cannot: the run waits for this node."""
    from ..bus.zenoh.catchup import fetch

    with open_session(endpoints, name) as session:
        return fetch(session, topics.meta(run_id), 1.0) is not None


def _rejoin(run_id: str, vehicle: int, endpoints: ZenohEndpoints, timeout: float) -> int:
    """A restarted controller back in its running run (real time): the scenario, its own
    last plan (memory and sequence numbers) and its last network event come from the run's
    catch-up store (bus.zenoh.catchup); its partners' plans come with their next step."""
    from ..bus.zenoh.catchup import fetch
    from ..bus.wire.messages import NetEvent, RunMeta
    from ..bus.zenoh.bus import ZenohBus
    from ..scenarios.load import validate

    name = agent_name(vehicle)
    import_solvers()  # only a real-time run can be rejoined
    with open_session(endpoints, name) as session:
        rc = RunClock()
        bus = ZenohBus(session, rc.now)
        raw = None
        deadline = stopwatch() + timeout
        while raw is None and stopwatch() < deadline:  # the links come back within a few retries
            raw = fetch(session, topics.meta(run_id), 1.0)
        if raw is None:
            raise NodeTimeout(f"{name}: rejoin: no run/meta of run {run_id} after {timeout:.0f} s")
        meta = RunMeta.model_validate_json(raw)
        # on the run's clock before the first subscription: every receipt is stamped on it
        # (a state stamped on this process's own clock looked seconds old, and the agent
        # took the plant for gone the moment it rejoined)
        rc.set_origin(meta.t0_unix)
        if meta.clock != "realtime":
            raise NodeTimeout(f"{name}: rejoin: only a real-time run can be rejoined ({meta.clock})")
        sc = validate(meta.scenario, "run/meta.scenario")
        node = AgentNode(sc, vehicle, run_id, stopwatch=stopwatch)
        for key in [*node.subscriptions(), topics.end(run_id), topics.bye(run_id, topics.COORDINATOR)]:
            bus.subscribe(key)
        last = fetch(session, topics.plan(run_id, vehicle), 2.0)
        if last is not None:
            node.resume(Plan.model_validate_json(last))
        ev = fetch(session, topics.net_events(run_id, name), 2.0)
        seq = NetEvent.model_validate_json(ev).header.seq + 1 if ev is not None else 0
        rt = NodeRuntime(bus, run_id, name, None, os.getpid())
        rt.apply_network(sc, seq=seq)
        print(f"{name}: rejoined run {run_id} at t={rc.now():.1f} s, after step {node.last_step}", flush=True)
        try:
            _realtime(node, rt, rc)
        finally:
            rt.count(node.ignored)
            rt.bye(rc.now())
        rt.linger(timeout)
        bus.close()
    return 0
