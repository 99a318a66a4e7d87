"""The instants of a run, in whole nanoseconds: one rounding rule for every engine, every
clock and the scenario's schema (its period must be one)."""

from __future__ import annotations

import math


def instant(t: float) -> float:
    """`t` (seconds) as an instant of a run: to the nearest nanosecond, so that the ways of
    reaching one instant give one float. A plan sent at step k with a delay of one period
    arrives at `k*0.1 + 0.1`, which is a bit above the next step's `(k+1)*0.1` for 125 of
    the first 600 steps and a bit below it for 33: that last bit made the plan late or in
    time. Every arrival (`bus.engine.delivery`) and every step's instant (`step_instant`) is one,
    so an arrival that reaches a step, or another node's trigger time, equals it. Delays
    and steps are far coarser than a nanosecond (the period is a whole number of them, which
    the scenario's schema checks), and a run's float error far finer (some 1e-11 s after a
    day)."""
    return round(t, 9)


def step_instant(k: int, dt: float) -> float:
    """The instant of step k: what every clock, the plant and the agents take for it."""
    return instant(k * dt)


def window(t: float, dt: float) -> int:
    """Index of the sampling window `[k dt, (k+1) dt)` holding t (robust to round-off: an
    instant, a whole number of nanoseconds, is a quarter of one from `t / dt`'s error)."""
    return int(math.floor((t + 2.5e-10) / dt))
