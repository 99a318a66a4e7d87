"""A run's identity, without a bus: its id, the nodes taking part and its run/meta (the
first message of every log). The in-memory engine and the Zenoh coordinator share them."""

from __future__ import annotations

import uuid

from ..scenarios.plugins import origin
from ..scenarios.schema import CONTROLLER_KINDS, Scenario
from .wire import topics
from .wire.messages import Header, RunMeta

NAME = topics.COORDINATOR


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
    )
