"""`coopcruise node agent --vehicle I`: one vehicle's controller on Zenoh.

The `AgentNode` runs in its `NodeDriver` (bus.engine.driver), as in `simulate`, on the
run's clock policy: lockstep (bus.zenoh.lockstep) or real time (bus.zenoh.realtime).
Zenoh's callbacks only queue what comes; the policy hands it to the driver.
"""

from __future__ import annotations

import os

from ..bus.wire import topics
from ..settings import settings
from ..bus.engine.clock import RunClock, stalls_count, stopwatch
from ..bus.wire.messages import Plan
from ..bus.zenoh import lockstep, realtime
from ..bus.zenoh.runtime import NodeRuntime, NodeTimeout, node_driver, zenoh_node
from ..bus.zenoh.bus import ZenohEndpoints, open_session
from ..bus.zenoh.presence import Presence, publishers_on_bus
from .node import AgentNode, agent_name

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

    def sends(meta, sc):
        return [topics.plan(run_id, vehicle), topics.command(run_id, vehicle), topics.net_events(run_id, name),
                *([topics.done(run_id, name)] if meta.clock == "lockstep" else [])]

    with zenoh_node(endpoints, run_id, name, keys, timeout, sends) as (rt, rc, meta, scenario):
        node, takes = found["node"], found["topics"]
        driver = node_driver(rt, node, scenario)
        try:
            if meta.clock == "lockstep":
                lockstep.follow(driver, rt, scenario, takes, timeout)
            else:
                rc.set_origin(rt.start.t0_unix)  # the start the coordinator announced
                node.keep_to_budget()  # a plug-in's decision that comes too late is a fallback
                realtime.follow(driver, rt, rc, scenario, takes)
        finally:
            rt.reporter.count(node.ignored)  # reported with what was dropped on decoding
            rt.bye(rc.now() if meta.clock == "realtime" else 0.0)
    return 0


def import_solvers() -> None:
    """The solvers' backends, which the programs import on first use (a run seldom needs
    them), imported now: in real time, an agent's first fallback to Clarabel must not stall
    its step for the imports. In lockstep a stall costs no virtual time, so an
    agent the starter forked for a lockstep run leaves them for their first use; one forked
    for a real-time run has them already (tools.starter)."""
    import clarabel  # noqa: F401
    import qpsolvers  # noqa: F401
    import scipy.sparse  # noqa: F401


class NoSuchVehicle(ValueError):
    """The run has no vehicle of that index (one line)."""


def _going(run_id: str, endpoints: ZenohEndpoints, name: str) -> bool:
    """Does the run's catch-up store (bus.zenoh.catchup: the coordinator's, once the run has
    started) answer? At a first start it cannot: the run waits for this node."""
    from ..bus.zenoh.catchup import fetch

    with open_session(endpoints, name) as session:
        return fetch(session, topics.meta(run_id), 1.0) is not None


def _rejoin(run_id: str, vehicle: int, endpoints: ZenohEndpoints, timeout: float) -> int:
    """A restarted controller back in its running run: the scenario, its own last plan
    (memory and sequence numbers) and its last network event come from the run's catch-up
    store (bus.zenoh.catchup). In real time its partners' plans come with their next step;
    in lockstep it takes what they sent since its last plan from their publishers' caches
    and comes back at the next window (bus.zenoh.lockstep)."""
    from ..bus.zenoh.catchup import fetch
    from ..bus.wire.messages import NetEvent, RunMeta
    from ..bus.zenoh.bus import ZenohBus
    from ..scenarios.load import validate

    name = agent_name(vehicle)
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
        realtime_run = meta.clock == "realtime"
        if realtime_run:
            import_solvers()
            # on the run's clock before the first subscription: every receipt is stamped on it
            # (a state stamped on another clock would look old, the plant gone)
            rc.set_origin(meta.t0_unix)
        sc = validate(meta.scenario, "run/meta.scenario")
        node = AgentNode(sc, vehicle, run_id, stopwatch=stopwatch)
        present: set[str] = set()
        if not realtime_run:  # its partners' caches and the plant within reach before it asks (a partner
            # gone for good, too, must leave time for the plant's wait for this node: lockstep_dead_s)
            present = publishers_on_bus(session, run_id, {topics.PLANT, *(agent_name(j) for j in node.reads)},
                                        min(timeout, sc.faults.lockstep_dead_s / 2))
        for key in node.subscriptions():  # lockstep: the plans its partners sent while it was gone too
            bus.subscribe(key, history=not realtime_run and key.endswith("/plan"))
        for key in [topics.end(run_id), topics.bye(run_id, topics.COORDINATOR)] + ([] if realtime_run else [topics.go(run_id)]):
            bus.subscribe(key)
        last = fetch(session, topics.plan(run_id, vehicle), 2.0)
        if last is not None:
            node.resume(Plan.model_validate_json(last))
        ev = fetch(session, topics.net_events(run_id, name), 2.0)
        seq = NetEvent.model_validate_json(ev).header.seq + 1 if ev is not None else 0
        rt = NodeRuntime(bus, run_id, name, os.getpid())
        coordinator = Presence(session, run_id, topics.COORDINATOR, rc.now)
        driver = node_driver(rt, node, sc, seq=seq)
        takes = set(node.subscriptions())
        try:
            if realtime_run:
                print(f"{name}: rejoined run {run_id} at t={rc.now():.1f} s, after step {node.last_step}", flush=True)
                node.keep_to_budget()
                realtime.follow(driver, rt, rc, sc, takes)
            else:
                print(f"{name}: rejoining run {run_id} after step {node.last_step}", flush=True)
                partners = [topics.plan(run_id, j) for j in node.reads if agent_name(j) in present]
                lockstep.follow(driver, rt, sc, takes, timeout, rejoin=lockstep.Rejoin(
                    node.last_step, _newest(session, partners)))
        finally:
            rt.reporter.count(node.ignored)
            rt.bye(rc.now() if realtime_run else 0.0)
        rt.linger(timeout, coordinator=coordinator)
        bus.close()
    return 0


def _newest(session, keys: list[str]) -> dict[str, int]:
    """The sequence number of the newest plan the catch-up store holds on each of `keys`."""
    from ..bus.zenoh.catchup import fetch

    found = {key: fetch(session, key, 2.0) for key in keys}
    return {key: Plan.model_validate_json(raw).header.seq for key, raw in found.items() if raw is not None}
