"""`coopcruise node recorder`: writes every message of one run to MCAP.

It subscribes to the run's whole key space, takes each message from a FIFO (never
dropped), writes the bytes exactly as they crossed the bus, and finishes when every node
has said `bye` and everything their byes list has arrived (or on SIGTERM / Ctrl-C: the
file is finished either way, so an interrupted run leaves a readable log).
"""

from __future__ import annotations

import os
import signal
from pathlib import Path

import zenoh

from . import topics
from .clock import RunClock
from .messages import Bye, RunMeta
from .recorder import McapRecorder
from .runtime import NodeRuntime
from .zenoh_bus import ZenohBus, ZenohEndpoints, zenoh_config

NAME = "recorder"


class _Stop(Exception):
    pass


def main(run_id: str, out: str | Path, endpoints: ZenohEndpoints, nodes: list[str], timeout: float = 60.0,
         ready_file: str | None = None, clock: str = "realtime") -> int:
    def on_term(signum, frame):
        raise _Stop()

    signal.signal(signal.SIGTERM, on_term)
    with zenoh.open(zenoh_config(endpoints)) as session, McapRecorder.to_path(out) as rec:
        rc = RunClock()
        bus = ZenohBus(session, rc.now)
        bus.subscribe(topics.everything(run_id))
        rt = NodeRuntime(bus, run_id, NAME, None, os.getpid())
        if ready_file:
            Path(ready_file).write_text("ready\n")
        others = set(nodes) - {NAME}
        byes: dict[str, Bye] = {}
        def write(inc) -> None:
            if isinstance(inc.msg, RunMeta) and clock == "realtime":
                rc.set_origin(inc.msg.t0_unix)  # receipt times on the run's clock from here on
            _write(rec, inc, clock == "realtime")

        try:
            _record(rt, write, others, byes, lambda: rt.handshake(set(nodes), rc.now, timeout, tap=write))
        except (_Stop, KeyboardInterrupt):
            for inc in rt.drain():
                write(inc)
        bus.close()
    return 0


def _write(rec: McapRecorder, inc, realtime: bool) -> None:
    sent = max(0, int(round(inc.msg.header.t * 1e9)))
    if realtime:  # log time = receipt on the run clock, publish time = the header's send time
        rec.write_raw(inc.topic, inc.payload, max(0, int(round(inc.wall * 1e9))), sent)
    else:  # virtual time: the log is ordered by it
        rec.write_raw(inc.topic, inc.payload, sent)


def _record(rt: NodeRuntime, write, others: set[str], byes: dict, handshake) -> None:
    handshake()  # writes what it reads as it goes, run/meta included
    while True:
        inc = rt.get(timeout=0.2)
        if inc is None:
            continue
        write(inc)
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
