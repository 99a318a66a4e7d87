"""A recorded run as arrays: everything metrics and plots need, computed from a run's
messages alone (no file, no MCAP: `runlog` reads the file)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..bus.messages import Plan, PlantState, RunEnd, RunMeta, Tick
from ..scenarios.schema import Scenario


@dataclass(frozen=True)
class RunData:
    path: str
    meta: RunMeta
    scenario: Scenario
    t: np.ndarray  # (T,) state times (s)
    x: np.ndarray  # (T, N, 2) plant states
    speed: np.ndarray  # (T, N)
    gap: np.ndarray  # (T, N), nan for vehicle 0
    plan_t: np.ndarray  # (K,) step times of the plans
    u: np.ndarray  # (K, N) commanded inputs (nan where no plan)
    psi: np.ndarray  # (K, N)
    beta: np.ndarray  # (K, N), nan for controllers without one
    status: np.ndarray  # (K, N) of str ('' where no plan)
    solve_ms: np.ndarray  # (K, N)
    certificate: np.ndarray  # (K, N) of str: optimal, infeasible, none ('' where no plan)
    kkt_residual: np.ndarray  # (K, N), nan where none
    late: int  # deadline misses (vehicle-periods)
    end: RunEnd | None
    tick_error_ms: np.ndarray  # (ticks,) how late the plant woke (real time), else zeros
    latency_ms: np.ndarray  # send -> recorder receipt of every networked message (real time), else empty

    @property
    def kind(self) -> str:
        return self.scenario.controller.kind

    @property
    def label(self) -> str:
        return f"{self.scenario.name} / {self.kind}"


def run_data(path: str, msgs: list, meta: RunMeta, scenario: Scenario) -> RunData:
    """The arrays of a run from its logged messages (in log order), `path` naming it."""
    n, steps = scenario.n_vehicles, scenario.n_steps
    x = np.full((steps + 1, n, 2), np.nan)
    speed = np.full((steps + 1, n), np.nan)
    gap = np.full((steps + 1, n), np.nan)
    u = np.full((steps, n), np.nan)
    psi, beta, solve = (np.full((steps, n), np.nan) for _ in range(3))
    status = np.full((steps, n), "", dtype=object)
    cert = np.full((steps, n), "", dtype=object)
    kkt = np.full((steps, n), np.nan)
    late, end, last = 0, None, 0
    tick_err, latency = [], []
    realtime = meta.clock == "realtime"
    for lm in msgs:
        if realtime and isinstance(lm.msg, (PlantState, Plan)) or (realtime and lm.topic.endswith("/command")):
            latency.append((lm.log_time_ns - lm.publish_time_ns) / 1e6)
        m = lm.msg
        if isinstance(m, PlantState):
            k = m.header.step
            x[k, m.vehicle] = m.x
            speed[k, m.vehicle] = m.speed
            gap[k, m.vehicle] = np.nan if m.gap is None else m.gap
            last = max(last, k)
        elif isinstance(m, Plan):
            k, i = m.header.step, m.vehicle
            u[k, i] = m.plan_u[0]
            psi[k, i] = m.psi
            beta[k, i] = np.nan if m.beta is None else m.beta
            status[k, i] = m.status
            cert[k, i] = m.certificate
            kkt[k, i] = np.nan if m.kkt_residual is None else m.kkt_residual
            solve[k, i] = m.solve_ms
        elif isinstance(m, Tick):
            late += len(m.late)
            tick_err.append(m.tick_error_ms)
        elif isinstance(m, RunEnd):
            end = m
    T = last + 1
    return RunData(
        path=path, meta=meta, scenario=scenario, t=np.arange(T) * scenario.dt, x=x[:T],
        speed=speed[:T], gap=gap[:T], plan_t=np.arange(min(T, steps)) * scenario.dt,
        u=u[:T], psi=psi[:T], beta=beta[:T], status=status[:T], solve_ms=solve[:T],
        certificate=cert[:T], kkt_residual=kkt[:T],
        late=late, end=end, tick_error_ms=np.array(tick_err), latency_ms=np.array(latency),
    )
