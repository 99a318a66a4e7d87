"""Event ordering, one rule for every engine (STYLE 7): events are taken in the order
`(time, priority, insertion sequence)`, simpy's rule, so equal times never depend on a
heap's whims. `simulate`'s virtual clock, the Zenoh agents (lockstep and real time) and
replay all queue their events here, which is why lockstep equals `simulate` bit for bit.

At one instant: deliveries first (plans, commands, states), then the plant's period
timer, then the agents' steps, so a step sees every message that arrived by its time.
An instant is a whole number of nanoseconds (`scenarios.instants`), so that two ways
of reaching one (a send time plus a delay, a step's `k * dt`) are the same instant.
"""

from __future__ import annotations

import heapq
import itertools
from typing import Callable, Generic, Iterator, TypeVar

_DELIVERY = {"plan": 0, "command": 1, "state": 2}
PRIORITY_TIMER = 3
PRIORITY_COMPUTE = 4

Item = TypeVar("Item")


def delivery_priority(topic: str) -> int:
    """Where a delivery on `topic` goes among the events of one instant."""
    return _DELIVERY.get(topic.rsplit("/", 1)[-1], 1)


class EventQueue(Generic[Item]):
    def __init__(self) -> None:
        self._heap: list[tuple[float, int, int, Item]] = []
        self._count = itertools.count()

    def push(self, t: float, priority: int, item: Item) -> None:
        heapq.heappush(self._heap, (t, priority, next(self._count), item))

    def next_time(self) -> float | None:
        """The time of the next event (None when there is none)."""
        return self._heap[0][0] if self._heap else None

    def pop(self) -> tuple[float, Item] | None:
        """(time, item) of the next event, removed; None when there is none."""
        if not self._heap:
            return None
        t, _prio, _n, item = heapq.heappop(self._heap)
        return t, item

    def pop_until(self, ok: Callable[[float], bool]) -> Iterator[tuple[float, Item]]:
        """(time, item) of every event whose time satisfies `ok`, in order; events pushed
        meanwhile take their place in the order."""
        while self._heap and ok(self._heap[0][0]):
            t, _prio, _n, item = heapq.heappop(self._heap)
            yield t, item

    def __len__(self) -> int:
        return len(self._heap)
