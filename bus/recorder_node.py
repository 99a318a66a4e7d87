"""`coopcruise node recorder`: writes every message of one run to MCAP.

It subscribes to the run's whole key space, takes each message from a FIFO (never
dropped), writes the bytes exactly as they crossed the bus, and finishes when every node
named in run/meta has said `bye` and everything their byes list has arrived (a replayed
`simulate` log has no byes: it finishes at its run/end), or on SIGTERM / Ctrl-C (the file
is finished either way, so an interrupted run leaves a readable log). Its own bye, once the file is complete, is the one message of a run that
is not in the log: the coordinator waits for it.
"""

from __future__ import annotations

import os
import signal
from dataclasses import replace
from pathlib import Path

import zenoh

from . import topics
from .clock import RunClock
from .messages import Bye, RunEnd, RunMeta
from .recorder import McapRecorder
from .runtime import NodeRuntime, RunAborted
from .zenoh_bus import ZenohBus, ZenohEndpoints, zenoh_config

NAME = "recorder"


class _Stop(Exception):
    pass


def main(run_id: str, out: str | Path, endpoints: ZenohEndpoints, timeout: float = 60.0,
         ready_file: str | None = None) -> int:
    def on_term(signum, frame):
        signal.signal(signal.SIGTERM, signal.SIG_IGN)  # a second one must not tear the file it is finishing
        raise _Stop()

    signal.signal(signal.SIGTERM, on_term)
    with zenoh.open(zenoh_config(endpoints, NAME)) as session:
        rc = RunClock()
        bus = ZenohBus(session, rc.now)
        bus.subscribe(topics.everything(run_id))
        rt = NodeRuntime(bus, run_id, NAME, None, os.getpid())
        with McapRecorder.to_path(out) as rec:
            if ready_file:
                Path(ready_file).write_text("ready\n")
            byes: dict[str, Bye] = {}
            # until run/meta says which clock the run keeps, what comes waits: then run/meta
            # is written first and the rest after it, on the run's clock
            pending: list = []
            realtime: list[bool] = []
            # receipts are stamped on the recorder's own clock (its origin never moves, so
            # no stamp taken while run/meta waits in the queue is off); each is put on the
            # run's clock as it is written
            shift = [0.0]

            def write(inc) -> None:
                if not realtime:
                    if not isinstance(inc.msg, RunMeta):
                        pending.append(inc)
                        return
                    realtime.append(inc.msg.clock == "realtime")
                    if realtime[0]:
                        shift[0] = rc.origin - inc.msg.t0_unix
                    for p in (inc, *pending):
                        _write(rec, replace(p, wall=p.wall + shift[0]), realtime[0])
                    pending.clear()
                    return
                _write(rec, replace(inc, wall=inc.wall + shift[0]) if shift[0] else inc, realtime[0])

            try:
                _record(rt, write, byes, lambda: rt.handshake({topics.COORDINATOR}, rc.now, timeout, tap=write))
            except (_Stop, KeyboardInterrupt):
                for inc in rt.drain():
                    write(inc)
                interrupted = True
            except RunAborted:  # the run never started: no log of it
                rec.close()
                Path(out).unlink(missing_ok=True)
                raise
            else:
                interrupted = False
        if not interrupted:
            rt.bye(rc.now() + shift[0], reason="log complete")  # the coordinator waits for this one
            rt.linger(timeout)
        bus.close()
    return 0


def _write(rec: McapRecorder, inc, realtime: bool) -> None:
    sent = max(0, int(round(inc.msg.header.t * 1e9)))
    if realtime:  # log time = receipt on the run clock, publish time = the header's send time
        rec.write_raw(inc.topic, inc.payload, max(0, int(round(inc.wall * 1e9))), sent)
    else:  # virtual time: the log is ordered by it
        rec.write_raw(inc.topic, inc.payload, sent)


def _record(rt: NodeRuntime, write, byes: dict, handshake) -> None:
    """Everything until every node of run/meta has said bye and what their byes list is in."""
    handshake()  # writes what it reads as it goes, run/meta included
    others = set(rt.meta.nodes) - {NAME}
    one_process = rt.meta.engine == "simulate"  # a replayed simulate log: no byes, run/end is its last word
    while True:
        inc = rt.get(timeout=0.2)
        if inc is None:
            continue
        write(inc)
        if one_process and isinstance(inc.msg, RunEnd):
            return
        if isinstance(inc.msg, RunEnd):  # controllers the run went on without say no bye
            others -= {topics.agent(i) for i in inc.msg.lost}
        if isinstance(inc.msg, Bye):
            byes[inc.msg.header.sender] = inc.msg
        if others <= set(byes):
            expect: dict[str, int] = {}
            for b in byes.values():
                expect.update(b.sent)
            rt.wait_for(expect, 10.0, write)
            for m in rt.drain():
                write(m)
            return
