"""The network model as applied by a receiving node, one code path for every transport.

A message physically reaches a node at `received` (virtual time in `simulate` and
lockstep, run wall time in realtime); the network model decides, from the message's
identity alone, whether it is dropped and what delay it gets. It counts as arrived at its
send time (its header's `t`) plus that delay (an `instant`, so that a delay which reaches a
step's instant is that instant): one that came in earlier is held until then,
so the bus's own latency is not added to the model's; one that came in later (the bus was
slower than the model) counts from its receipt, and the excess is logged (`late_ms`).
In virtual time a message is received when it is sent, so the delay applied is the draw,
exactly. Every decision on a non-ideal link becomes a `NetEvent`, so a log shows what the
network did to each message.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

from ..wire import topics
from ...scenarios.instants import instant
from ..wire.messages import Header, NetEvent
from .network import PLANT_ID, NetworkModel


def node_id(name: str) -> int:
    """Numeric id of a node in the network model's seed: the plant, or the vehicle id."""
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


# only these cross a network link; everything else (meta, ticks, clocks) is ideal
NETWORKED = ("state", "command", "plan")


@dataclass(frozen=True)
class Arrival:
    arrival: float | None  # None: dropped
    event: NetEvent | None  # what to log, for a non-ideal link
    again: float | None = None  # a second copy's arrival (the network model's duplicate)
    again_event: NetEvent | None = None  # its own event: the same message, its own delay


class Receiver:
    def __init__(self, run_id: str, name: str, network: NetworkModel, seq: int = 0):
        """`seq`: the first sequence number of its network events (a node that rejoins a
        run goes on from its predecessor's)."""
        self.run_id = run_id
        self.name = name
        self.network = network
        self._seq = seq
        self._net_sender = f"{name}/net"
        self._routes: dict[tuple[str, str], tuple | None] = {}

    def _route(self, topic: str, sender: str) -> tuple | None:
        """What the network model needs of a (topic, sender) pair, None where the model
        leaves its messages alone: (link, sender id, receiver id, topic kind)."""
        key = (topic, sender)
        if key not in self._routes:
            kind = topic.rsplit("/", 1)[-1]
            link = link_class(sender, self.name)
            ideal = kind not in NETWORKED or sender in (topics.COORDINATOR, "recorder")
            if not ideal:
                ideal = self.network.is_ideal(link, node_id(sender), node_id(self.name))
            self._routes[key] = None if ideal else (link, node_id(sender), node_id(self.name), topic_kind(topic))
        return self._routes[key]

    def receive(self, topic: str, msg, received: float) -> Arrival:
        h = msg.header
        route = self._route(topic, h.sender)
        if route is None:
            return Arrival(received, None)
        link, sender_id, receiver_id, kind = route
        fate = self.network.deliver(link, sender_id, receiver_id, kind, h.seq, h.t)
        arrival, event = self._arrival(topic, msg, link, fate.dropped, fate.delay_s, received)
        if fate.again_s is None:
            return Arrival(arrival, event)
        again, again_event = self._arrival(topic, msg, link, False, fate.again_s, received)
        return Arrival(arrival, event, again, again_event)

    def _arrival(self, topic: str, msg, link: str, dropped: bool, delay_s: float, received: float):
        h = msg.header
        due = instant(h.t + delay_s)
        late = 0.0 if dropped else max(0.0, received - due)
        event = NetEvent(
            header=Header(run_id=self.run_id, sender=self._net_sender, seq=self._seq, step=h.step, t=received),
            topic=topic, msg_sender=h.sender, msg_seq=h.seq, receiver=self.name, link=link,
            delay_ms=None if dropped else delay_s * 1e3, dropped=dropped, late_ms=late * 1e3,
        )
        self._seq += 1
        return (None if dropped else max(due, received)), event
