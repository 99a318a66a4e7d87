"""In-process transport in virtual time: a discrete-event bus for `coopcruise simulate`.

Every driver (bus.engine.driver) of the run queues its events on one `VirtualClock`, in
the one order of `bus.engine.events` (time, priority, insertion order), so a run is
deterministic. Publishing records the message, then hands it at once (virtual time: a
message is received when it is sent) to the driver of every subscriber, whose receiver
applies the network model's delay or drop, as on Zenoh.
"""

from __future__ import annotations

from typing import Callable

from pydantic import BaseModel

from .driver import Event, NodeDriver
from .events import EventQueue


class VirtualClock:
    """Virtual time: `now()` is the time of the event being run; `queue` is the one event
    queue of every driver of the run; `at` queues an event of the run's own (a timer)."""

    def __init__(self) -> None:
        self._now = 0.0
        self.queue: EventQueue[Event] = EventQueue()

    def now(self) -> float:
        return self._now

    def at(self, t: float, priority: int, event: Event) -> None:
        self.queue.push(t, priority, event)

    def run(self, until: Callable[[], bool]) -> None:
        pop = self.queue.pop
        while not until():
            got = pop()
            if got is None:
                return
            self._now, event = got
            event(self._now)


class MemoryBus:
    def __init__(self, clock: VirtualClock, record: Callable[[str, BaseModel], None]):
        self.clock = clock
        self.record = record
        self._subs: dict[str, list[NodeDriver]] = {}

    def subscribe(self, topic: str, driver: NodeDriver) -> None:
        self._subs.setdefault(topic, []).append(driver)

    def publish(self, topic: str, msg: BaseModel) -> None:
        self.record(topic, msg)
        now = self.clock.now()
        for driver in self._subs.get(topic, ()):
            driver.deliver(topic, msg, now)
