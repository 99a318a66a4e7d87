"""In-process transport in virtual time: a discrete-event bus for `coopcruise simulate`.

Events are ordered by `(time, priority, sequence)` (simpy's rule: ties broken by
insertion order), so a run is deterministic. Publishing records the message, then hands it to
each subscriber after the network model's delay for that link (or drops it), through the
same `bus.delivery.Receiver` the Zenoh transport uses, recording every applied delay and
drop on `net/<receiver>/events`.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass
from typing import Callable

from pydantic import BaseModel

from . import topics
from .delivery import Receiver
from .network import NetworkModel

Handler = Callable[[str, BaseModel, float], None]

# At one instant: deliveries first (plans, commands, states), then the plant's period
# timer, then the agents' steps, so a step sees every message that arrived by its time.
_PRIORITY = {"plan": 0, "command": 1, "state": 2}
PRIORITY_TIMER = 3
PRIORITY_COMPUTE = 4


def delivery_priority(topic: str) -> int:
    """Where a delivery on `topic` goes among the events of one instant (the lockstep
    agents order their own events by the same rule)."""
    return _PRIORITY.get(topic.rsplit("/", 1)[-1], 1)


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
        self._receivers: dict[str, Receiver] = {}

    def subscribe(self, topic: str, name: str, handler: Handler) -> None:
        self._subs.setdefault(topic, []).append(_Sub(name, handler))
        self._receivers.setdefault(name, Receiver(self.run_id, name, self.network))

    def publish(self, topic: str, msg: BaseModel) -> None:
        self.record(topic, msg)
        prio = delivery_priority(topic)
        for sub in self._subs.get(topic, ()):
            got = self._receivers[sub.name].receive(topic, msg, self.clock.now)
            if got.event is not None:
                self.record(topics.net_events(self.run_id, sub.name), got.event)
            if got.arrival is not None:
                self.clock.at(got.arrival, prio, lambda s=sub, a=got.arrival: s.handler(topic, msg, a))
