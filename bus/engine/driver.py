"""One driver for every node in every engine (SPEC §5).

A node is a step function: `on_message(topic, msg, arrival)` stores what came and may
return the instant at which it wants to step; `step(send_time)` returns what it sends.
The `NodeDriver` around it is the same in `simulate`, lockstep and real time:

    transport -> gate (bus.engine.gate) -> deliver: the receiver (network model) ->
    the one event queue (bus.engine.events) -> run: the node's on_message, its step ->
    outbox

What differs between engines is only the clock policy that feeds `deliver` and decides
how far `run` may go: `virtual` (tools.simulate: every driver on one `VirtualClock`),
`lockstep` (bus.zenoh.lockstep: a window per period, in virtual time, over the bus) and
`realtime` (bus.zenoh.realtime: wall time). So lockstep equals `simulate` by construction.
The recorder and the coordinator, which keep no clock of their own, are served: each
message is theirs at its receipt (bus.zenoh.realtime.serve), handed over whole, as it came
off the bus (the recorder logs its bytes).
"""

from __future__ import annotations

from functools import partial
from typing import Callable, Protocol

from pydantic import BaseModel

from ..wire import topics
from .delivery import Receiver
from .events import PRIORITY_COMPUTE, EventQueue, delivery_priority

Send = Callable[[str, BaseModel], None]
Event = Callable[[float], None]  # an event of the queue, called with its time


class Node(Protocol):
    name: str

    def on_message(self, topic: str, msg: BaseModel, arrival: float) -> float | None:
        """Store a message that arrived at `arrival`; the instant of a step it asks for, or None."""

    def step(self, send_time: Callable[[], float] | None = None) -> list[tuple[str, BaseModel]]:
        """Decide, and return what to send (only a node whose `on_message` asks for steps:
        the plant's periods end on its clock policy's word instead)."""


class NodeDriver:
    def __init__(self, node: Node, queue: EventQueue[Event], send: Send, log_net: Send,
                 receiver: Receiver | None = None, send_time: Callable[[], float] | None = None):
        """`queue`: the node's event queue (in `simulate`, the one every driver shares);
        `send`: where what the node sends goes; `log_net`: where the receiver's network
        events go; `receiver`: the network model at this end (None: every message arrives
        when it is received); `send_time`: the clock a real-time step stamps its sends with."""
        self.node = node
        self.queue = queue
        self.send = send
        self.log_net = log_net
        self.receiver = receiver
        self.send_time = send_time
        self._net_topic = topics.net_events(receiver.run_id, receiver.name) if receiver is not None else ""

    def deliver(self, topic: str, msg: BaseModel, received: float) -> None:
        """A message off the transport at `received`: queued at its arrival, at none (the
        network model dropped it) or at two (its duplicate); the model's verdicts logged."""
        if self.receiver is None:
            self.queue.push(received, delivery_priority(topic), partial(self._arrive, topic, msg))
            return
        got = self.receiver.receive(topic, msg, received)
        for event in (got.event, got.again_event):
            if event is not None:
                self.log_net(self._net_topic, event)
        for at in (got.arrival, got.again):
            if at is not None:
                self.queue.push(at, delivery_priority(topic), partial(self._arrive, topic, msg))

    def _arrive(self, topic: str, msg: BaseModel, t: float) -> None:
        due = self.node.on_message(topic, msg, t)
        if due is not None:
            self.queue.push(due, PRIORITY_COMPUTE, self._step)  # after every delivery of its instant

    def _step(self, t: float) -> None:
        for topic, msg in self.node.step(self.send_time):
            self.send(topic, msg)

    def run(self, ok: Callable[[float], bool]) -> None:
        """Run every queued event whose time satisfies `ok`, in the one order; events they
        queue take their place in it."""
        for t, event in self.queue.pop_until(ok):
            event(t)

    def run_before(self, t: float) -> None:
        """Run every queued event before instant `t` (a period's, up to its end)."""
        self.run(lambda at: at < t)

    def next_time(self) -> float | None:
        return self.queue.next_time()
