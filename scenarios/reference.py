"""The leader's reference `x_ref(t) = [s_ref, v_ref]` from the scenario's profile.

The profile gives the speed deviation `v_ref(t)` from the cruise speed at breakpoints
`[[t_0, dv_0], [t_1, dv_1], ...]` (times strictly increasing): `v_ref = 0` before `t_0`,
`dv_k` from `t_k` on, then either held until `t_{k+1}` (`interpolation = "step"`) or ramped
linearly to `dv_{k+1}` at `t_{k+1}` (`"linear"`); the last value holds after the last
breakpoint. `s_ref(t) = int_0^t v_ref` (m), computed exactly (v_ref is piecewise linear), so
the reference is a consistent trajectory of a vehicle in its slot moving at
`cruise_speed + v_ref`. An empty profile is the cruise slot itself, `x_ref = 0`.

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
    if not scenario.leader.profile and isinstance(t, float):
        return np.zeros(2)
    ts = np.atleast_1d(np.asarray(t, dtype=float))
    out = np.zeros((ts.size, 2))
    if scenario.leader.profile:
        tk, vk, slope, sk = _segments(scenario.leader)
        k = np.searchsorted(tk, ts, side="right") - 1  # the breakpoint in force, -1 before t_0
        on = k >= 0
        kk = k[on]
        tau = ts[on] - tk[kk]
        out[on, 1] = vk[kk] + slope[kk] * tau
        out[on, 0] = sk[kk] + vk[kk] * tau + 0.5 * slope[kk] * tau**2
    return out[0] if np.ndim(t) == 0 else out


@lru_cache(maxsize=64)
def _segments(leader: Leader) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per breakpoint k: its time, `v_ref(t_k)`, the slope `dv/dt` on `[t_k, t_{k+1})` (0
    after the last) and `s_ref(t_k)`. Built once per profile (the models are frozen); the
    arrays are read-only."""
    tk = np.array([p[0] for p in leader.profile])
    vk = np.array([p[1] for p in leader.profile])
    slope = np.zeros(len(tk))
    if leader.interpolation == "linear":
        slope[:-1] = np.diff(vk) / np.diff(tk)
    span = np.diff(tk)
    sk = np.concatenate(([0.0], np.cumsum(vk[:-1] * span + 0.5 * slope[:-1] * span**2)))
    for a in (tk, vk, slope, sk):
        a.flags.writeable = False
    return tk, vk, slope, sk


def horizon_reference(scenario: Scenario, step: int, Np: int) -> np.ndarray:
    """`x_ref(k+1) .. x_ref(k+Np)` as `(Np, 2)`."""
    if not scenario.leader.profile:  # the cruise slot itself, every step of a run
        return np.zeros((Np, 2))
    return reference(scenario, np.array([step_instant(step + 1 + j, scenario.dt) for j in range(Np)]))
