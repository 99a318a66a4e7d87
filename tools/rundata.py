"""A recorded run as arrays: everything metrics and plots need, computed from a run's
messages alone (no file, no MCAP: `runlog` reads the file)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..bus.messages import Bye, Diagnostics, NetEvent, Plan, PlantState, RunEnd, RunMeta, Tick
from ..bus.topics import gave_up
from ..scenarios.schema import Scenario


@dataclass(frozen=True)
class NetEvents:
    """Every `NetEvent` of a run, in log order: what the network model did to one message
    on its way to one receiver (one entry per message and receiver, on a non-ideal link)."""

    step: np.ndarray  # (E,) int, the message's control step
    t: np.ndarray  # (E,) when the message reached the receiver (s); it counts from send time + delay
    topic: np.ndarray  # (E,) of str, the message's topic
    sender: np.ndarray  # (E,) of str, the message's sender
    seq: np.ndarray  # (E,) int, the message's sequence number on its topic
    receiver: np.ndarray  # (E,) of str
    link: np.ndarray  # (E,) of str: sensor, actuation, v2v
    delay_ms: np.ndarray  # (E,) the delay it was given (ms), nan where dropped
    dropped: np.ndarray  # (E,) bool
    late_ms: np.ndarray  # (E,) real time: receipt past send time + delay (ms), the applied delay's error

    def __len__(self) -> int:
        return len(self.step)

    def links(self) -> list[tuple[str, str, str]]:
        """The (sender, receiver, link class) of every link with an event, by link class
        and then by node (agent/2 before agent/10)."""
        found = set(zip(self.sender.tolist(), self.receiver.tolist(), self.link.tolist()))
        return sorted(found, key=lambda srl: (srl[2], _node_key(srl[0]), _node_key(srl[1])))

    def on(self, sender: str, receiver: str, link: str) -> np.ndarray:
        """(E,) bool: the events of one link."""
        return (self.sender == sender) & (self.receiver == receiver) & (self.link == link)


def _node_key(name: str) -> tuple:
    """plant, then agent/0, agent/1, ..., agent/10 (numbers compared as numbers)."""
    head, _, tail = name.rpartition("/")
    return (head, int(tail), "") if tail.isdigit() else (name, -1, name)


def net_events(msgs: list) -> NetEvents:
    """The `NetEvent`s among a run's logged messages (in log order), as columns."""
    ev = [lm.msg for lm in msgs if isinstance(lm.msg, NetEvent)]

    def col(get, dtype=object):
        return np.array([get(e) for e in ev], dtype=dtype)

    return NetEvents(
        step=col(lambda e: e.header.step, np.int64), t=col(lambda e: e.header.t, float),
        topic=col(lambda e: e.topic), sender=col(lambda e: e.msg_sender), seq=col(lambda e: e.msg_seq, np.int64),
        receiver=col(lambda e: e.receiver), link=col(lambda e: e.link),
        delay_ms=col(lambda e: np.nan if e.delay_ms is None else e.delay_ms, float),
        dropped=col(lambda e: e.dropped, bool), late_ms=col(lambda e: e.late_ms, float),
    )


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
    net: NetEvents  # what the network model did to each message (empty on an ideal network)
    rejected: dict[str, int]  # reason -> messages the nodes (and the router) dropped on receipt, their last reports summed
    failed: str = ""  # no run/end: why the coordinator gave the run up (its bye, "failed: ..."), "" if it did not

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
    late, end, last, failed = 0, None, 0, ""
    tick_err, latency = [], []
    reports: dict[str, dict[str, int]] = {}  # sender -> its last report of what it dropped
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
        elif isinstance(m, (Diagnostics, Bye)):
            reports[m.header.sender] = m.rejected
            if gave_up(m):
                failed = m.reason
    rejected: dict[str, int] = {}
    for r in reports.values():
        for reason, count in r.items():
            rejected[reason] = rejected.get(reason, 0) + count
    T = last + 1
    return RunData(
        path=path, meta=meta, scenario=scenario, t=np.arange(T) * scenario.dt, x=x[:T],
        speed=speed[:T], gap=gap[:T], plan_t=np.arange(min(T, steps)) * scenario.dt,
        u=u[:T], psi=psi[:T], beta=beta[:T], status=status[:T], solve_ms=solve[:T],
        certificate=cert[:T], kkt_residual=kkt[:T],
        late=late, end=end, tick_error_ms=np.array(tick_err), latency_ms=np.array(latency),
        net=net_events(msgs), rejected=rejected, failed="" if end is not None else failed,
    )
