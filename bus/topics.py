"""Topic names: Zenoh key expressions and MCAP topics are the same strings (SPEC §6),
all under `coopcruise/<run_id>/`, so two runs never see each other's messages."""

from __future__ import annotations

import functools
import re

from . import messages as m

PREFIX = "coopcruise"
COORDINATOR = "coordinator"  # the node that runs the run protocol (hellos, run/meta, start, end)


def root(run_id: str) -> str:
    return f"{PREFIX}/{run_id}"


def meta(run_id: str) -> str:
    return f"{root(run_id)}/run/meta"


def end(run_id: str) -> str:
    return f"{root(run_id)}/run/end"


def state(run_id: str, i: int) -> str:
    return f"{root(run_id)}/plant/{i}/state"


def tick(run_id: str) -> str:
    return f"{root(run_id)}/plant/tick"


def command(run_id: str, i: int) -> str:
    return f"{root(run_id)}/vehicle/{i}/command"


def plan(run_id: str, i: int) -> str:
    return f"{root(run_id)}/vehicle/{i}/plan"


def net_events(run_id: str, receiver: str) -> str:
    """What the network model did to the messages one node received (one sender per topic,
    like every topic, so a sequence number names a message)."""
    return f"{root(run_id)}/net/{receiver}/events"


def hello(run_id: str, name: str) -> str:
    return f"{root(run_id)}/node/{name}/hello"


def bye(run_id: str, name: str) -> str:
    return f"{root(run_id)}/node/{name}/bye"


def run_topics(run_id: str) -> str:
    """Key expression matching run/meta and run/end."""
    return f"{root(run_id)}/run/*"


def nodes(run_id: str) -> str:
    """Key expression matching every node's hello and bye."""
    return f"{root(run_id)}/node/**"


def go(run_id: str) -> str:
    return f"{root(run_id)}/clock/go"


def done(run_id: str, name: str) -> str:
    return f"{root(run_id)}/clock/done/{name}"


def dones(run_id: str) -> str:
    """Key expression matching every node's clock/done."""
    return f"{root(run_id)}/clock/done/**"


def everything(run_id: str) -> str:
    """Key expression matching every topic of one run."""
    return f"{root(run_id)}/**"


_KINDS = [
    (re.compile(r"/run/meta$"), m.RunMeta),
    (re.compile(r"/run/end$"), m.RunEnd),
    (re.compile(r"/plant/\d+/state$"), m.PlantState),
    (re.compile(r"/plant/tick$"), m.Tick),
    (re.compile(r"/vehicle/\d+/command$"), m.Command),
    (re.compile(r"/vehicle/\d+/plan$"), m.Plan),
    (re.compile(r"/net/.+/events$"), m.NetEvent),
    (re.compile(r"/node/.+/hello$"), m.Hello),
    (re.compile(r"/node/.+/bye$"), m.Bye),
    (re.compile(r"/clock/go$"), m.ClockGo),
    (re.compile(r"/clock/done/.+$"), m.ClockDone),
]


@functools.lru_cache(maxsize=4096)
def model_for(topic: str) -> type:
    """The message model recorded on a topic (raises KeyError for an unknown topic)."""
    for pattern, model in _KINDS:
        if pattern.search(topic):
            return model
    raise KeyError(topic)


def schema_name(model: type) -> str:
    return f"coopcruise.{model.__name__}"
