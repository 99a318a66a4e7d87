"""The start of a run as one node sees it: its own hellos (whom it hears, whether it has
the start), what the others' hellos say (the mesh, their pids, who has acknowledged the
start), and the coordinator's start itself (run/meta, and the run clock's origin).

Every node sends a hello every HELLO_S while it waits, and at once on hearing a node for
the first time; the coordinator sends run/meta once every node hears every other, and
repeats its start (in run/meta and its hellos) until every node acknowledges it with a
`started` hello. A node acknowledges only once it is ready: subscribed to what the
scenario asks for (NodeRuntime's reading loop runs `on_message` on what it reads).
"""

from __future__ import annotations

from pydantic import BaseModel

from ..wire import topics
from ..wire.messages import Header, Hello, RunMeta

HELLO_S = 0.05  # a node repeats its hello this often while it waits for the start
ACK_S = 0.05  # and its acknowledgement, at most this often, while the start is repeated


class Handshake:
    def __init__(self, bus, run_id: str, name: str, pid: int, ready: bool = True):
        """`ready` False: acknowledge the start only after `set_ready`."""
        self.bus, self.run_id, self.name, self.pid = bus, run_id, name, pid
        self.seq = 0  # of its next hello
        self.pids: dict[str, int] = {}  # the other nodes' process ids, from their hellos
        self._heard: dict[str, set[str]] = {}  # node -> whom its latest hello says it hears
        self._started: set[str] = set()  # nodes whose latest hello acknowledges the start
        self.meta: RunMeta | None = None  # run/meta: the scenario every node runs
        self.meta_seen = False  # the coordinator's start has come (run/meta or its hello)
        self.t0_unix = 0.0  # the run clock's origin, as the start says
        self.ready = ready
        self._last_ack = -1.0
        self.start_t0: float | None = None  # the coordinator: the start it announces in its hellos

    def on_message(self, msg: BaseModel, wall: float) -> bool:
        """Take what a message says of the start (the first run/meta; the start, in run/meta
        or the coordinator's hello), acknowledging it when ready. True for a repeat of
        run/meta: there is nothing more in it to read."""
        if isinstance(msg, RunMeta) and self.meta is None and msg.header.sender == topics.COORDINATOR:
            self.meta = msg
        start = msg.t0_unix if isinstance(msg, RunMeta) else (
            msg.start_t0 if isinstance(msg, Hello) and msg.header.sender == topics.COORDINATOR else None)
        if start is None or self.name == topics.COORDINATOR or self.meta is None:
            return False
        first = not self.meta_seen
        self.meta_seen = True
        self.t0_unix = start
        if self.ready and (first or wall - self._last_ack > ACK_S):
            self._last_ack = wall
            self.send_hello(max(wall, 0.0), started=True)
        return not first and isinstance(msg, RunMeta)

    def note_hello(self, hello: Hello) -> bool:
        """Keep what a hello says; True when its sender was not heard before."""
        sender = hello.header.sender
        if sender == self.name:
            return False
        new = sender not in self._heard
        self._heard[sender] = set(hello.heard)
        self.pids[sender] = hello.pid
        if hello.started:
            self._started.add(sender)
        return new

    def heard(self) -> set[str]:
        """The nodes whose hellos have come."""
        return set(self._heard)

    def mesh_complete(self, expected: set[str]) -> bool:
        """Every expected node has said it hears every other one (the coordinator's test)."""
        others = set(expected) - {self.name}
        return others <= set(self._heard) and all(set(expected) - {n} <= self._heard[n] for n in others)

    def started_nodes(self) -> set[str]:
        """Nodes whose latest hello says they have run/meta."""
        return set(self._started)

    def set_ready(self, t: float) -> None:
        """The node has subscribed to what the scenario in run/meta asks for: acknowledge
        the start from now on (at once, if it has come)."""
        self.ready = True
        if self.meta_seen:
            self.send_hello(t, started=True)

    def announce(self, t0_unix: float, t: float) -> None:
        """The coordinator: say (again) that the run starts; nodes acknowledge with started hellos."""
        self.start_t0 = t0_unix
        self.send_hello(t)

    def resume(self, meta: RunMeta, hello_seq: int) -> None:
        """A restarted node: the run is `meta`'s, its start has come, and its hellos go on
        from `hello_seq`."""
        self.meta, self.meta_seen, self.seq = meta, True, hello_seq

    def send_hello(self, t: float, started: bool = False) -> None:
        h = Header(run_id=self.run_id, sender=self.name, seq=self.seq, step=0, t=max(t, 0.0))
        self.seq += 1
        msg = Hello(header=h, heard=sorted(self._heard), pid=self.pid,
                    started=started or (self.meta_seen and self.ready), start_t0=self.start_t0)
        self.bus.publish(topics.hello(self.run_id, self.name), msg)
