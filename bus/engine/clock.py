"""Time from one place (STYLE 6). Every wall-clock reading in coopcruise goes through
here; the core never reads a clock.

* `stopwatch()`: a monotonic reading in seconds, for measuring compute time.
* `VirtualClock` (in `bus.engine.memory`) drives `simulate`; `RunClock` real time. Both have
  `now()` (the `Clock` protocol of `bus.engine.transport`).
"""

from __future__ import annotations

import time


def stalls_count(clock: str) -> bool:
    """Does a node that stalls cost its run time on this clock? In real time it does (its
    step misses the tick); in lockstep the window waits for it, so a stall costs only wall
    time. What a node leaves to first use follows from it: an agent imports the solvers'
    backends at its start only where this holds (agents.main.import_solvers), and a
    launcher asks its node starter for them only then (tools.starter)."""
    return clock == "realtime"


def stopwatch() -> float:
    """Monotonic seconds (arbitrary origin), for durations only."""
    return time.perf_counter()


class RunClock:
    """Real time of a run: seconds since its origin (a Unix time every node shares, from
    run/meta), advanced by the monotonic clock so it never jumps. `sleep_until` reports how
    late it woke (the tick error)."""

    def __init__(self, origin_unix: float | None = None):
        self._mono0 = time.monotonic()
        self._wall0 = time.time()
        self.origin = self._wall0 if origin_unix is None else origin_unix

    def set_origin(self, origin_unix: float) -> None:
        self.origin = origin_unix

    def now(self) -> float:
        return (self._wall0 - self.origin) + (time.monotonic() - self._mono0)

    def sleep_until(self, t: float) -> float:
        """Sleep until run time t; returns the lateness in seconds (>= 0)."""
        while True:
            left = t - self.now()
            if left <= 0:
                return -left
            time.sleep(min(left, 0.05) if left > 0.002 else left)


def sleep(seconds: float) -> None:
    time.sleep(seconds)


def unix_now() -> float:
    return time.time()


def utc_stamp() -> str:
    """Now as `YYYYmmddTHHMMSSZ` (UTC), for file names."""
    return time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
