"""`coopcruise metrics`: figures of merit computed from a run's log alone (SPEC §4).

Edges are the graph's edges plus the leader's pinning to its reference, so the platoon is
synchronized only if it also holds the reference. The error on an edge is the Euclidean
norm `|x_i - x_j|` of the state difference.

* `end_reason`: the plant's run/end (`completed`, `diverged`, `collided`, `uncontrolled`, `failed`); where the log has
  none, `failed` when the coordinator gave the run up (a node died: its bye says why) and
  `interrupted` otherwise (the run was stopped, or its writer killed). Such a run gets no
  verdict: `synchronized` and `bargain_reached` are null.
* `sync_error_final`: max over edges and over the last 10% of the run.
* `sync_error_peak`: the largest edge error over the run: the initial spread (the largest
  edge error at t = 0, `sync_error_initial`) on the paper presets, where the errors start
  at their largest; the transient's peak on a run that starts in formation (leader-brake).
* `synchronized`: the run completed and `sync_error_final <= 5%` of `sync_error_peak`.
* `agreement_time_s`: the first time from which the largest edge error stays below
  `controller.agreement_delta` to the end (the paper's Algorithm 1 test), else null.
* `bargain_reached`: every beta's step-to-step change over the last 10% of the run stays
  below `controller.bargain_tol` times the largest beta of the run (relative to the run's
  scale: beta itself tends to zero; the largest is the initial one on the paper presets,
  while a run that starts in formation starts from beta = eps_abs); null for controllers
  without a disagreement point.
* `beta_final_ratio`: the largest `beta_i(end) / beta_i(0)`: near zero when the bargain
  ends in agreement (1e-10 on the paper presets), a sizeable fraction when the betas
  settle at the costs of a platoon that cannot agree (meaningless on a run that starts in
  formation, where beta_i(0) is eps_abs).
* `agreed_steps`, `disagreement_steps`, `fallback_steps`: counts of vehicle-steps (N
  vehicles x steps) by status; the first two null for controllers without a bargain.
* `first_fallback`: the earliest fallback step, `step k, vehicle i: why` (a solver that
  failed, or a plug-in that raised or returned what it must not), else null.
* `certified_optimal_steps`, `certified_infeasible_steps`, `max_kkt_residual`: what the
  plans say shows each decision right (docs/design.md, "Exact decisions").
* `tick_error_ms_*` (real time): how late the plant's ticks woke; `bus_latency_ms_*`
  (real time): from a state, command or plan header's send time to its receipt by the
  recorder, as MCAP log time minus publish time.
* `delay_error_ms_<link>_p50/p99/max` (link: sensor, actuation, v2v): how much later
  than its send time plus the network model's delay a delivered message reached its
  receiver (real time, when the bus was slower than the model; 0 in virtual time and
  lockstep, where the delay applied is the draw); null for an ideal link class.
* `string_stability_gain`: the largest ratio `||e_ij||_2 / ||e_jm||_2` of position errors
  on consecutive edges `m -> j -> i` of the graph, the leader's edge measured against its
  reference; null when the graph has no two consecutive edges. Superseded by the figures
  below (it divides the first follower's error by the leader's tracking error, so it is
  above 1 in every run, and contradicts `string_stable`); kept in `metrics.csv` for the sweeps
  that read it; not drawn, nor in a sweep's report.

String stability, as CACC work measures it (Ploeg et al., "Lp string stability of
cascaded systems", IEEE TCST 2014; Naus et al., IEEE TVT 2010). Vehicle i follows vehicle
i - 1 on the road (the order of `vehicles`, whatever the communication graph). Its spacing
error, in the state's units (m),

    e_i(t) = s_{i-1}(t) - s_i(t) = gap_i(t) - spacing_m          (i >= 1)

is positive when the gap is larger than desired. The leader's entry is its position error
against its reference, `e_0 = s_ref - s_0` (the spacing error to a virtual vehicle driving
the reference one slot ahead); it is reported but enters no ratio: as in that literature,
the first follower's error is the string's response to the leader's manoeuvre, and the
ratios run from vehicle 2 on.

* `spacing_error_peak_m` (per vehicle): `max_t |e_i(t)|` (m).
* `spacing_error_l2` (per vehicle): `sqrt(dt sum_k e_i(t_k)^2)` over every logged state
  (m s^0.5), the discrete L2 norm.
* `string_gain_peak`, `string_gain_l2` (per vehicle, null for vehicles 0 and 1): the
  ratios `peak_i / peak_{i-1}` and `l2_i / l2_{i-1}`; null where the predecessor's norm is 0.
* `string_gain_peak_max`, `string_gain_l2_max`: the largest of those ratios (null with
  fewer than 3 vehicles or no defined ratio): the scalars a sweep plots.
* `string_stable`: every ratio at most 1, i.e. `peak_i <= peak_{i-1}` and `l2_i <= l2_{i-1}`
  for every i >= 2 (a follower with an error behind a predecessor without one is not
  string stable); null with fewer than 3 vehicles or when the run did not finish.

Only logged states with every vehicle's state finite enter these norms.

Safety, as that work reads a run (the follower i behind i - 1 on the road):

* `time_headway_min_s`: the smallest `gap_i / speed_i` over the followers and the run,
  where the follower moves (speed above 0.1 m/s).
* `ttc_min_s`: the smallest time to collision `gap_i / (speed_i - speed_{i-1})` where the
  follower closes in (null: nobody ever closed in).
* `collisions`: each follower whose gap reached `faults.collision_gap_m` (default 0: the
  bumpers touch) or less, at its first such state: `[{"vehicle": i, "t": t, "gap_m": gap}]`
  (empty: none); `collided` whether there was one. A run that stops at its first collision
  (`faults.on_collision = "stop"`, the default) ends `collided`: it gets a verdict (not
  synchronized), like a diverged one.
* `uncontrolled`: each time a vehicle's states said it was on the plant's fallback for
  longer than `faults.uncontrolled_s`: `[{"vehicle": i, "t": t}]`, t the state that
  crossed it. A run that stops there (`faults.on_uncontrolled = "stop"`, the default) ends
  `uncontrolled`, with a verdict.
* `jerk_rms`: the root mean square of the jerk (m/s^3), from the per-period acceleration
  `(v(k+1) - v(k)) / dt`, over every vehicle.
* `input_energy`: `dt sum_k sum_i u_i(k)^2`, the inputs the controllers applied.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict

from ..scenarios.reference import reference
from ..scenarios.schema import BARGAINING_KINDS
from .rundata import RunData


def _edges(run: RunData) -> list[tuple[int, int]]:
    return [(j, i) for j, i in run.scenario.graph.edges]


def edge_errors(run: RunData) -> np.ndarray:
    """`(T, E+1)` state-error norms: the leader vs its reference, then every edge."""
    xref = reference(run.scenario, run.t)
    cols = [np.linalg.norm(run.x[:, 0] - xref, axis=1)]
    cols += [np.linalg.norm(run.x[:, i] - run.x[:, j], axis=1) for j, i in _edges(run)]
    return np.stack(cols, axis=1)


def _string_gain(run: RunData) -> float | None:
    edges = _edges(run)
    xref = reference(run.scenario, run.t)
    def err(j, i):
        return run.x[:, j, 0] - run.x[:, i, 0]
    upstream = {i: j for j, i in edges}
    gains = []
    for j, i in edges:
        if j == 0:
            prev = xref[:, 0] - run.x[:, 0, 0]
        elif j in upstream:
            prev = err(upstream[j], j)
        else:
            continue
        den = float(np.linalg.norm(prev))
        if den > 0:
            gains.append(float(np.linalg.norm(err(j, i))) / den)
    return max(gains) if gains else None


def spacing_errors(run: RunData) -> np.ndarray:
    """`(T, N)` spacing errors (m): `e_0 = s_ref - s_0`, `e_i = s_{i-1} - s_i` for i >= 1."""
    s = run.x[:, :, 0]
    ahead = np.concatenate([reference(run.scenario, run.t)[:, :1], s[:, :-1]], axis=1)
    return ahead - s


@dataclass(frozen=True)
class StringStability:
    """Per-vehicle spacing-error norms and their ratios along the string (module docstring)."""

    peak: tuple[float, ...]  # (N,) max |e_i| (m)
    l2: tuple[float, ...]  # (N,) sqrt(dt sum e_i^2) (m s^0.5)
    gain_peak: tuple[float | None, ...]  # (N,) peak_i / peak_{i-1}, None for i < 2 or a zero predecessor
    gain_l2: tuple[float | None, ...]  # (N,) l2_i / l2_{i-1}, likewise
    stable: bool | None  # every ratio <= 1; None with fewer than 3 vehicles

    @property
    def gain_peak_max(self) -> float | None:
        return _max_defined(self.gain_peak)

    @property
    def gain_l2_max(self) -> float | None:
        return _max_defined(self.gain_l2)


def _max_defined(values: tuple[float | None, ...]) -> float | None:
    defined = [v for v in values if v is not None]
    return max(defined) if defined else None


def _ratios(norms: np.ndarray) -> tuple[float | None, ...]:
    return tuple(
        None if i < 2 or norms[i - 1] == 0 else float(norms[i] / norms[i - 1]) for i in range(len(norms))
    )


def string_stability(run: RunData) -> StringStability:
    """Peak and L2 norms of every vehicle's spacing error and their ratios to the
    predecessor's (vehicle i against i - 1, i >= 2)."""
    e = spacing_errors(run)
    e = e[np.all(np.isfinite(e), axis=1)]
    n = e.shape[1]
    peak = np.max(np.abs(e), axis=0) if len(e) else np.zeros(n)
    l2 = np.sqrt(run.scenario.dt * np.sum(e**2, axis=0))
    stable = None
    if n >= 3 and len(e):
        stable = bool(np.all(peak[2:] <= peak[1:-1]) and np.all(l2[2:] <= l2[1:-1]))
    return StringStability(
        peak=tuple(map(float, peak)), l2=tuple(map(float, l2)),
        gain_peak=_ratios(peak), gain_l2=_ratios(l2), stable=stable,
    )


def _pct(a: np.ndarray, q: float) -> float | None:
    a = a[np.isfinite(a)]
    return float(np.percentile(a, q)) if a.size else None


class Metrics(BaseModel):
    """The figures of `coopcruise metrics`, typed (this module's docstring says what each
    one means); `model_dump()` is the command's `--json`. None where a figure does not
    apply to the run."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    scenario: str
    controller: str
    n_vehicles: int
    duration_s: float
    completed: bool
    diverged: bool
    end_reason: str
    synchronized: bool | None
    agreement_time_s: float | None
    sync_error_initial: float
    sync_error_final: float
    sync_error_peak: float
    sync_error_rms: float
    bargain_reached: bool | None
    beta_final_ratio: float | None
    string_stability_gain: float | None
    string_stable: bool | None
    string_gain_peak_max: float | None
    string_gain_l2_max: float | None
    spacing_error_peak_m: list[float | None]
    spacing_error_l2: list[float | None]
    string_gain_peak: list[float | None]
    string_gain_l2: list[float | None]
    min_gap_m: float | None
    speed_max: float
    deadline_misses: int
    solve_ms_p50: float | None
    solve_ms_p99: float | None
    fallback_steps: int
    first_fallback: str | None
    disagreement_steps: int | None
    agreed_steps: int | None
    certified_optimal_steps: int
    certified_infeasible_steps: int
    max_kkt_residual: float | None
    engine: str
    clock: str
    tick_error_ms_p99: float | None
    tick_error_ms_max: float | None
    bus_latency_ms_p50: float | None
    bus_latency_ms_p99: float | None
    delay_error_ms_sensor_p50: float | None
    delay_error_ms_sensor_p99: float | None
    delay_error_ms_sensor_max: float | None
    delay_error_ms_actuation_p50: float | None
    delay_error_ms_actuation_p99: float | None
    delay_error_ms_actuation_max: float | None
    delay_error_ms_v2v_p50: float | None
    delay_error_ms_v2v_p99: float | None
    delay_error_ms_v2v_max: float | None
    messages_rejected: int
    messages_denied: int
    time_headway_min_s: float | None
    ttc_min_s: float | None
    collided: bool
    collisions: list[dict]
    uncontrolled: list[dict]
    jerk_rms: float | None
    input_energy: float | None


def compute_metrics(run: RunData) -> dict:
    c = run.scenario.controller
    T = len(run.t)
    diverged = run.end is not None and run.end.reason == "diverged"
    completed = run.end is not None and run.end.reason == "completed"
    # a run that stopped short (no run/end: its log was cut, or it was interrupted) gets no
    # verdict on agreement; a diverged one does (it did not agree)
    stopped = run.end is not None and run.end.reason in ("collided", "uncontrolled")  # by a fault, with a verdict
    finished = completed or diverged or stopped
    err = edge_errors(run)
    worst = np.nanmax(err, axis=1)
    tail = max(1, int(np.ceil(0.1 * T)))
    spread0 = float(worst[0])
    peak = float(np.nanmax(worst))
    final = float(np.nanmax(worst[-tail:]))
    agreement = _agreement(run, worst < c.agreement_delta) if completed else None
    bargain, beta_ratio = _bargain(run.beta, c.bargain_tol, completed)
    status = run.status
    bargains = run.kind in BARGAINING_KINDS  # else no bargain to agree on
    gaps = run.gap[np.isfinite(run.gap)]
    ss = string_stability(run)
    return {
        "scenario": run.scenario.name,
        "controller": run.kind,
        "n_vehicles": run.scenario.n_vehicles,
        "duration_s": float(run.t[-1]),
        "completed": completed,
        "diverged": diverged,
        "end_reason": run.end.reason if run.end else "failed" if run.failed else "interrupted",
        "synchronized": bool(completed and final <= 0.05 * peak) if finished else None,
        "agreement_time_s": agreement,
        "sync_error_initial": spread0,
        "sync_error_final": final,
        "sync_error_peak": peak,
        "sync_error_rms": float(np.sqrt(np.nanmean(err**2))),
        "bargain_reached": bargain if finished else None,
        "beta_final_ratio": beta_ratio,
        "string_stability_gain": _string_gain(run),
        "string_stable": ss.stable if finished else None,
        "string_gain_peak_max": ss.gain_peak_max,
        "string_gain_l2_max": ss.gain_l2_max,
        "spacing_error_peak_m": list(ss.peak),
        "spacing_error_l2": list(ss.l2),
        "string_gain_peak": list(ss.gain_peak),
        "string_gain_l2": list(ss.gain_l2),
        "min_gap_m": float(gaps.min()) if gaps.size else None,
        "speed_max": float(np.nanmax(run.speed)),
        "deadline_misses": int(run.late),
        "solve_ms_p50": _pct(run.solve_ms, 50),
        "solve_ms_p99": _pct(run.solve_ms, 99),
        "fallback_steps": int((status == "fallback").sum()),
        "first_fallback": run.first_fallback or None,
        "disagreement_steps": int((status == "disagreement").sum()) if bargains else None,
        "agreed_steps": int((status == "agreed").sum()) if bargains else None,
        "certified_optimal_steps": int((run.certificate == "optimal").sum()),
        "certified_infeasible_steps": int((run.certificate == "infeasible").sum()),
        "max_kkt_residual": float(np.nanmax(run.kkt_residual)) if np.isfinite(run.kkt_residual).any() else None,
        "engine": run.meta.engine,
        "clock": run.meta.clock,
        "tick_error_ms_p99": _pct(run.tick_error_ms, 99) if run.meta.clock == "realtime" else None,
        "tick_error_ms_max": float(run.tick_error_ms.max()) if run.meta.clock == "realtime" and run.tick_error_ms.size else None,
        "bus_latency_ms_p50": _pct(run.latency_ms, 50),
        "bus_latency_ms_p99": _pct(run.latency_ms, 99),
        **_delay_errors(run),
        **_dropped(run),
        **safety(run),
    }


def safety(run: RunData) -> dict:
    """Time headway, time to collision, collisions, jerk and input energy (the module's
    docstring)."""
    gap, speed, dt = run.gap[:, 1:], run.speed, run.scenario.dt
    follower = speed[:, 1:]
    moving = np.isfinite(gap) & (follower > 0.1)
    headway = gap[moving] / follower[moving]
    closing = follower - speed[:, :-1]
    closes = np.isfinite(gap) & np.isfinite(closing) & (closing > 0) & (gap > 0)
    ttc = gap[closes] / closing[closes]
    collisions = []
    for i in range(gap.shape[1]):
        hit = np.flatnonzero(gap[:, i] <= run.scenario.faults.collision_gap_m)
        if hit.size:
            k = int(hit[0])
            collisions.append({"vehicle": i + 1, "t": float(run.t[k]), "gap_m": float(gap[k, i])})
    collisions.sort(key=lambda c: (c["t"], c["vehicle"]))
    uncontrolled = _uncontrolled(run)
    v = run.x[:, :, 1]
    acc = np.diff(v, axis=0) / dt
    jerk = np.diff(acc, axis=0) / dt
    jerk = jerk[np.all(np.isfinite(jerk), axis=1)]
    u = run.u[np.all(np.isfinite(run.u), axis=1)]
    return {
        "time_headway_min_s": float(headway.min()) if headway.size else None,
        "ttc_min_s": float(ttc.min()) if ttc.size else None,
        "collided": bool(collisions),
        "collisions": collisions,
        "uncontrolled": uncontrolled,
        "jerk_rms": float(np.sqrt(np.mean(jerk**2))) if jerk.size else None,
        "input_energy": float(dt * np.sum(u**2)) if u.size else None,
    }


def _uncontrolled(run: RunData) -> list[dict]:
    """Each time a vehicle's fallback (its states' `fallback`) lasted longer than
    faults.uncontrolled_s: the vehicle and the time of the state that crossed it."""
    limit = run.scenario.faults.uncontrolled_s / run.scenario.dt
    out = []
    for i in range(run.on_fallback.shape[1]):
        n = 0
        for k, on in enumerate(run.on_fallback[:, i]):
            n = n + 1 if on else 0
            if n == int(np.floor(limit + 1e-9)) + 1:
                out.append({"vehicle": i, "t": float(run.t[k])})
    return sorted(out, key=lambda c: (c["t"], c["vehicle"]))


def _agreement(run: RunData, below: np.ndarray) -> float | None:
    """The first time from which the largest edge error stays below Delta to the end."""
    if not below[-1]:
        return None
    k = len(below) - 1
    while k > 0 and below[k - 1]:
        k -= 1
    return float(run.t[k])


def _bargain(betas: np.ndarray, tol: float, completed: bool) -> tuple[bool | None, float | None]:
    """Bargain reached (every beta's step-to-step change over the last 10% below `tol`
    times the run's largest beta), and the largest beta_i(end) / beta_i(0)."""
    if not np.isfinite(betas).any():
        return None, None
    b = betas[np.all(np.isfinite(betas), axis=1)]
    if not len(b):
        return False, None
    bargain = None
    if completed and len(b) > 2:
        btail = b[-max(2, int(np.ceil(0.1 * len(b)))):]
        scale = float(np.max(np.abs(b)))
        bargain = bool(np.max(np.abs(np.diff(btail, axis=0))) <= tol * scale)
    return bargain, float(np.max(np.abs(b[-1]) / np.maximum(np.abs(b[0]), 1e-300)))


def _dropped(run: RunData) -> dict:
    """What the nodes dropped on receipt: bad traffic (the application's checks) and what
    Zenoh's access rules denied. A message kept out of a decision because a newer one of
    its sender came first (the network model's reordering) is not bad traffic."""
    from ..bus.wire.messages import DENIED_BY_ZENOH as DENIED, STALE_PLAN, STALE_STATE

    denied = sum(c for r, c in run.rejected.items() if r.startswith(DENIED))
    bad = sum(c for r, c in run.rejected.items() if not r.startswith(DENIED) and r not in (STALE_PLAN, STALE_STATE))
    return {"messages_rejected": bad, "messages_denied": denied}


def _delay_errors(run: RunData) -> dict:
    """Per link class, how far the applied delay exceeded the network model's draw (ms):
    a message that the bus brought later than its send time plus its delay counts from
    its receipt. Zero in virtual time; null for an ideal link class (no events)."""
    out = {}
    net = run.net
    for link in ("sensor", "actuation", "v2v"):
        late = net.late_ms[(net.link == link) & ~net.dropped] if len(net) else np.zeros(0)
        for name, q in (("p50", 50), ("p99", 99)):
            out[f"delay_error_ms_{link}_{name}"] = _pct(late, q)
        out[f"delay_error_ms_{link}_max"] = float(late.max()) if late.size else None
    return out


def format_metrics(m: dict) -> str:
    width = max(len(k) for k in m)
    lines = []
    for k, v in m.items():
        lines.append(f"{k:<{width}}  {_fmt(v)}")
    return "\n".join(lines)


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    if isinstance(v, list) and v and isinstance(v[0], dict):  # collisions, uncontrolled
        return "; ".join(f"vehicle {c['vehicle']} at t={c['t']:g} s" + (f" (gap {c['gap_m']:.3g} m)" if "gap_m" in c else "")
                         for c in v)
    if isinstance(v, list):  # per-vehicle figures
        return "[" + ", ".join("null" if x is None else _fmt(x) for x in v) + "]"
    return str(v)
