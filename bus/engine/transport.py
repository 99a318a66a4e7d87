"""The engine seam: what a node shell needs from time and from the bus, whichever engine
runs it.

| interface   | in memory (`simulate`)        | Zenoh (`emulate`, compose)                |
| ----------- | ----------------------------- | ----------------------------------------- |
| `Clock`     | `memory.VirtualClock`         | `clock.RunClock` (real time); lockstep runs on message times |
| `Transport` | `memory.MemoryBus`            | `zenoh_bus.ZenohBus`                      |

Both transports publish with `publish(topic, msg)`, and on the receiving side both hand
what comes to the receiving node's `driver.NodeDriver`, which applies the network model
(`delivery.Receiver`) and takes what arrives in the one order of `events.EventQueue`.
They differ, on purpose, in how a message reaches the driver: the in-memory bus hands it
over when it is published (virtual time: received as sent); Zenoh's callback only
enqueues (STYLE 9) and the clock policy (bus.zenoh.lockstep, bus.zenoh.realtime) drains
the inbox through the gate (`runtime.NodeRuntime`) into the driver.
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
