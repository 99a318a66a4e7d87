"""`coopcruise router`: a Zenoh router for nodes in client mode (containers, several
hosts). eclipse-zenoh opens a session in router mode from Python: no separate binary.

With a run id it ends with that run, on the coordinator's last word (its bye saying
`closed` or `failed: ...`), so that `docker-compose up` returns by itself. Without
one it serves until SIGTERM or Ctrl-C.

With keys it is where Zenoh's rules are applied to what clients publish, so it is the one
that can count what they deny (bus.zenoh.denials): with a run id it says so on its diagnostics
topic (`node/router/diagnostics`, in the log), within a second of a denial, and prints
each new kind of denial.
"""

from __future__ import annotations

import signal

from ..wire import topics
from .access import ROUTER
from ..engine.clock import sleep, stopwatch
from ..wire.messages import Bye
from .presence import Presence
from .reporter import Reporter
from .runtime import ABORT_LINGER_S, LINGER_AFTER_S, closing
from .bus import ZenohBus, ZenohEndpoints, open_session


class _Stop(Exception):
    pass


def main(listen: list[str], run_id: str | None = None, log=print, keys: str | None = None) -> int:
    """With a keys folder (bus.zenoh.access) the router checks every client's password against
    its dictionary and applies the access rules to what they publish."""
    def on_term(signum, frame):
        raise _Stop()

    signal.signal(signal.SIGTERM, on_term)
    endpoints = ZenohEndpoints(mode="router", listen=tuple(listen), keys=keys or None)
    try:
        with open_session(endpoints, ROUTER) as session:
            log(f"router: listening on {', '.join(listen)}" + (f", until run {run_id} ends" if run_id else "")
                + (" (authenticated, access rules on)" if keys else ""))
            if not run_id:
                while True:  # not signal.pause(): a SIGTERM taken by one of Zenoh's threads
                    sleep(0.2)  # would never wake it; the handler runs here within 0.2 s
            bus = ZenohBus(session, stopwatch)
            bus.subscribe(topics.nodes(run_id))
            coordinator = Presence(session, run_id, topics.COORDINATOR, stopwatch)
            reason = _until_the_run_ends(bus, _Reporter(bus, run_id, log), coordinator)
            log(f"router: run {run_id}: {reason}")
            # the coordinator exits first (`up --exit-code-from coordinator` takes its status)
            sleep(ABORT_LINGER_S if reason.startswith("failed") else LINGER_AFTER_S)
    except (_Stop, KeyboardInterrupt):
        pass
    return 0


class _Reporter:
    """The router's diagnostics: what Zenoh's rules denied so far, by reason, published as
    a node publishes what it drops (bus.zenoh.reporter), and each new reason printed."""

    def __init__(self, bus: ZenohBus, run_id: str, log):
        self.reporter = Reporter(bus, run_id, ROUTER)
        self.log, self.said = log, set()

    def __call__(self) -> None:
        if not self.reporter.news():
            return
        rejected = self.reporter.report(0.0).rejected
        for r in sorted(set(rejected) - self.said):
            self.log(f"router: {r}")
        self.said |= set(rejected)


def _until_the_run_ends(bus: ZenohBus, report, coordinator: Presence) -> str:
    """The coordinator's last word; or, with the coordinator away from the bus, the
    recorder's bye (the log is finished: nothing more will come)."""
    while True:
        report()
        got = bus.receive(timeout=0.5)
        if got is None:
            continue
        msg = got[1]
        if closing(msg):
            return msg.reason
        if isinstance(msg, Bye) and msg.header.sender == topics.RECORDER and coordinator.away_s() > 0:
            return f"the recorder finished the log without the coordinator: {msg.reason}"
