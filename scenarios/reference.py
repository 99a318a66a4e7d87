"""The leader's reference `x_ref(t) = [s_ref, v_ref]` from the scenario's profile.

The profile is a piecewise-constant speed deviation `[[t_0, dv_0], [t_1, dv_1], ...]`
(dv = 0 before t_0); `s_ref` is its integral, so the reference is a consistent trajectory.
An empty profile is the cruise slot itself, `x_ref = 0`.
"""

from __future__ import annotations

import numpy as np

from .schema import Scenario


def reference(scenario: Scenario, t: np.ndarray | float) -> np.ndarray:
    """`x_ref` at times t (s): shape `(len(t), 2)`, or `(2,)` for a scalar t."""
    ts = np.atleast_1d(np.asarray(t, dtype=float))
    out = np.zeros((ts.size, 2))
    points = sorted(scenario.leader.profile)
    for k, (t0, dv) in enumerate(points):  # each breakpoint adds a speed step from t0 on
        prev = points[k - 1][1] if k > 0 else 0.0
        active = ts >= t0
        out[active, 1] += dv - prev
        out[active, 0] += (dv - prev) * (ts[active] - t0)
    return out[0] if np.ndim(t) == 0 else out


def horizon_reference(scenario: Scenario, step: int, Np: int) -> np.ndarray:
    """`x_ref(k+1) .. x_ref(k+Np)` as `(Np, 2)`."""
    return reference(scenario, (step + 1 + np.arange(Np)) * scenario.dt)
