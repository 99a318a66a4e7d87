"""The Zenoh transport: configuration, and a session wrapper whose callbacks only enqueue.

Embedded default: peer mode on loopback, explicit endpoints, multicast scouting off (the
launcher gives every node its own port and each node connects to the ones started before
it: one link per pair, gossip off). For containers and several hosts
the mode and endpoints come from a Zenoh config file or the environment:

* `COOPCRUISE_ZENOH_CONFIG`: a Zenoh JSON5 config file (then nothing else is changed but
  the authentication),
* `COOPCRUISE_ZENOH_KEYS`: a keys folder (`coopcruise keys`): the node authenticates as
  itself, and where the folder holds the dictionary it checks its peers and applies the
  access rules (`bus.zenoh.access`),
* `COOPCRUISE_ZENOH_MODE` (`peer` or `client`), `COOPCRUISE_ZENOH_CONNECT` and
  `COOPCRUISE_ZENOH_LISTEN` (comma-separated endpoints such as `tcp/router:7447`),
  `COOPCRUISE_ZENOH_GOSSIP=0` to turn gossip scouting off (the launcher's explicit mesh).

Command-line options of `coopcruise node ...` take precedence over the environment.
"""

from __future__ import annotations

import json
import queue
import socket
from dataclasses import dataclass

import zenoh
from zenoh import ext as zenoh_ext

from pydantic import BaseModel

from ...settings import settings
from .access import KeysError, zenoh_auth
from ..wire.messages import ClockDone, ClockGo
from ..wire.topics import model_for, node_of

CLIENT_CONNECT_MS = 30_000  # how long a client's open() waits for its router
# what every publisher keeps of each of its topics for a subscriber that joins late or
# missed some (zenoh.ext's advanced publisher cache): at 10 Hz, two minutes. A recorder
# that is restarted within that loses nothing (bus.log.node)
HISTORY_SAMPLES = 1200


@dataclass(frozen=True)
class ZenohEndpoints:
    mode: str = "peer"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    config_file: str | None = None
    gossip: bool = True
    keys: str | None = None  # a keys folder (bus.zenoh.access): authenticate as the node, check the others


def endpoints_from_env(
    mode: str | None = None, connect: list[str] | None = None, listen: list[str] | None = None,
    config_file: str | None = None, keys: str | None = None,
) -> ZenohEndpoints:
    env = settings("zenoh_mode", "zenoh_connect", "zenoh_listen", "zenoh_config", "zenoh_gossip", "zenoh_keys")

    def split(v: str) -> tuple[str, ...]:
        return tuple(e.strip() for e in v.split(",") if e.strip())

    return ZenohEndpoints(
        mode=mode or env.zenoh_mode,
        connect=tuple(connect) if connect else split(env.zenoh_connect),
        listen=tuple(listen) if listen else split(env.zenoh_listen),
        config_file=config_file or env.zenoh_config,
        gossip=env.zenoh_gossip,
        keys=keys or env.zenoh_keys,
    )


def open_session(ep: ZenohEndpoints, name: str | None = None) -> zenoh.Session:
    """A Zenoh session on `ep`, as node `name` (its credentials, with a keys folder): the
    one place coopcruise opens one."""
    return zenoh.open(zenoh_config(ep, name))


def zenoh_config(ep: ZenohEndpoints, name: str | None = None) -> zenoh.Config:
    """The session's config; with a keys folder, node `name` authenticates as itself and
    (holding the dictionary) checks its peers and applies the access rules (bus.zenoh.access)."""
    conf = _config(ep)
    if ep.keys and name:
        auth = zenoh_auth(ep.keys, name)
        plain = [e for e in (*ep.connect, *ep.listen) if not e.startswith("tls/")]
        if "transport/link/tls/enable_mtls" in auth and plain:
            raise KeysError(f"{ep.keys}: a folder of mutual TLS authenticates on tls/ links only, not {plain[0]}")
        for path, value in auth.items():
            conf.insert_json5(path, value)
    return conf


def _config(ep: ZenohEndpoints) -> zenoh.Config:
    if ep.config_file:
        return zenoh.Config.from_file(ep.config_file)
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(ep.mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if not ep.gossip:
        conf.insert_json5("scouting/gossip/enabled", "false")
    if ep.connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(ep.connect)))
        # peers start in any order: retry a refused connection soon, and keep at it
        conf.insert_json5("connect/retry", '{"period_init_ms": 20, "period_max_ms": 500, "period_increase_factor": 1.5}')
        # open() returns at once instead of waiting (500 ms) for every peer: the start
        # handshake is what waits until everyone hears everyone
        conf.insert_json5("scouting/delay", "0")
        if ep.mode == "client":
            # a client starts before its router listens (depends_on waits only for the
            # container): keep trying for a while rather than fail at open()
            conf.insert_json5("connect/timeout_ms", json.dumps({"client": CLIENT_CONNECT_MS}))
            conf.insert_json5("connect/exit_on_failure", json.dumps({"client": True}))
    if ep.listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(ep.listen)))
    elif ep.mode == "peer":
        conf.insert_json5("listen/endpoints", json.dumps(["tcp/127.0.0.1:0"]))
    return conf


def free_ports(n: int) -> list[int]:
    """n distinct free loopback ports (all held open while choosing, so none repeats)."""
    socks = []
    try:
        for _ in range(n):
            s = socket.socket()
            s.bind(("127.0.0.1", 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


@dataclass(frozen=True)
class Received:
    topic: str
    payload: bytes
    wall: float  # run-clock reading when the callback ran
    attachment: bytes | None = None  # a lockstep barrier riding on the message, if any


class ZenohBus:
    """Publishes pydantic messages as JSON; receives into one FIFO inbox (the callback
    only enqueues: nothing is solved or written on Zenoh's threads, nothing is dropped).
    `sent` tracks the last seq published per topic, for the lockstep accounting and the
    final `Bye`. One Zenoh subscriber per `subscribe`d key expression, so only what a
    node asked for reaches its Python (no two of a node's keys may overlap)."""

    def __init__(self, session: zenoh.Session, now, history: int = HISTORY_SAMPLES):
        self.session = session
        self.now = now
        self.inbox: queue.SimpleQueue[Received] = queue.SimpleQueue()  # (C: a sixth of Queue's CPU a message)
        self.sent: dict[str, int] = {}
        self._subs: list = []
        self.history = history  # samples kept per topic for late joiners (0: plain puts, nothing kept)
        self._pubs: dict[str, zenoh_ext.AdvancedPublisher] = {}

    def _on_sample(self, sample: zenoh.Sample) -> None:
        att = sample.attachment
        self.inbox.put(Received(str(sample.key_expr), sample.payload.to_bytes(), self.now(),
                                None if att is None else att.to_bytes()))

    def subscribe(self, key_expr: str, history: bool = False) -> None:
        """Receive a topic, or every topic a wildcard key (`.../**`, `.../*/plan`) names.
        With `history`, also what its publishers sent before this subscriber joined (as much
        as their caches hold), each sample once, in order per publisher (zenoh.ext's
        advanced subscriber: the recorder's). Publishers found after joining are not asked
        for their caches: with eclipse-zenoh 1.10 a live sample that comes while such a
        query is answered is delivered first and the older ones never are
        (docs/how-to/faults.md). A fresh recorder
        needs no cache: no node sends before every other has acknowledged the start
        (runtime.zenoh_node), so all of it comes live."""
        if not history:
            self._subs.append(self.session.declare_subscriber(key_expr, self._on_sample))
            return
        # no `recovery` (retransmission of samples missed mid-stream), for the same reason:
        # the next live sample would be delivered before the answers. Zenoh's links are
        # reliable: a subscriber misses only what was sent while it was not there, which
        # history brings.
        self._subs.append(zenoh_ext.declare_advanced_subscriber(
            self.session, key_expr, self._on_sample,
            history=zenoh_ext.HistoryConfig(detect_late_publishers=False)))

    def _publisher(self, topic: str) -> zenoh_ext.AdvancedPublisher:
        pub = self._pubs.get(topic)
        if pub is None:
            pub = self._pubs[topic] = zenoh_ext.declare_advanced_publisher(
                self.session, topic, congestion_control=zenoh.CongestionControl.BLOCK,
                # its answers block rather than drop when the link is full: a restarted
                # recorder asks every cache at once (megabytes of plans)
                cache=zenoh_ext.CacheConfig(self.history, replies_config=zenoh_ext.RepliesConfig(
                    congestion_control=zenoh.CongestionControl.BLOCK)),
                publisher_detection=True,
                # numbered samples (a subscriber orders each publisher's by them); no heartbeat:
                # nothing asks for one (ZenohBus.subscribe has no recovery)
                sample_miss_detection=zenoh_ext.MissDetectionConfig(heartbeat=None, sporadic_heartbeat=None))
        return pub

    def declare(self, topics: list[str]) -> None:
        """Declare the publishers of `topics` now, rather than at their first put: a
        declaration costs round trips on every link, which a real-time plant's first tick
        must not wait for."""
        if self.history:
            for topic in topics:
                self._publisher(topic)

    def publish(self, topic: str, msg: BaseModel, barrier: BaseModel | None = None,
                riders: list[tuple[str, BaseModel]] | tuple = ()) -> None:
        """Send `msg` on `topic`; a lockstep `barrier` (ClockGo, ClockDone) and `riders`
        (this node's own messages for the recorder, such as its network events) may ride
        along in the put's attachment instead of being puts of their own. The payload, the
        part that is logged, is the message alone; a rider is logged as if sent alone."""
        # not express: letting Zenoh batch costs no latency here and saves CPU (docs/benchmarks.md)
        att = encode_attachment(barrier, riders) if barrier is not None or riders else None
        payload = msg.model_dump_json().encode()
        if self.history:
            self._publisher(topic).put(payload, attachment=att)
        else:
            self.session.put(topic, payload, congestion_control=zenoh.CongestionControl.BLOCK, attachment=att)
        for t, m in ((topic, msg), *riders):
            self.sent[t] = max(self.sent.get(t, -1), m.header.seq)

    def receive(self, timeout: float) -> tuple[Received, BaseModel] | None:
        """The next message from the inbox and what it decodes to; None when nothing came
        within `timeout` seconds or what came is not a coopcruise message (for an observer:
        a node shell decodes and judges in `runtime.NodeRuntime`)."""
        try:
            raw = self.inbox.get(timeout=timeout)
        except queue.Empty:
            return None
        try:
            return raw, self.decode(raw.topic, raw.payload)
        except (KeyError, ValueError):
            return None

    def riders(self, raw: Received) -> list[tuple[Received, BaseModel]]:
        """The messages that rode on `raw` and decode, of the carrier's own node (for an
        observer, like `receive`)."""
        if not raw.attachment:
            return []
        out = []
        for topic, payload in own_riders(raw.topic, decode_attachment(raw.attachment).riders)[0]:
            try:
                out.append((Received(topic, payload, raw.wall), self.decode(topic, payload)))
            except (KeyError, ValueError):
                pass
        return out

    @staticmethod
    def decode(topic: str, payload: bytes) -> BaseModel:
        return model_for(topic).model_validate_json(payload)

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        for pub in self._pubs.values():
            pub.undeclare()


RIDER = b"msg"  # an attachment record that is a message of its own (topic after it)


@dataclass(frozen=True)
class Attachment:
    """What rode on a put: a lockstep barrier, and messages (topic, payload) for the recorder."""
    barrier: BaseModel | None = None
    riders: tuple[tuple[str, bytes], ...] = ()


def encode_attachment(barrier: BaseModel | None = None, riders=()) -> bytes:
    """Records of two lines each: a barrier's kind and its JSON, or `msg <topic>` and the
    rider's JSON (JSON as pydantic writes it holds no line break)."""
    parts = [] if barrier is None else [type(barrier).__name__.encode(), barrier.model_dump_json().encode()]
    for topic, msg in riders:
        parts += [RIDER + b" " + topic.encode(), msg.model_dump_json().encode()]
    return b"\n".join(parts)


def decode_attachment(att: bytes, barrier: bool = True) -> Attachment:
    """A put's attachment; a barrier that does not parse, or an unknown record, is left out
    (and, without `barrier`, any barrier: it is not read)."""
    lines = att.split(b"\n")
    found, riders = None, []
    for head, body in zip(lines[0::2], lines[1::2]):
        if head.startswith(RIDER + b" "):
            riders.append((head[len(RIDER) + 1:].decode(errors="replace"), body))
            continue
        model = _BARRIERS.get(head) if barrier else None
        if model is not None and found is None:
            try:
                found = model.model_validate_json(body)
            except ValueError:
                pass
    return Attachment(found, tuple(riders))


def own_riders(carrier: str, riders) -> tuple[list[tuple[str, bytes]], int]:
    """The riders of the node that publishes on `carrier` (it owns them too), and how many
    others there were (a node may only carry its own messages)."""
    node = node_of(carrier)
    own = [(t, p) for t, p in riders if node_of(t) == node]
    return own, len(riders) - len(own)


_BARRIERS = {b"ClockGo": ClockGo, b"ClockDone": ClockDone}


__all__ = ["ZenohBus", "ZenohEndpoints", "endpoints_from_env", "zenoh_config", "free_ports"]
