"""In-process transport in virtual time: a discrete-event bus for `coopcruise simulate`.

Events are ordered by the one rule of `bus.engine.events` (time, priority, insertion order), so
a run is deterministic. Publishing records the message, then hands it to
each subscriber after the network model's delay for that link (or drops it), through the
same `bus.engine.delivery.Receiver` the Zenoh transport uses, recording every applied delay and
drop on `net/<receiver>/events`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

from pydantic import BaseModel

from ..wire import topics
from .delivery import Receiver
from .events import EventQueue, delivery_priority
from .network import NetworkModel

Handler = Callable[[str, BaseModel, float], None]


class VirtualClock:
    """Virtual time: `now()` is the time of the event being run; `at` queues a call in
    the one event order (bus.engine.events)."""

    def __init__(self) -> None:
        self._now = 0.0
        self._events: EventQueue[Callable[[], None]] = EventQueue()

    def now(self) -> float:
        return self._now

    def at(self, t: float, priority: int, fn: Callable[[], None]) -> None:
        self._events.push(t, priority, fn)

    def run(self, until: Callable[[], bool]) -> None:
        pop = self._events.pop
        while not until():
            got = pop()
            if got is None:
                return
            self._now, fn = got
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
            got = self._receivers[sub.name].receive(topic, msg, self.clock.now())
            for event in (got.event, got.again_event):
                if event is not None:
                    self.record(topics.net_events(self.run_id, sub.name), event)
            for at in (got.arrival, got.again):
                if at is not None:
                    self.clock.at(at, prio, lambda s=sub, a=at: s.handler(topic, msg, a))
