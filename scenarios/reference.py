"""The leader's reference `x_ref(t) = [s_ref, v_ref]` from the scenario's manoeuvre
(`scenarios.leader`).

`v_ref(t)` is the speed deviation from the cruise speed and `s_ref(t) = int_0^t v_ref` (m),
computed exactly, so the reference is a consistent trajectory of a vehicle in its slot
moving at `cruise_speed + v_ref`. A profile, a brake and a trace are piecewise linear in
`v_ref` (breakpoints `[[t_0, dv_0], [t_1, dv_1], ...]`: `v_ref = 0` before `t_0`, `dv_k` from
`t_k` on, then either held until `t_{k+1}` (`step`) or ramped linearly to `dv_{k+1}` at
`t_{k+1}` (`linear`), the last value held after the last breakpoint); a sine is integrated
in closed form, its ramp-in too. The cruise slot itself is `x_ref = 0`.

A pure function of time and the scenario: every engine reaches it through
`agents.node.decision_inputs` (the agents of `simulate` and `emulate`, and `replay`), and
`tools.metrics` measures against it.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from .instants import step_instant
from .schema import Leader, Scenario


def reference(scenario: Scenario, t: np.ndarray | float) -> np.ndarray:
    """`x_ref` at times t (s): shape `(len(t), 2)`, or `(2,)` for a scalar t."""
    leader = scenario.leader
    if leader.is_cruise and isinstance(t, float):
        return np.zeros(2)
    ts = np.atleast_1d(np.asarray(t, dtype=float))
    out = np.zeros((ts.size, 2))
    if leader.kind == "sine":
        _sine(leader, ts, out)
    elif not leader.is_cruise:
        tk, vk, slope, sk = _segments(leader, scenario.cruise_speed, scenario.speed_min)
        k = np.searchsorted(tk, ts, side="right") - 1  # the breakpoint in force, -1 before t_0
        on = k >= 0
        kk = k[on]
        tau = ts[on] - tk[kk]
        out[on, 1] = vk[kk] + slope[kk] * tau
        out[on, 0] = sk[kk] + vk[kk] * tau + 0.5 * slope[kk] * tau**2
    return out[0] if np.ndim(t) == 0 else out


def _sine(leader: Leader, ts: np.ndarray, out: np.ndarray) -> None:
    """`v_ref = A r(tau) sin(w tau)` for `tau = t - start >= 0`, `r` ramping from 0 to 1 over
    `ramp_cycles` periods, and its integral: `(sin(w tau) - w tau cos(w tau)) / (w^2 T_r)`
    during the ramp (of length `T_r`), `S(T_r) + (cos(w T_r) - cos(w tau)) / w` after it
    (times A)."""
    a, w = leader.amplitude_mps, 2 * np.pi * leader.frequency_hz
    tau = np.maximum(ts - leader.start_s, 0.0)
    ramp = leader.ramp_cycles / leader.frequency_hz
    if ramp > 0:
        inside = tau < ramp
        ti = np.minimum(tau, ramp)
        v_in = ti / ramp * np.sin(w * ti)
        s_in = (np.sin(w * ti) - w * ti * np.cos(w * ti)) / (w**2 * ramp)
        s_ramp = (np.sin(w * ramp) - w * ramp * np.cos(w * ramp)) / (w**2 * ramp)
        s_out = s_ramp + (np.cos(w * ramp) - np.cos(w * tau)) / w
        out[:, 1] = a * np.where(inside, v_in, np.sin(w * tau))
        out[:, 0] = a * np.where(inside, s_in, s_out)
    else:
        out[:, 1] = a * np.sin(w * tau)
        out[:, 0] = a * (1 - np.cos(w * tau)) / w


@lru_cache(maxsize=64)
def _segments(leader: Leader, cruise_speed: float, speed_min: float) -> tuple[np.ndarray, ...]:
    """Per breakpoint k: its time, `v_ref(t_k)`, the slope `dv/dt` on `[t_k, t_{k+1})` (0
    after the last) and `s_ref(t_k)`. Built once per manoeuvre (the models are frozen); the
    arrays are read-only."""
    points, interpolation = leader.breakpoints(cruise_speed, speed_min)
    tk = np.array([p[0] for p in points])
    vk = np.array([p[1] for p in points])
    slope = np.zeros(len(tk))
    if interpolation == "linear":
        slope[:-1] = np.diff(vk) / np.diff(tk)
    span = np.diff(tk)
    sk = np.concatenate(([0.0], np.cumsum(vk[:-1] * span + 0.5 * slope[:-1] * span**2)))
    for a in (tk, vk, slope, sk):
        a.flags.writeable = False
    return tk, vk, slope, sk


def horizon_reference(scenario: Scenario, step: int, Np: int) -> np.ndarray:
    """`x_ref(k+1) .. x_ref(k+Np)` as `(Np, 2)`."""
    if scenario.leader.is_cruise:  # the cruise slot itself, every step of a run
        return np.zeros((Np, 2))
    return reference(scenario, np.array([step_instant(step + 1 + j, scenario.dt) for j in range(Np)]))
