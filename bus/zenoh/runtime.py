"""What every Zenoh node shell reads through: the gate (decoding, bus.engine.gate's checks,
sequence numbers, what rides on a put), the waits (until a known set of messages is in:
the lockstep barrier, the recorder's last flush), the bye and the coordinator's last word.
Its parts: `start` (bus.zenoh.handshake: hellos, the mesh, the run's start) and
`reporter` (bus.zenoh.reporter: what the node dropped, on its diagnostics topic).

A node's main owns a `NodeRuntime`; the node itself (plant, agent) stays a step function
in its `NodeDriver` (bus.engine.driver, made by `node_driver`), which the clock policy
(bus.zenoh.lockstep, bus.zenoh.realtime) feeds with what the runtime reads.
"""

from __future__ import annotations

import os
import queue
from collections import deque
from contextlib import contextmanager
from dataclasses import dataclass

from pydantic import BaseModel, ValidationError

from ..wire import topics
from ..engine.clock import RunClock, sleep
from ..engine.delivery import Receiver
from ..engine.driver import NodeDriver
from ..engine.events import EventQueue
from ..engine.network import NetworkModel
from ..engine.gate import OLD, Newest, refused, undecodable
from ..wire.messages import Bye, Header, Hello, NetEvent, RunMeta
from ...settings import settings
from .presence import Presence
from .handshake import HELLO_S, Handshake
from .reporter import Reporter
from .bus import Received, ZenohBus, ZenohEndpoints, decode_attachment, open_session, own_riders
from ...scenarios.load import validate


class NodeTimeout(RuntimeError):
    """Something a node waited for did not come (a peer died or never connected)."""


class RunAborted(NodeTimeout):
    """The coordinator said the run will not start or go on (its bye: "failed: ...")."""


def closing(msg) -> bool:
    """The coordinator's last word: the run is over (closed) or will not go on (failed)."""
    return topics.gave_up(msg) or (isinstance(msg, Bye) and msg.header.sender == topics.COORDINATOR
                             and msg.reason == CLOSED)


CLOSED = "closed"  # the coordinator's reason once the recorder has the whole log
LINGER_AFTER_S = 1.0
COORDINATOR_AWAY_S = 5.0  # a coordinator away from the bus this long is taken for gone (bus.zenoh.presence)
ABORT_LINGER_S = 6.0  # longer than a failing coordinator repeats its last word




@dataclass(frozen=True)
class Incoming:
    topic: str
    msg: BaseModel
    wall: float  # run time at which the callback saw it
    payload: bytes  # exactly what crossed the bus
    barrier: BaseModel | None = None  # a lockstep ClockGo / ClockDone riding on it


class NodeRuntime:
    def __init__(self, bus: ZenohBus, run_id: str, name: str, pid: int, log: Newest | None = None,
                 ready: bool = True):
        """`log`: the recorder's sequence accounting (bus.log.sequences.EveryOnce); a
        recorder also reads the messages riding on a put, and passes the lockstep barrier
        by (the log holds the message alone). `ready` False: acknowledge the start only
        after `start.set_ready` (a node that subscribes to what run/meta asks for first)."""
        self.bus = bus
        self.run_id = run_id
        self.name = name
        self.pid = pid
        self.seqs = log if log is not None else Newest()
        self._backlog: deque[Incoming] = deque()  # read before the bus
        self.start = Handshake(bus, run_id, name, pid, ready)  # its hellos, the others', the run's start
        self._root = topics.root(run_id) + "/"
        self.reporter = Reporter(bus, run_id, name)  # what it drops, on its diagnostics topic
        self._bye_seq = 0
        self._last_bye: Bye | None = None  # what this node's latest bye said
        self._riders = log is not None  # read the messages riding on a put

    # -- receiving -------------------------------------------------------------------
    def admit(self, raw: Received) -> Incoming | None:
        """The gate: what a received sample becomes, or None (dropped and counted, a repeat an
        earlier segment holds, or a repeat of the start: nothing more to read in it)."""
        try:
            msg = self.bus.decode(raw.topic, raw.payload)
        except KeyError:
            return self._drop("unknown topic", raw.wall)
        except ValidationError as exn:
            return self._drop(undecodable(exn), raw.wall)
        verdict = refused(self.run_id, raw.topic, msg, self._root)
        if verdict is not None:
            return self._drop(verdict, raw.wall)
        if self.start.on_message(msg, raw.wall):  # a repeat of the start
            return None
        taken = self.seqs.take(raw.topic, msg.header.seq, isinstance(msg, NetEvent))
        if not taken:
            if raw.attachment and self._riders:  # a copy of it came first (a replay, or an earlier
                # segment that ends among its riders): what rode on it may not have
                self._take_riders(raw, decode_attachment(raw.attachment, barrier=False).riders)
            return None if taken is None else self._drop(OLD, raw.wall)
        if not raw.attachment:
            return Incoming(raw.topic, msg, raw.wall, raw.payload)
        att = decode_attachment(raw.attachment, barrier=not self._riders)
        if att.riders and self._riders:
            self._take_riders(raw, att.riders)
        return Incoming(raw.topic, msg, raw.wall, raw.payload, att.barrier)

    def _take_riders(self, carrier: Received, riders) -> None:
        """The messages that rode on `carrier`, each judged as if it had come alone, set
        aside to be read next; only the carrier's own node's (its sender owns them too)."""
        own, foreign = own_riders(carrier.topic, riders)
        for _ in range(foreign):
            self._drop("a rider of another node", carrier.wall)
        for topic, payload in own:
            inc = self.admit(Received(topic, payload, carrier.wall))
            if inc is not None:
                self._backlog.append(inc)

    def _read(self, timeout: float | None) -> Incoming | None:
        """Next message from the bus itself (the backlog left alone)."""
        try:
            raw = self.bus.inbox.get(timeout=timeout)
        except queue.Empty:
            return None
        self.reporter.on_receipt(raw.wall)
        return self.admit(raw)

    def get(self, timeout: float | None) -> Incoming | None:
        """Next message (hellos included), or None after `timeout` seconds: first what the
        handshake set aside, in arrival order, then the bus."""
        if self._backlog:
            return self._backlog.popleft()
        return self._read(timeout)

    def waiting(self) -> bool:
        """Has anything come that is not read yet?"""
        return bool(self._backlog) or not self.bus.inbox.empty()

    def drain(self) -> list[Incoming]:
        """Everything that has come and is not read yet (what rode on it included)."""
        out = []
        while True:
            if self._backlog:
                out.append(self._backlog.popleft())
                continue
            try:
                raw = self.bus.inbox.get_nowait()
            except queue.Empty:
                return out
            inc = self.admit(raw)
            if inc is not None:
                out.append(inc)

    def has_all(self, expect: dict[str, int]) -> bool:
        """Has every topic of `expect` (topic -> seq) come up to its seq?"""
        return self.seqs.has_all(expect)

    def wait_for(self, expect: dict[str, int], timeout: float, sink) -> None:
        """Hand every message to `sink` until all of `expect` (topic -> seq) has arrived.
        Times out after `timeout` seconds without any message other than hellos."""
        def missing() -> str:
            return str(self.seqs.missing(expect)[:4])

        self.until(lambda: self.has_all(expect), timeout, sink, missing)

    def until(self, done, timeout: float, sink, what=lambda: "") -> None:
        """Hand every message but hellos to `sink` until `done()`; NodeTimeout after
        `timeout` seconds without any such message."""
        if not self._hand(done, timeout, sink, quiet=True):
            raise NodeTimeout(f"{self.name}: still waiting after {timeout:.0f} s {what()}".rstrip())

    def within(self, done, seconds: float, sink) -> bool:
        """Hand every message but hellos to `sink` until `done()` (True), or until
        `seconds` of wall time have passed (False)."""
        return self._hand(done, seconds, sink, quiet=False)

    def _hand(self, done, seconds: float, sink, quiet: bool) -> bool:
        """Hand every message but hellos to `sink` until `done()` (True), or False once
        `seconds` have passed: since the start, or (`quiet`) since the last message."""
        deadline = self.bus.now() + seconds
        while not done():
            if self.bus.now() > deadline:
                return False
            inc = self.get(timeout=0.05)
            if inc is None or isinstance(inc.msg, Hello):
                continue
            if topics.gave_up(inc.msg):
                self._abort(inc.msg)
            if quiet:
                deadline = self.bus.now() + seconds
            sink(inc)
        return True

    def _drop(self, reason: str, now: float) -> None:
        self.reporter.drop(reason, now)

    @property
    def meta(self) -> RunMeta | None:
        """run/meta, once it has come: the scenario every node runs."""
        return self.start.meta

    def resume(self, meta: RunMeta) -> None:
        """A restarted node that has read what it sent before: the run is `meta`'s, its start
        has come, and its own topics go on with the sequence numbers of what it has taken."""
        def after(topic: str) -> int:
            return self.seqs.seen.get(topic, -1) + 1

        self.start.resume(meta, after(topics.hello(self.run_id, self.name)))
        self.reporter.seq = after(topics.diagnostics(self.run_id, self.name))
        self._bye_seq = after(topics.bye(self.run_id, self.name))

    # -- start and end ------------------------------------------------------------------
    def handshake(self, expected: set[str], now, timeout: float = 30.0, tap=None, until=None) -> None:
        """Publish a hello every HELLO_S (listing whom this node has heard), and at once on
        hearing a node for the first time, until `until()` is true. Hellos are periodic,
        so one that is lost early in a link's life costs nothing; the ones sent on news
        let the mesh complete as soon as its links are up. Without `until`, a node waits
        for the coordinator's start (run/meta, or
        the coordinator's hellos that repeat it; `t0_unix` then holds the run's origin);
        the coordinator itself passes `mesh_complete`. `tap` sees every message read
        here (the recorder keeps the hellos too)."""
        done = until or (lambda: self.start.meta_seen)
        deadline, last_sent = now() + timeout, -1.0
        while not done():
            t = now()
            if t - last_sent >= HELLO_S:
                self.start.send_hello(t)
                last_sent = t
            # from the bus, never the backlog: what is set aside here must not come back
            # round (a state that came before the start would hide the start)
            inc = self._read(timeout=0.02)
            if inc is not None:
                if tap is not None:
                    tap(inc)
                if isinstance(inc.msg, Hello):
                    if self.start.note_hello(inc.msg):  # a node heard for the first time: say so at once
                        last_sent = -1.0
                elif topics.gave_up(inc.msg):
                    self._abort(inc.msg)
                elif tap is None:
                    self._backlog.append(inc)
            if now() > deadline:
                missing = sorted(set(expected) - self.start.heard() - {self.name})
                raise NodeTimeout(f"{self.name}: no start after {timeout:.0f} s (not heard: {missing or 'none'})")
        self.start.send_hello(now())

    def heed(self, msg: BaseModel) -> bool:
        """The coordinator's last word: RunAborted if it gave the run up, True if it closed
        the run (the recorder has the whole log), False for any other message."""
        if topics.gave_up(msg):
            self._abort(msg)
        return closing(msg)

    def _abort(self, bye: Bye) -> None:
        raise RunAborted(f"{self.name}: the coordinator gave up: {bye.reason}")

    @staticmethod
    def linger_aborted() -> None:
        """After a RunAborted, with COOPCRUISE_LINGER=1: let the coordinator, still
        repeating its failure, exit first."""
        if settings("linger").linger:
            sleep(ABORT_LINGER_S)

    def linger(self, timeout: float, caches: bool = True, coordinator: Presence | None = None) -> None:
        """Wait for the coordinator's last word (its bye saying `closed` or `failed`) before
        leaving: until the recorder has the whole log, this node's publisher caches are what
        a restarted recorder recovers the run from (`caches` False: a node whose own
        messages the log does not need, the recorder, waits only in containers). With
        COOPCRUISE_LINGER=1 (containers), also a moment after it, so that the coordinator
        is the first node to exit (`docker-compose up --exit-code-from coordinator`). A
        `coordinator` away from the bus for COORDINATOR_AWAY_S will say no last word: the
        node leaves then."""
        lingering = settings("linger").linger
        if not caches and not lingering:
            return
        deadline = self.bus.now() + timeout
        while self.bus.now() < deadline:
            if coordinator is not None and coordinator.away_s() > COORDINATOR_AWAY_S:
                print(f"{self.name}: the coordinator left the bus {coordinator.away_s():.1f} s ago and has not "
                      "come back: no last word will come; leaving", flush=True)
                return
            inc = self.get(timeout=0.2)
            if inc is not None and closing(inc.msg):
                if lingering:
                    sleep(LINGER_AFTER_S)  # the coordinator exits first
                return

    def gave_up(self) -> bool:
        """Has this node (the coordinator) said that the run will not go on?"""
        return self._last_bye is not None and topics.gave_up(self._last_bye)

    def bye(self, t: float, reason: str = "done") -> Bye:
        """Say this node's last word (and return it): all it has published, and why it ends."""
        topic = topics.bye(self.run_id, self.name)
        sent = dict(self.bus.sent)
        h = Header(run_id=self.run_id, sender=self.name, seq=self._bye_seq, step=0, t=max(t, 0.0))
        self._bye_seq += 1
        rejected = self.reporter.dropped()
        if rejected:
            self.reporter.report(t)
        msg = Bye(header=h, sent=sent, reason=reason, rejected=rejected)
        self.bus.publish(topic, msg)
        self._last_bye = msg
        return msg


@contextmanager
def zenoh_node(endpoints: ZenohEndpoints, run_id: str, name: str, keys_for, timeout: float, sends_for=None):
    """A node shell's Zenoh side: open the session, wait for the coordinator's start (the
    handshake) and the scenario it sends in run/meta, subscribe to what `keys_for(meta,
    scenario)` asks for, declare the publishers of what `sends_for(meta, scenario)` names
    (before the run's clock starts, not at the first put), acknowledge the start and
    wait until every other node has acknowledged it too.
    Yields the `NodeRuntime`, the node's `RunClock` and the `RunMeta`."""
    with open_session(endpoints, name) as session:
        rc = RunClock()
        bus = ZenohBus(session, rc.now)
        for key in (topics.run_topics(run_id), topics.nodes(run_id)):
            bus.subscribe(key)
        rt = NodeRuntime(bus, run_id, name, os.getpid(), ready=False)
        coordinator = Presence(session, run_id, topics.COORDINATOR, rc.now)
        rt.handshake({topics.COORDINATOR}, rc.now, timeout, until=lambda: rt.meta is not None and rt.start.meta_seen)
        meta = rt.meta
        scenario = validate(meta.scenario, "run/meta.scenario")
        for key in keys_for(meta, scenario):
            bus.subscribe(key)
        if sends_for is not None:
            bus.declare(sends_for(meta, scenario))
        rt.start.set_ready(rc.now())
        # nothing goes out before every other node has acknowledged the start: a node's
        # subscriptions reach each link before its acknowledgement does, so a message sent
        # after hearing it reaches it (a plan sent before a partner's subscription had
        # reached its sender's session was lost, in lockstep under load)
        others = set(meta.nodes) - {name, topics.COORDINATOR}
        rt.handshake(others, rc.now, timeout, until=lambda: others <= rt.start.started_nodes())
        yield rt, rc, meta, scenario
        rt.linger(timeout, coordinator=coordinator)
        bus.close()


def node_driver(rt: NodeRuntime, node, scenario, seq: int = 0) -> NodeDriver:
    """A node's driver on Zenoh: its own event queue, the scenario's network model at this
    end (`seq`: the first sequence number of its network events; a rejoining node goes on
    from its predecessor's), what it sends and its network events published (lockstep
    holds the events to ride on its puts: bus.zenoh.lockstep)."""
    receiver = Receiver(rt.run_id, rt.name, NetworkModel.of(scenario), seq=seq)
    return NodeDriver(node, EventQueue(), rt.bus.publish, rt.bus.publish, receiver)
