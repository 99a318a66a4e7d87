"""A recorded run as arrays: everything metrics and plots need, computed from a run's
messages alone (no file, no MCAP: `runlog` reads the file)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..scenarios.instants import step_instant
from ..bus.wire.messages import Bye, Diagnostics, NetEvent, Plan, PlantState, RunEnd, RunMeta, Tick
from ..bus.wire.topics import gave_up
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
    return _net_columns([_event_row(lm.msg) for lm in msgs if isinstance(lm.msg, NetEvent)])


def _event_row(e: NetEvent) -> tuple:
    return (e.header.step, e.header.t, e.topic, e.msg_sender, e.msg_seq, e.receiver, e.link,
            np.nan if e.delay_ms is None else e.delay_ms, e.dropped, e.late_ms)


def _net_columns(rows: list[tuple]) -> NetEvents:
    cols = list(zip(*rows)) if rows else [()] * 10
    types = (np.int64, float, object, object, np.int64, object, object, float, bool, float)
    return NetEvents(*(np.array(c, dtype=d) for c, d in zip(cols, types)))


@dataclass(frozen=True)
class RunData:
    path: str
    meta: RunMeta
    scenario: Scenario
    t: np.ndarray  # (T,) state times (s)
    x: np.ndarray  # (T, N, 2) plant states
    speed: np.ndarray  # (T, N)
    gap: np.ndarray  # (T, N), nan for vehicle 0
    on_fallback: np.ndarray  # (T, N) bool: the plant applied its fallback over the period before this state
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
    first_fallback: str = ""  # the earliest fallback step: "step k, vehicle i: why" ("" if none)

    @property
    def kind(self) -> str:
        return self.scenario.controller.kind

    @property
    def label(self) -> str:
        return f"{self.scenario.name} / {self.kind}"


def run_data(path: str, msgs: list, meta: RunMeta, scenario: Scenario) -> RunData:
    """The arrays of a run from its logged messages (in log order), `path` naming it."""
    run = RunBuilder(meta, scenario)
    for lm in msgs:
        run.add(lm.topic, lm.log_time_ns, lm.msg, lm.publish_time_ns)
    return run.run(path)


class RunBuilder:
    """A run's arrays built as its messages are logged (`add`: what a LoggedMessage holds),
    in any order: what a message says lands where its step says, and what is a sequence
    (the ticks, the receipts, the network events, the last reports) is put in log order at
    the end (ties in the order added, as a log's reader has them)."""

    def __init__(self, meta: RunMeta, scenario: Scenario):
        n, steps = scenario.n_vehicles, scenario.n_steps
        self.meta, self.scenario = meta, scenario
        self.x = np.full((steps + 1, n, 2), np.nan)
        self.speed = np.full((steps + 1, n), np.nan)
        self.gap = np.full((steps + 1, n), np.nan)
        self.on_fallback = np.zeros((steps + 1, n), dtype=bool)
        self.u = np.full((steps, n), np.nan)
        self.psi, self.beta, self.solve = (np.full((steps, n), np.nan) for _ in range(3))
        self.status = np.full((steps, n), "", dtype=object)
        self.cert = np.full((steps, n), "", dtype=object)
        self.kkt = np.full((steps, n), np.nan)
        self.late, self.last, self.added = 0, 0, 0
        self.realtime = meta.clock == "realtime"
        # (log time, order added, value): put in log order by `run`
        self.ticks: list[tuple] = []
        self.latency: list[tuple] = []
        self.events: list[tuple] = []
        self.reports: dict[str, tuple] = {}  # sender -> (its first report's place, its last one's, what that says it dropped)
        self.end: tuple | None = None
        self.failed: tuple | None = None
        self.fell_back: tuple | None = None  # (step, vehicle, detail) of the earliest fallback

    def add(self, topic: str, log_time_ns: int, m, publish_time_ns: int) -> None:
        at = (log_time_ns, self.added)
        self.added += 1
        kind = type(m)
        if self.realtime and (kind is PlantState or kind is Plan or topic.endswith("/command")):
            self.latency.append((*at, (log_time_ns - publish_time_ns) / 1e6))
        if kind is NetEvent:
            self.events.append((*at, _event_row(m)))
        elif kind is PlantState:
            k = m.header.step
            self.x[k, m.vehicle] = m.x
            self.speed[k, m.vehicle] = m.speed
            self.gap[k, m.vehicle] = np.nan if m.gap is None else m.gap
            self.on_fallback[k, m.vehicle] = m.fallback is not None
            self.last = max(self.last, k)
        elif kind is Plan:
            k, i = m.header.step, m.vehicle
            self.u[k, i] = m.plan_u[0]
            self.psi[k, i] = m.psi
            self.beta[k, i] = np.nan if m.beta is None else m.beta
            self.status[k, i] = m.status
            self.cert[k, i] = m.certificate
            self.kkt[k, i] = np.nan if m.kkt_residual is None else m.kkt_residual
            self.solve[k, i] = m.solve_ms
            if m.status == "fallback" and (self.fell_back is None or (k, i) < self.fell_back[:2]):
                self.fell_back = (k, i, m.detail)
        elif kind is Tick:
            self.late += len(m.late)
            self.ticks.append((*at, m.tick_error_ms))
        elif kind is RunEnd:
            if self.end is None or at > self.end[:2]:
                self.end = (*at, m)
        elif kind is Diagnostics or kind is Bye:
            first, last, said = self.reports.get(m.header.sender, (at, at, m.rejected))
            self.reports[m.header.sender] = (min(first, at), *((at, m.rejected) if at >= last else (last, said)))
            if gave_up(m) and (self.failed is None or at > self.failed[:2]):
                self.failed = (*at, m.reason)

    def run(self, path: str) -> RunData:
        """The run as its log at `path` reads."""
        def in_order(rows: list[tuple]) -> list:
            return [r[2] for r in sorted(rows, key=lambda r: r[:2])]

        rejected: dict[str, int] = {}
        for _, _, r in sorted(self.reports.values(), key=lambda r: r[0]):  # the senders as the log first has them
            for reason, count in r.items():
                rejected[reason] = rejected.get(reason, 0) + count
        end = None if self.end is None else self.end[2]
        failed = "" if end is not None or self.failed is None else self.failed[2]
        sc, steps, T = self.scenario, self.scenario.n_steps, self.last + 1
        t = np.array([step_instant(k, sc.dt) for k in range(T)])  # the states' own times
        return RunData(
            path=path, meta=self.meta, scenario=sc, t=t, x=self.x[:T],
            speed=self.speed[:T], gap=self.gap[:T], on_fallback=self.on_fallback[:T], plan_t=t[: min(T, steps)],
            u=self.u[:T], psi=self.psi[:T], beta=self.beta[:T], status=self.status[:T], solve_ms=self.solve[:T],
            certificate=self.cert[:T], kkt_residual=self.kkt[:T],
            late=self.late, end=end, tick_error_ms=np.array(in_order(self.ticks)),
            latency_ms=np.array(in_order(self.latency)), net=_net_columns(in_order(self.events)),
            rejected=rejected, failed=failed,
            first_fallback="" if self.fell_back is None else "step {}, vehicle {}: {}".format(*self.fell_back),
        )
