"""The engine seam: what a node shell needs from time and from the bus, whichever engine
runs it.

| interface   | in memory (`simulate`)        | Zenoh (`emulate`, compose)                |
| ----------- | ----------------------------- | ----------------------------------------- |
| `Clock`     | `memory.VirtualClock`         | `clock.RunClock` (real time); lockstep runs on message times |
| `Transport` | `memory.MemoryBus`            | `zenoh_bus.ZenohBus`                      |

Both transports publish with `publish(topic, msg)` and keep the same two rules on the
receiving side: the network model is applied by `delivery.Receiver` at the receiver, and
what arrives is taken in the one order of `events.EventQueue`. They differ, on purpose, in
how a message reaches its node: the in-memory bus calls the subscriber's handler at the
message's arrival in virtual time; Zenoh's callback only enqueues (STYLE 9) and the node's
shell (`runtime.NodeRuntime`) drains the inbox into the node's event queue.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

from pydantic import BaseModel


@runtime_checkable
class Clock(Protocol):
    def now(self) -> float:
        """Seconds of the run: virtual, or wall time since the run's origin."""


@runtime_checkable
class Transport(Protocol):
    def publish(self, topic: str, msg: BaseModel) -> None:
        """Send `msg` on `topic` (a key expression under coopcruise/<run id>/)."""
