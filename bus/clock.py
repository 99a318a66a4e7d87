"""Time from one place (STYLE 6). Every wall-clock reading in coopcruise goes through
here; the core never reads a clock.

* `stopwatch()`: a monotonic reading in seconds, for measuring compute time.
* `VirtualClock` (in `bus.memory`) drives `simulate` and the lockstep emulator.
"""

from __future__ import annotations

import time


def stopwatch() -> float:
    """Monotonic seconds (arbitrary origin), for durations only."""
    return time.perf_counter()
