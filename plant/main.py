"""`coopcruise node plant`: the plant node on Zenoh, the clock master of the run.

The `PlantNode` runs in its `NodeDriver` (bus.engine.driver) on the run's clock policy:
lockstep (bus.zenoh.lockstep: it leads the barrier of each period) or real time
(bus.zenoh.realtime: it ticks every period of run time).
"""

from __future__ import annotations

from ..bus.wire import topics
from ..scenarios.instants import step_instant
from ..bus.zenoh import lockstep, realtime
from ..bus.zenoh.runtime import node_driver, zenoh_node
from ..bus.zenoh.bus import ZenohEndpoints
from .node import PlantNode

NAME = topics.PLANT


def main(run_id: str, endpoints: ZenohEndpoints, timeout: float = 60.0) -> int:
    """The plant of the run that the coordinator's run/meta describes."""
    takes: set[str] = set()

    def keys(meta, sc):
        commands = [topics.command(run_id, i) for i in range(sc.n_vehicles)]
        takes.update(commands)
        return [*commands, topics.dones(run_id)]

    def sends(meta, sc):
        return [*(topics.state(run_id, i) for i in range(sc.n_vehicles)), topics.tick(run_id), topics.end(run_id),
                topics.net_events(run_id, NAME), *([topics.go(run_id)] if meta.clock == "lockstep" else [])]

    # the clock starts once every node has what it needs (zenoh_node: they all acknowledged the start)
    with zenoh_node(endpoints, run_id, NAME, keys, timeout, sends) as (rt, rc, meta, scenario):
        plant = PlantNode(scenario, run_id)
        driver = node_driver(rt, plant, scenario)
        try:
            if meta.clock == "lockstep":
                lockstep.lead(driver, rt, scenario, takes, timeout)
            else:
                rc.set_origin(rt.start.t0_unix)  # the start the coordinator announced
                realtime.lead(driver, rt, rc, scenario, takes)
        finally:
            rt.bye(rc.now() if meta.clock == "realtime" else step_instant(plant.k, scenario.dt))
    return 0
