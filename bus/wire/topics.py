"""Topic names: Zenoh key expressions and MCAP topics are the same strings (SPEC §6),
all under `coopcruise/<run_id>/`, so two runs never see each other's messages."""

from __future__ import annotations

import functools
import re

from . import messages as m

PREFIX = "coopcruise"
COORDINATOR = "coordinator"  # the node that runs the run protocol (hellos, run/meta, start, end)


def gave_up(msg) -> bool:
    """The coordinator's word that the run will not start or go on: its bye, whose reason
    begins "failed" and says why."""
    return isinstance(msg, m.Bye) and msg.header.sender == COORDINATOR and msg.reason.startswith("failed")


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


def presence(run_id: str, name: str) -> str:
    """The key of node `name`'s liveliness token (bus.zenoh.presence): not a topic."""
    return f"{root(run_id)}/node/{name}/alive"


def diagnostics(run_id: str, name: str) -> str:
    return f"{root(run_id)}/node/{name}/diagnostics"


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


def agent(i: int) -> str:
    """The node name of vehicle i's agent."""
    return f"agent/{i}"


PLANT = "plant"
RECORDER = "recorder"


def owned(name: str, run_id: str = "*") -> list[str]:
    """The key expressions only node `name` may publish on (`run_id` "*": any run). The
    plant owns the states, the ticks, the lockstep go and run/end (its last word); the
    coordinator run/meta; agent i its vehicle's command and plan and its lockstep done;
    every node its own hello and bye and the network events of what it received."""
    mine = [f"{root(run_id)}/node/{name}/**", f"{net_events(run_id, name)}"]
    if name == PLANT:
        return [*mine, f"{root(run_id)}/plant/**", go(run_id), end(run_id)]
    if name == COORDINATOR:
        return [*mine, meta(run_id)]
    if name.startswith("agent/"):
        i = int(name.split("/", 1)[1])
        return [*mine, f"{root(run_id)}/vehicle/{i}/**", done(run_id, name)]
    return mine


_OWNER = [
    (re.compile(r"/plant/(\d+/state|tick)$"), lambda m: PLANT),
    (re.compile(r"/(clock/go|run/end)$"), lambda m: PLANT),
    (re.compile(r"/run/meta$"), lambda m: COORDINATOR),
    (re.compile(r"/vehicle/(\d+)/(command|plan)$"), lambda m: agent(int(m.group(1)))),
    (re.compile(r"/clock/done/(.+)$"), lambda m: m.group(1)),
    (re.compile(r"/node/(.+)/(hello|bye|diagnostics)$"), lambda m: m.group(1)),
    (re.compile(r"/net/(.+)/events$"), lambda m: f"{m.group(1)}/net"),
]


@functools.lru_cache(maxsize=4096)
def owner(topic: str) -> str | None:
    """The header sender a message on `topic` must carry (None for an unknown topic); a
    network event's sender is its receiver's name plus `/net`."""
    for pattern, who in _OWNER:
        hit = pattern.search(topic)
        if hit:
            return who(hit)
    return None


def node_of(topic: str) -> str:
    """The node that publishes on `topic` ("" for an unknown one): its owner, and for a
    network event its receiver."""
    return (owner(topic) or "").removesuffix("/net")


_VEHICLE = re.compile(r"/(?:plant/(\d+)/state|vehicle/(\d+)/(?:command|plan))$")


@functools.lru_cache(maxsize=4096)
def vehicle_of(topic: str) -> int | None:
    """The vehicle a state, command or plan topic is about (None for other topics)."""
    hit = _VEHICLE.search(topic)
    return None if hit is None else int(hit.group(1) or hit.group(2))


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
    (re.compile(r"/node/.+/diagnostics$"), m.Diagnostics),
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
