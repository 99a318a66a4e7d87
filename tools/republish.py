"""`coopcruise replay RUN.mcap --bus`: a recorded run back onto Zenoh, under a new run id.

Every logged message is published again in log-time order, at its recorded pace (log time
divided by `speed`, or as fast as the bus takes them with `speed=inf`), with the run id
in its topic, its header and every topic it names (plans' `used`, byes' `sent`, network
events) rewritten to the new one. The new run/meta names the original (`replay_of`) and,
for a real-time log, carries the replay's own time origin, so a recorder of the replay
logs receipt times on the replay's clock. The start handshake's hellos are not replayed:
they belong to the original's processes, and a node that consumes the replay (a
recorder, a view) speaks its own; the byes' lists of what their node sent leave them out.

The stream is what the recorder of the original wrote, so `coopcruise node recorder
--run-id NEW` records the replay as a complete run: it ends on the replayed byes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Iterable

from ..bus.wire import topics
from ..bus.wire.messages import Bye, Hello, RunMeta
from ..bus.log.recorder import LoggedMessage


@dataclass(frozen=True)
class Outgoing:
    topic: str
    at_s: float  # when to publish it, in seconds of the original's log time
    payload: bytes


def rewritten(msgs: Iterable[LoggedMessage], old: str, new: str, t0_unix: float) -> list[Outgoing]:
    """The messages to publish, in log order, renamed from run `old` to run `new`;
    `t0_unix` is the replay's time origin (used only if the original kept real time)."""
    old_prefix, new_prefix = f"{topics.root(old)}/".encode(), f"{topics.root(new)}/".encode()
    old_id, new_id = f'"run_id":"{old}"'.encode(), f'"run_id":"{new}"'.encode()
    msgs = list(msgs)
    first = min((lm.log_time_ns for lm in msgs), default=0) / 1e9
    out = []
    for lm in sorted(msgs, key=lambda lm: not isinstance(lm.msg, RunMeta)):  # run/meta first: it names the run
        if isinstance(lm.msg, Hello):
            continue
        msg = lm.msg
        if isinstance(msg, Bye):  # what it lists is what a consumer of the replay will get
            msg = msg.model_copy(update={"sent": {t: n for t, n in msg.sent.items() if not t.endswith("/hello")}})
        elif isinstance(msg, RunMeta):
            msg = msg.model_copy(update={
                "header": msg.header.model_copy(update={"run_id": new}), "replay_of": old,
                "t0_unix": t0_unix if msg.t0_unix else 0.0})
        # pydantic's JSON has no spaces: the run id appears as these exact bytes
        payload = msg.model_dump_json().encode().replace(old_prefix, new_prefix).replace(old_id, new_id)
        topic = topics.root(new) + lm.topic[len(topics.root(old)):]
        out.append(Outgoing(topic, first if isinstance(lm.msg, RunMeta) else lm.log_time_ns / 1e9, payload))
    return out


@dataclass(frozen=True)
class Republished:
    run_id: str
    messages: int
    wall_s: float  # from the first put to the last
    late_s: float  # the most a message went out behind its pace (0 with speed max)
    received_s: float | None = None  # from the first put until every waited-for node said bye

    @property
    def rate(self) -> float:
        """Messages per second, up to the consumers' byes where there are any (a put
        returns once Zenoh has the message, not once it is delivered)."""
        wall = self.received_s if self.received_s is not None else self.wall_s
        return self.messages / wall if wall > 0 else math.inf


def republish(stream: list[Outgoing], put: Callable[[str, bytes], None], clock, speed: float,
              progress: Callable[[int, int], None] | None = None) -> tuple[float, float]:
    """Publish `stream` through `put(topic, payload)` at its pace on `clock` (a RunClock
    whose origin is the replay's start); returns (wall seconds, largest lateness)."""
    first = stream[0].at_s if stream else 0.0
    t_start = clock.now()
    late = 0.0
    for n, out in enumerate(stream):
        if math.isfinite(speed):
            late = max(late, clock.sleep_until(t_start + (out.at_s - first) / speed))
        put(out.topic, out.payload)
        if progress is not None and (n % 200 == 0 or n == len(stream) - 1):
            progress(n + 1, len(stream))
    return clock.now() - t_start, late


def main(msgs: list[LoggedMessage], meta: RunMeta, run_id: str, endpoints, speed: float = 1.0,
         wait_for: tuple[str, ...] = (), timeout: float = 60.0, progress=None, log=print) -> Republished:
    """The Zenoh shell: open a session, wait until the nodes named in `wait_for` say hello
    under the new run id (so that they miss nothing), publish the stream, then wait for
    their byes (a recorder says its log is complete)."""
    import zenoh

    from ..bus.engine.clock import RunClock, unix_now
    from ..bus.zenoh.bus import open_session

    with open_session(endpoints) as session:
        heard: dict[str, str] = {}  # node -> "hello" or "bye"

        def on_node(sample) -> None:
            rest = str(sample.key_expr)[len(topics.root(run_id)) + 1:]  # node/<name>/<hello|bye>
            name, kind = rest[len("node/"):rest.rfind("/")], rest.rsplit("/", 1)[1]
            heard[name] = "bye" if kind == "bye" or heard.get(name) == "bye" else "hello"

        sub = session.declare_subscriber(topics.nodes(run_id), on_node)
        clock = RunClock()
        if wait_for:
            log(f"replay: run {run_id} waits for {', '.join(wait_for)}")
            _wait(clock, lambda: all(n in heard for n in wait_for), timeout, f"no hello from {list(wait_for)}")
        first = msgs[0].log_time_ns / 1e9 if msgs else 0.0
        stream = rewritten(msgs, meta.header.run_id, run_id,
                           unix_now() - (first / speed if math.isfinite(speed) else 0.0))

        def put(topic: str, payload: bytes) -> None:
            session.put(topic, payload, congestion_control=zenoh.CongestionControl.BLOCK)

        log(f"replay: {len(stream)} messages of run {meta.header.run_id} -> run {run_id} "
            f"({'as fast as possible' if not math.isfinite(speed) else f'{speed:g}x recorded pace'})")
        t0 = clock.now()
        wall, late = republish(stream, put, clock, speed, progress)
        received = None
        if wait_for:
            _wait(clock, lambda: all(heard.get(n) == "bye" for n in wait_for), timeout,
                  f"no bye from {[n for n in wait_for if heard.get(n) != 'bye']}")
            received = clock.now() - t0
        sub.undeclare()
    return Republished(run_id, len(stream), wall, late, received)


class ReplayTimeout(RuntimeError):
    pass


def _wait(clock, done, timeout: float, what: str) -> None:
    deadline = clock.now() + timeout
    while not done():
        if clock.now() > deadline:
            raise ReplayTimeout(f"replay: {what} after {timeout:.0f} s")
        clock.sleep_until(clock.now() + 0.02)
