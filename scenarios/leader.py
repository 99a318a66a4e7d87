"""The leader's manoeuvre: what `leader` in a scenario says the pinned leader's reference
speed does (scenarios/reference.py turns it into `x_ref(t)`).

* `profile` (the default): breakpoints `[[t_s, dv_mps], ...]` of the speed deviation from
  the cruise speed, held (`interpolation = "step"`) or ramped (`"linear"`).
* `sine`: `dv(t) = A sin(2 pi f (t - start_s))` from `start_s` on, the amplitude ramped in
  linearly over `ramp_cycles` periods (0: at once). Plexe's sinusoidal manoeuvre is 100 km/h
  +- 10 km/h at 0.2 Hz.
* `brake`: from `start_s`, a constant deceleration `decel_mps2` for `duration_s`, or until
  `target_speed_mps`, or (neither given) to a standstill at `speed_min`: an emergency brake.
* `trace`: a CSV of time (s) and speed (m/s, absolute), interpolated linearly, the last
  speed held after the last time and the first before the first; `file` is relative to the
  scenario file. The trace's points are read into the scenario (`points`), so the run's log
  carries them.
"""

from __future__ import annotations

import math
from typing import Literal

from pydantic import Field, ValidationInfo, model_serializer, model_validator

from .strict import Strict, without_defaults
from .traces import read_columns

MANOEUVRE_FIELDS = ("kind", "amplitude_mps", "frequency_hz", "start_s", "ramp_cycles", "decel_mps2",
                    "duration_s", "target_speed_mps", "file", "points")


class Leader(Strict):
    """The pinned leader's reference speed (this module's docstring). Example, a 5 m/s drop
    over 2 s at 10 s: `profile = [[10, 0], [12, -5]]`, `interpolation = "linear"`; a sine:
    `kind = "sine"`, `amplitude_mps = 2.78`, `frequency_hz = 0.2`."""

    kind: Literal["profile", "sine", "brake", "trace"] = "profile"
    profile: tuple[tuple[float, float], ...] = Field((), description="profile: [[t_s, dv_mps], ...], times "
                                                     "strictly increasing from 0; dv = 0 before the first")
    interpolation: Literal["step", "linear"] = "step"
    amplitude_mps: float = Field(0.0, description="sine: amplitude of the speed (m/s)")
    frequency_hz: float = Field(0.0, description="sine: frequency (Hz)")
    start_s: float = Field(0.0, ge=0, description="sine, brake: when the manoeuvre starts (s)")
    ramp_cycles: float = Field(0.0, ge=0, description="sine: periods over which the amplitude ramps in")
    decel_mps2: float = Field(0.0, description="brake: deceleration (m/s^2, positive)")
    duration_s: float | None = Field(None, gt=0, description="brake: how long it brakes (s)")
    target_speed_mps: float | None = Field(None, description="brake: the speed it brakes to (m/s, absolute)")
    file: str | None = Field(None, description="trace: CSV of t_s, speed_mps (relative to the scenario file)")
    points: tuple[tuple[float, float], ...] = Field((), description="trace: [[t_s, speed_mps], ...], read from "
                                                    "file")

    @model_serializer(mode="wrap")
    def _dump(self, handler):
        return without_defaults(self, handler(self), MANOEUVRE_FIELDS)

    @model_validator(mode="before")
    @classmethod
    def _read_trace(cls, data, info: ValidationInfo):
        if isinstance(data, dict) and data.get("kind") == "trace" and data.get("file") and not data.get("points"):
            base = (info.context or {}).get("base")
            data = {**data, "points": read_columns(str(data["file"]), base, 2)}
        return data

    @model_validator(mode="after")
    def _check(self) -> "Leader":
        if self.kind != "profile" and self.profile:
            raise ValueError(f"profile: only kind = \"profile\" takes breakpoints (kind is {self.kind!r})")
        _check_breakpoints("profile", self.profile)
        if self.kind == "sine":
            if self.amplitude_mps <= 0 or self.frequency_hz <= 0:
                raise ValueError("sine: amplitude_mps and frequency_hz must be positive")
        elif self.kind == "brake":
            if self.decel_mps2 <= 0:
                raise ValueError("decel_mps2: a brake needs a positive deceleration")
            if self.duration_s is not None and self.target_speed_mps is not None:
                raise ValueError("brake: give duration_s or target_speed_mps, not both")
        elif self.kind == "trace":
            if not self.points:
                raise ValueError("file: a trace needs a CSV file of t_s, speed_mps")
            _check_breakpoints("points", self.points)
        return self

    @property
    def is_cruise(self) -> bool:
        """Does the leader just hold its cruise slot (x_ref = 0 throughout)?"""
        return self.kind == "profile" and not self.profile

    def breakpoints(self, cruise_speed: float, speed_min: float) -> tuple[tuple[tuple[float, float], ...], str]:
        """A piecewise-linear manoeuvre (profile, brake, trace) as breakpoints of dv and the
        interpolation between them."""
        if self.kind == "profile":
            return self.profile, self.interpolation
        if self.kind == "brake":
            if self.duration_s is not None:
                span = self.duration_s
            else:
                target = speed_min if self.target_speed_mps is None else self.target_speed_mps
                span = max(0.0, cruise_speed - target) / self.decel_mps2
            return ((self.start_s, 0.0), (self.start_s + span, -self.decel_mps2 * span)), "linear"
        if self.kind == "trace":
            pts = tuple((t, v - cruise_speed) for t, v in self.points)
            if pts[0][0] > 0:
                pts = ((0.0, pts[0][1]), *pts)
            return pts, "linear"
        raise ValueError(f"a {self.kind} manoeuvre has no breakpoints")

    def speed_range(self, cruise_speed: float, speed_min: float) -> tuple[float, float, float]:
        """The lowest and highest reference speed (m/s, absolute), and the time of the worse."""
        if self.kind == "sine":
            return cruise_speed - self.amplitude_mps, cruise_speed + self.amplitude_mps, self.start_s
        pts, _ = self.breakpoints(cruise_speed, speed_min)
        if not pts:
            return cruise_speed, cruise_speed, 0.0
        lo = min(pts, key=lambda p: p[1])
        hi = max(pts, key=lambda p: p[1])
        return cruise_speed + min(0.0, lo[1]), cruise_speed + max(0.0, hi[1]), lo[0] if -lo[1] >= hi[1] else hi[0]


def _check_breakpoints(name: str, points: tuple[tuple[float, float], ...]) -> None:
    for k, (t, v) in enumerate(points):
        if not (math.isfinite(t) and math.isfinite(v)):
            raise ValueError(f"{name}: breakpoint {k} is not finite ({t}, {v})")
        if t < 0:
            raise ValueError(f"{name}: breakpoint {k} is at a negative time ({t:g} s)")
        if k > 0 and t <= points[k - 1][0]:
            raise ValueError(
                f"{name}: breakpoint times must be strictly increasing ({t:g} s after {points[k - 1][0]:g} s)"
            )
