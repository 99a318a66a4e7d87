"""A run's identity, without a bus: its id, the nodes taking part and its run/meta (the
first message of every log). The in-memory engine and the Zenoh coordinator share them."""

from __future__ import annotations

import uuid

from ..scenarios.plugins import origin
from ..scenarios.schema import CONTROLLER_KINDS, Scenario
from .wire import topics
from .wire.messages import Header, RunMeta

NAME = topics.COORDINATOR

# What a run of a given scenario computes, as of this code: raised by every change that
# alters it, so that a rerun redoes the runs an earlier revision made instead of mixing
# them with new ones (each record says which revision made it; none: 1). 2: instants in
# whole nanoseconds (bus.engine.events.instant), so a delay that reaches a step is in time for it.
# 3: a bargain whose reduced rows are square is finished by one solve instead of Newton's
# iterations (agents.exact._newton_free): the same optimum, different in its last bits.
# 4: a shifted plan's horizon, and a vehicle's initial state before its first plan, are
# carried on at constant speed (SPEC §2, controller.plan_tail; "hold" gives the runs of 3).
# 5: the exact finish stops at a vertex (as many working rows as moves) and measures a row of
# no size against the program's largest (agents.certificate.ROW_FLOOR): a vehicle standing at its
# speed bound gets a certified decision instead of a fallback (the runs without one are as in 4);
# a collision ends the run as `collided` (faults.on_collision = "stop", the default).
# 6: a vehicle on the plant's fallback for longer than faults.uncontrolled_s ends the run as
# `uncontrolled` (faults.on_uncontrolled = "stop", the default); the runs without one are as in 5.
# 7: beta stays BETA_FLOOR of the cost scale above psi (agents.disagreement): a run of more
# than about two minutes of agreement (a bargain's beta at 1e-100 of its scale) differs
# from 6 from there on; one of six minutes no longer ends with an undefined certificate.
ENGINE_REVISION = 7


def new_run_id() -> str:
    return uuid.uuid4().hex[:12]


def node_names(n: int) -> list[str]:
    """Every node of an n-vehicle run, in start order (the coordinator first: it listens
    before any other starts)."""
    return [NAME, "recorder", "plant", *[f"agent/{i}" for i in range(n)]]


def run_meta(scenario: Scenario, run_id: str, engine: str, clock: str, nodes: list[str], pids=None,
             t0_unix: float = 0.0) -> RunMeta:
    from .. import __version__

    return RunMeta(
        header=Header(run_id=run_id, sender=NAME, seq=0, step=0, t=0.0),
        scenario=scenario.model_dump(mode="json"), seed=scenario.seed, engine=engine, clock=clock,
        version=__version__, nodes=list(nodes), pids=dict(pids or {}), t0_unix=t0_unix,
        plugin=None if scenario.controller.kind in CONTROLLER_KINDS else origin(scenario.controller.kind),
        engine_revision=ENGINE_REVISION,
    )
