"""In-process transport in virtual time: a discrete-event bus for `coopcruise simulate`.

Events are ordered by `(time, priority, sequence)` (simpy's rule: ties broken by
insertion order), so a run is deterministic. Publishing records the message, then hands a
copy to each subscriber after the network model's delay for that link (or drops it),
recording every applied delay and drop on `net/events`.
"""

from __future__ import annotations

import heapq
import zlib
from dataclasses import dataclass
from typing import Callable

from pydantic import BaseModel

from . import topics
from .messages import Header, NetEvent
from .network import PLANT_ID, NetworkModel

Handler = Callable[[str, BaseModel, float], None]

# At one instant: deliveries first (plans, commands, states), then the plant's period
# timer, then the agents' steps, so a step sees every message that arrived by its time.
_PRIORITY = {"plan": 0, "command": 1, "state": 2}
PRIORITY_TIMER = 3
PRIORITY_COMPUTE = 4
NETWORK = "network"


def node_id(name: str) -> int:
    """Numeric id of a node in the network model's seed."""
    return PLANT_ID if name == "plant" else int(name.rsplit("/", 1)[-1])


def link_class(sender: str, receiver: str) -> str:
    if sender == "plant":
        return "sensor"
    if receiver == "plant":
        return "actuation"
    return "v2v"


def topic_kind(topic: str) -> int:
    """Stable number for a topic (without its run prefix), part of the delivery seed."""
    return zlib.crc32(topic.split("/", 2)[-1].encode())


class VirtualClock:
    def __init__(self) -> None:
        self.now = 0.0
        self._queue: list[tuple[float, int, int, Callable[[], None]]] = []
        self._seq = 0

    def at(self, t: float, priority: int, fn: Callable[[], None]) -> None:
        heapq.heappush(self._queue, (t, priority, self._seq, fn))
        self._seq += 1

    def run(self, until: Callable[[], bool]) -> None:
        while self._queue and not until():
            t, _, _, fn = heapq.heappop(self._queue)
            self.now = t
            fn()


@dataclass(frozen=True)
class _Sub:
    name: str
    handler: Handler


class MemoryBus:
    def __init__(self, run_id: str, clock: VirtualClock, network: NetworkModel, record: Callable[[str, BaseModel], None]):
        self.run_id = run_id
        self.clock = clock
        self.network = network
        self.record = record
        self._subs: dict[str, list[_Sub]] = {}
        self._net_seq = 0

    def subscribe(self, topic: str, name: str, handler: Handler) -> None:
        self._subs.setdefault(topic, []).append(_Sub(name, handler))

    def publish(self, topic: str, msg: BaseModel) -> None:
        self.record(topic, msg)
        sender = msg.header.sender
        kind = topic.rsplit("/", 1)[-1]
        prio = _PRIORITY.get(kind, 1)
        for sub in self._subs.get(topic, ()):
            link = link_class(sender, sub.name)
            fate = self.network.deliver(link, node_id(sender), node_id(sub.name), topic_kind(topic), msg.header.seq)
            if not self.network.is_ideal(link):
                self._net_event(topic, msg, sub.name, link, fate.delay_s, fate.dropped)
            if fate.dropped:
                continue
            arrival = self.clock.now + fate.delay_s
            self.clock.at(arrival, prio, lambda s=sub, a=arrival: s.handler(topic, msg, a))

    def _net_event(self, topic: str, msg: BaseModel, receiver: str, link: str, delay_s: float, dropped: bool) -> None:
        h = msg.header
        ev = NetEvent(
            header=Header(run_id=self.run_id, sender=NETWORK, seq=self._net_seq, step=h.step, t=self.clock.now),
            topic=topic, msg_sender=h.sender, msg_seq=h.seq, receiver=receiver, link=link,
            delay_ms=None if dropped else delay_s * 1e3, dropped=dropped,
        )
        self._net_seq += 1
        self.record(topics.net_events(self.run_id), ev)
