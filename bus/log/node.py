"""`coopcruise node recorder`: writes every message of one run to MCAP.

It subscribes to the run's whole key space, takes each message from a FIFO (never
dropped), writes the bytes exactly as they crossed the bus, and finishes when every node
named in run/meta has said `bye` and everything their byes list has arrived (a replayed
`simulate` log has no byes: it finishes at its run/end), or on SIGTERM / Ctrl-C (the file
is finished either way, so an interrupted run leaves a readable log). Its own bye, once
the file is complete, is the one message of a run that is not in the log: the coordinator
waits for it. A coordinator that has left the bus (bus.zenoh.presence) says no bye: the
recorder then finishes on every other node's, and logs a bye of its own saying why.

A recorder started again in a run that is going (its file already holds the beginning of
this run: the file's run/meta is the one the coordinator serves now, and it has no
run/end) first rewrites a torn segment as a complete file (bus.log.recorder.finish_torn),
then continues into the next segment (`<stem>.seg1.mcap`, ...: bus.log.recorder.segments)
instead of starting over. It reads what the earlier segments hold (a killed recorder's file
is read up to its torn end), subscribes with history (zenoh.ext: every publisher keeps the
last HISTORY_SAMPLES of each topic), and writes only what they lack: what the dead
recorder had not flushed, what was sent while no recorder was up, and the rest of the
run. The segments together hold every message once; `metrics`, `plot` and `replay` read
them as one run. A message recovered from a cache is logged at its send time (its receipt
was missed).
"""

from __future__ import annotations

import os
import signal
from dataclasses import replace
from pathlib import Path

from ..wire import topics
from ..zenoh.catchup import fetch
from ..engine.clock import RunClock, sleep, stopwatch, utc_stamp
from ..wire.messages import Bye, RunEnd, RunMeta
from .recorder import McapRecorder, finish_torn, log_topics, read_segments, segment, segments
from .sequences import EveryOnce
from ..zenoh import realtime
from ..zenoh.presence import Presence, publishers_on_bus
from ..zenoh.runtime import COORDINATOR_AWAY_S, Incoming, NodeRuntime, RunAborted
from ..zenoh.bus import ZenohBus, ZenohEndpoints, open_session

NAME = "recorder"


class _Stop(Exception):
    pass


# how long a recorder that finds an unfinished log of its run id asks whether that run is
# going (a new run's coordinator serves no run/meta until the recorder is up: it waits this long)
GOING_WAIT_S = 10.0


def main(run_id: str, out: str | Path | None, endpoints: ZenohEndpoints, timeout: float = 60.0,
         out_dir: str | Path | None = None) -> int:
    """The log goes to `out`, or with `out_dir` to a new file there named by the start time
    and the run id (`<stamp>-<run id>.mcap`), never written over; either way a log of the
    run that is going is continued in a new segment. Whoever wants the run reads the log:
    the recorder keeps nothing of what it wrote, so its memory stays flat however long
    the run."""
    stops = _Stops()
    with open_session(endpoints, NAME) as session:
        out, earlier = _place(session, run_id, out, out_dir)
        print(f"recorder: run {run_id} -> {out}", flush=True)
        rc = RunClock()
        bus = ZenohBus(session, rc.now)
        seqs = EveryOnce()
        rt = NodeRuntime(bus, run_id, NAME, os.getpid(), log=seqs)  # reads the events riding on puts
        coordinator = Presence(session, run_id, topics.COORDINATOR, rc.now)
        byes: dict[str, Bye] = {}
        lost: set[int] = set()
        write = _Writer(rc, stops)
        node = RecorderNode(write, byes)
        if earlier:
            write.resume(_resume(rt, seqs, earlier, byes, lost))
            for f in segments(out):  # a killed recorder's file, complete now for every reader
                finish_torn(f)
            n = len(segments(out))
            out = segment(out, n)
            print(f"recorder: run {run_id} already has {len(earlier)} message(s) in {n} segment(s); "
                  f"continuing into {out}", flush=True)
            gone = {NAME, "", *(topics.agent(i) for i in lost)}
            publishers_on_bus(session, run_id, {topics.node_of(t) for t in seqs.logged} - gone)
        bus.subscribe(topics.everything(run_id), history=True)
        with McapRecorder.to_path(out) as rec:
            write.rec = rec
            if earlier:
                start = lambda take: None  # noqa: E731 - the run started long ago
            else:
                start = lambda take: rt.handshake({topics.COORDINATOR}, rc.now, timeout, tap=take)  # noqa: E731
            try:
                ended = _record(rt, node, lost, start, coordinator)
            except _Stop:
                stops.phase = "finishing"
                for inc in rt.drain():
                    write(inc)
                interrupted = True
                if coordinator.away_s() > 0 and write.realtime is not None:  # (compose stops every node once it exits)
                    _say(rt, write, rc, f"stopped {coordinator.away_s():.1f} s after the coordinator left the bus")
            except RunAborted:  # the coordinator gave up: no log, unless the run had begun
                rec.close()
                if write.realtime is None:  # (run/meta not written yet)
                    Path(out).unlink(missing_ok=True)
                raise
            else:
                stops.phase = "finishing"
                interrupted = False
                if rt.reporter.dropped():  # its own last report, which it does not hear
                    msg = rt.reporter.report(write.last_t)
                    write(Incoming(topics.diagnostics(run_id, NAME), msg, rc.now(), msg.model_dump_json().encode()))
                if ended == ORPHANED:  # the log says why it ends without the coordinator's close
                    _say(rt, write, rc, f"failed: the coordinator left the bus {coordinator.away_s():.1f} s before "
                                        "the log was finished and did not come back: the run is logged, its close is not")
        stops.phase = "finished"
        if stops.signals and not interrupted:  # stopped while it finished a complete log: nothing more is wanted
            os._exit(0)
        if interrupted and write.realtime is None:  # stopped before run/meta: the file holds no run
            Path(out).unlink(missing_ok=True)
        if not interrupted and ended != ORPHANED:
            _complete(rt, rc.now() + write.shift, ended == GIVEN_UP, timeout)
        bus.close()
    return 0


def _say(rt: NodeRuntime, write, rc: RunClock, reason: str) -> None:
    """The recorder's bye, in the log too (its usual one, `log complete`, is not): why the
    log ends as it does."""
    said = rt.bye(rc.now() + write.shift if write.realtime else write.last_t, reason=reason)
    print(f"recorder: {reason}", flush=True)
    write(Incoming(topics.bye(rt.run_id, NAME), said, rc.now(), said.model_dump_json().encode()))


def _complete(rt: NodeRuntime, t: float, failed: bool, timeout: float) -> None:
    """The log is complete: say so (the coordinator waits for this bye), and wait for the
    coordinator's last word."""
    rt.bye(t, reason="log complete")
    if failed:  # the coordinator's failure was its last word: in containers, it exits first
        rt.linger_aborted()
    else:
        rt.linger(timeout, caches=False)


class _Stops:
    """One handler for SIGINT and SIGTERM, never swapped (a signal that comes while a
    handler is being changed is lost, or is an error): a Ctrl-C at a terminal reaches
    every node and the launcher's SIGTERM follows it. The first stop while recording ends
    the recording, though never in the middle of writing a message (it is taken once the
    message is whole); later ones do nothing while the file is finished; once it is
    finished, a stop ends the process at once (nothing is left to lose)."""

    def __init__(self) -> None:
        self.phase = "recording"  # then "finishing", then "finished"
        self.signals: list[int] = []
        self.writing = False
        signal.signal(signal.SIGTERM, self._on_signal)
        signal.signal(signal.SIGINT, self._on_signal)

    def _on_signal(self, signum, frame) -> None:
        if self.phase == "finished":
            os._exit(0)
        self.signals.append(signum)
        if self.phase == "recording" and len(self.signals) == 1 and not self.writing:
            raise _Stop()

    def message_whole(self) -> None:
        """A message is written: a stop that came meanwhile is taken now."""
        if self.signals and self.phase == "recording":
            raise _Stop()


class _Writer:
    """Writes each message to the log on the run's clock. Until run/meta says which clock
    the run keeps, what comes waits; then run/meta is written first and the rest after
    it. Receipts are stamped on the recorder's own clock (its origin never moves, so no
    stamp taken while run/meta waits is off) and shifted onto the run's as written."""

    def __init__(self, rc: RunClock, stops: _Stops) -> None:
        self.rc, self.stops = rc, stops
        self.rec: McapRecorder | None = None
        self.realtime: bool | None = None  # None: run/meta not yet here
        self.shift = 0.0  # the recorder's clock to the run's
        self.joined = float("-inf")  # run time this recorder joined at (a restart): what was sent before came from a cache
        self.last_t = 0.0  # the latest send time written
        self._pending: list = []

    def resume(self, meta: RunMeta) -> None:
        """A restarted recorder: the run's clock is known from its earlier segments."""
        self.realtime = meta.clock == "realtime"
        self.shift = self.rc.origin - meta.t0_unix if self.realtime else 0.0
        self.joined = self.rc.now() + self.shift if self.realtime else float("-inf")

    def __call__(self, inc) -> None:
        self.stops.writing = True
        try:
            self._take(inc)
        finally:
            self.stops.writing = False
        self.stops.message_whole()

    def _take(self, inc) -> None:
        self.last_t = max(self.last_t, inc.msg.header.t)
        if self.realtime is None:
            if not isinstance(inc.msg, RunMeta):
                self._pending.append(inc)
                return
            self.realtime = inc.msg.clock == "realtime"
            if self.realtime:
                self.shift = self.rc.origin - inc.msg.t0_unix
            for p in (inc, *self._pending):
                _write(self.rec, replace(p, wall=p.wall + self.shift), self.realtime)
            self._pending.clear()
            return
        if inc.msg.header.t < self.joined:  # from a cache: sent before this recorder was up
            inc = replace(inc, wall=inc.msg.header.t - self.shift)
        _write(self.rec, replace(inc, wall=inc.wall + self.shift) if self.shift else inc, self.realtime)


def _place(session, run_id: str, out: str | Path | None, out_dir: str | Path | None) -> tuple[Path, list]:
    """The file to write and what the run's earlier segments hold: the log found (`out`, or
    the newest of the run id's in `out_dir`) is continued only when it is of the run going
    now; otherwise `out` is written over, or `out_dir` gets a new file."""
    if out_dir is not None:
        found = sorted(Path(out_dir).glob(f"*-{run_id}.mcap"))
        log = found[-1] if found else None
    else:
        log = Path(out)
    earlier = _earlier(run_id, log) if log is not None else []
    if earlier and _of_the_going_run(session, run_id, earlier):
        return log, earlier
    if out_dir is None:
        return log, []
    stamp = utc_stamp()
    fresh = Path(out_dir) / f"{stamp}-{run_id}.mcap"
    k = 1
    while fresh.exists() or fresh.with_name(fresh.stem + ".seg1.mcap").exists():  # two runs in one second
        fresh = Path(out_dir) / f"{stamp}{k}-{run_id}.mcap"  # (sorts after the first)
        k += 1
    return fresh, []


def _of_the_going_run(session, run_id: str, earlier: list) -> bool:
    """Is the log that holds `earlier` of the run going now: no run/end, and its run/meta
    is the one the coordinator serves (bus.zenoh.catchup)? A run id used again (compose's
    default one) is another run."""
    if any(isinstance(m.msg, RunEnd) or topics.gave_up(m.msg) for m in earlier):
        return False
    going = None
    deadline = stopwatch() + GOING_WAIT_S  # a restarted recorder's session may not reach the coordinator's yet
    while going is None and stopwatch() < deadline:
        going = fetch(session, topics.meta(run_id), 0.5)
        if going is None:
            sleep(0.25)
    if going is None:
        return False
    logged = next(m.msg for m in earlier if isinstance(m.msg, RunMeta))
    return RunMeta.model_validate_json(going).model_dump(exclude={"header"}) == logged.model_dump(exclude={"header"})


def _earlier(run_id: str, out: str | Path) -> list:
    """What the run's earlier segments hold, when `out` already is this run's log (the
    recorder was restarted); [] for a new log (a file of another run is written over)."""
    if not Path(out).exists():
        return []
    held = log_topics(out)
    if held is not None and topics.meta(run_id) not in held:  # another run's whole log: not read
        return []
    try:
        msgs = read_segments(out)
    except Exception:  # noqa: BLE001 - not a log at all: start over
        return []
    metas = [m.msg for m in msgs if isinstance(m.msg, RunMeta)]
    return msgs if metas and metas[0].header.run_id == run_id else []


def _resume(rt: NodeRuntime, seqs: EveryOnce, earlier: list, byes: dict, lost: set) -> RunMeta:
    """Take up where the earlier segments end: what they hold is not written again (a
    repeat of it is expected, not counted as bad traffic), the byes and the agents the run
    went on without count, and this node's own topics go on with their sequence numbers."""
    seqs.already_logged(earlier)
    for m in earlier:
        if isinstance(m.msg, Bye):
            byes[m.msg.header.sender] = m.msg
        if isinstance(m.msg, RunEnd):
            lost.update(m.msg.lost)
    meta = next(m.msg for m in earlier if isinstance(m.msg, RunMeta))
    rt.resume(meta)
    return meta


def _write(rec: McapRecorder, inc, realtime: bool) -> None:
    """Log `inc`."""
    sent = max(0, int(round(inc.msg.header.t * 1e9)))
    # real time: log time = receipt on the run clock, publish time = the header's send time;
    # virtual time: both the send time (the log is ordered by it)
    logged = max(0, int(round(inc.wall * 1e9))) if realtime else sent
    rec.write_raw(inc.topic, inc.payload, logged, sent)


COMPLETE, GIVEN_UP, ORPHANED = "complete", "given up", "orphaned"  # how a recording ends


class RecorderNode:
    """The recorder as a node of its driver (bus.engine.driver, served: bus.zenoh.realtime):
    every message it is handed goes to the log as it crossed the bus, and it asks for no
    step. It keeps what tells when the log is complete: who has said bye, whom the run
    went on without, and a message that ends the recording (`ended`)."""

    name = NAME

    def __init__(self, write, byes: dict[str, Bye]):
        self.write = write
        self.byes = byes
        self.others: set[str] = set()  # the nodes whose bye it waits for (`expect_byes`)
        self.one_process = False  # a replayed simulate log: no byes, run/end is its last word
        self.ended: str | None = None  # GIVEN_UP, or COMPLETE for a replayed simulate log

    def expect_byes(self, meta: RunMeta, lost: set[int]) -> None:
        """The run's nodes, once run/meta is here, but those the run went on without."""
        self.others = set(meta.nodes) - {NAME} - {topics.agent(i) for i in lost}
        self.one_process = meta.engine == "simulate"

    def on_message(self, topic: str, inc: Incoming, arrival: float) -> None:
        self.write(inc)
        msg = inc.msg
        if topics.gave_up(msg):
            self.ended = GIVEN_UP
        elif isinstance(msg, RunEnd):
            if self.one_process:
                self.ended = COMPLETE
            self.others -= {topics.agent(i) for i in msg.lost}  # controllers the run went on without say no bye
        elif isinstance(msg, Bye):
            self.byes[msg.header.sender] = msg

    def heard_all(self, coordinator: Presence) -> str | None:
        """COMPLETE once every node has said bye, ORPHANED once every other node has while
        the coordinator has been away from the bus for COORDINATOR_AWAY_S (it was killed, and
        will say no bye), None before."""
        if self.others <= set(self.byes):
            return COMPLETE
        if (self.others - {topics.COORDINATOR} <= set(self.byes) and topics.COORDINATOR not in self.byes
                and coordinator.away_s() > COORDINATOR_AWAY_S):
            return ORPHANED
        return None


def _record(rt: NodeRuntime, node: RecorderNode, lost: set, start, coordinator: Presence) -> str:
    """Everything until every node of run/meta has said bye and what their byes list is in
    (COMPLETE), until the coordinator gives the run up (GIVEN_UP: a node died, and the
    launcher stops the others; its bye, which says why, is the log's last message), or until
    every other node has said bye while the coordinator is away from the bus for
    COORDINATOR_AWAY_S (ORPHANED: it was killed, and will say no bye)."""
    driver = realtime.served(node)
    take = realtime.hand_to(driver)
    start(take)  # hands it what it reads as it goes, run/meta included
    node.expect_byes(rt.meta, lost)
    realtime.serve(driver, rt, lambda: node.ended is not None or node.heard_all(coordinator) is not None)
    if node.ended is not None:
        for inc in rt.drain():  # what came with its last word
            take(inc)
        return node.ended
    ended = node.heard_all(coordinator)
    expect: dict[str, int] = {}
    for b in node.byes.values():
        expect.update(b.sent)
    rt.wait_for(expect, 10.0, take)
    for inc in rt.drain():
        take(inc)
    return ended
