"""Every message that crosses the bus (SPEC §6), as frozen pydantic models.

Each is recorded as JSON with a JSON-schema channel generated from its model, under the
topic named in `bus.wire.topics`. Who publishes / who reads:

| model       | topic                    | from              | read by                          |
| ----------- | ------------------------ | ----------------- | -------------------------------- |
| RunMeta     | run/meta                 | coordinator, first| every node (the scenario), replay |
| PlantState  | plant/<i>/state          | plant, each tick  | agent i (all agents: centralized)|
| Command     | vehicle/<i>/command      | agent i           | plant                            |
| Plan        | vehicle/<i>/plan         | agent i           | agents that read i (v2v)         |
| Tick        | plant/tick               | plant, each tick  | metrics (deadline misses)        |
| NetEvent    | net/<node>/events        | each receiver     | metrics, replay (what the network did) |
| RunEnd      | run/end                  | plant, last       | coordinator, metrics             |
| Hello       | node/<name>/hello        | every Zenoh node  | every Zenoh node (start handshake) |
| ClockGo     | clock/go                 | plant (lockstep)  | agents: window k may run         |
| ClockDone   | clock/done/<name>        | agent (lockstep)  | plant: the agent finished window k |
| Bye         | node/<name>/bye          | every Zenoh node  | recorder, coordinator, router    |
| Diagnostics | node/<name>/diagnostics  | a node that dropped messages | recorder (the log), metrics |

The lockstep barriers mostly ride on other messages as the Zenoh put's attachment (not
logged, not part of the payload): `clock/go` for window k on every state of step k,
`clock/done` on an agent's last command of the window. They are messages of their own
(and logged) only where there is nothing to ride on: the final go, the done of an agent
that sent no command.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_serializer


class _Msg(BaseModel):
    # a number that is not finite (NaN, Infinity, 1e400) fails validation where a float is
    # typed: no message carries one, and a receiver never walks a message to find one
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)


class Header(_Msg):
    run_id: str
    sender: str = Field(description="node name: coordinator, plant, agent/<i>, recorder, network")
    seq: int = Field(description="per-sender, per-topic sequence number, from 0")
    step: int = Field(description="control step k the message belongs to")
    t: float = Field(description="send time, virtual or wall seconds since the run start")


class MsgRef(_Msg):
    """Names one message a decision was computed from."""

    topic: str
    sender: str
    seq: int


LOG_SCHEMA = 3
"""Version of these message schemas, in every run/meta. A reader refuses a log of a version
it does not know (one line) rather than misread it; raise it when a change breaks old
readers. 2: a run can end `collided` (RunEnd), a tick names the vehicles that collided in it
(`Tick.collided`), and run/meta says which revision of the engines made the run. 3: a run
can end `uncontrolled` (a vehicle on the plant's fallback for longer than
faults.uncontrolled_s), and a tick names those vehicles (`Tick.uncontrolled`)."""
READ_SCHEMAS = (1, 2, 3)  # the versions this code reads: a log of one is one of the next without what it added


class RunMeta(_Msg):
    header: Header
    schema_version: int = Field(LOG_SCHEMA, description="version of the message schemas (LOG_SCHEMA)")
    scenario: dict = Field(description="the fully resolved scenario")
    seed: int
    engine: Literal["simulate", "emulate"]
    clock: Literal["virtual", "realtime", "lockstep"]
    version: str
    nodes: list[str] = Field(default_factory=list, description="node names taking part")
    pids: dict[str, int] = Field(default_factory=dict, description="process id of each node")
    t0_unix: float = Field(0.0, description="wall-clock origin of header times (Unix s); 0 in virtual time")
    replay_of: str | None = Field(None, description="a replayed run (replay --bus): the run id of the original")
    plugin: dict | None = Field(None, description="a controller plug-in: its kind, class, file, the file's sha256 "
                                "and its distribution's version (scenarios.plugins.origin)")
    engine_revision: int | None = Field(None, description="the revision of the engines that made the run "
                                        "(bus.run.ENGINE_REVISION); null in a log of schema 1")


class PlantState(_Msg):
    header: Header
    vehicle: int
    x: tuple[float, float] = Field(description="[s, v] deviation from the cruise slot")
    u_applied: float = Field(description="input in force at the end of the last period")
    speed: float = Field(description="absolute speed (m/s)")
    gap: float | None = Field(description="distance to the vehicle ahead (m); null for vehicle 0")
    fallback: Literal["hold", "coast", "brake"] | None = Field(
        None, description="the plant's fallback input was in force over the last period: the vehicle's "
        "commands had stopped (faults.fallback)")


class Command(_Msg):
    header: Header
    vehicle: int
    u: float


class Plan(_Msg):
    header: Header
    vehicle: int
    x_measured: tuple[float, float]
    plan_u: list[float] = Field(description="inputs u(k) .. u(k+Np-1)")
    plan_x: list[tuple[float, float]] = Field(description="states x(k+1) .. x(k+Np)")
    beta: float | None = Field(description="disagreement point after this step's update")
    psi: float = Field(description="realised local cost psi_i(u(k))")
    status: Literal["agreed", "disagreement", "fallback", "baseline"]
    certificate: Literal["optimal", "infeasible", "none"] = Field(
        "none", description="what shows the decision is right: optimal (KKT residual below 1e-9), "
        "infeasible (the bargain's domain is empty; detail says why), none (fallback, or a control law with no solve)")
    kkt_residual: float | None = Field(None, description="relative KKT residual of the applied solution")
    detail: str = Field("", description="the infeasibility certificate, or why the step fell back")
    solve_ms: float
    used: list[MsgRef]
    controller: str
    cost_scale: float | None = Field(None, description="the run's cost scale (the feasibility tolerance's unit), "
                                     "fixed at the agent's first step; null for controllers without a bargain")
    betas: list[float] | None = Field(None, description="centralized-bargaining: every vehicle's beta after this step")
    left_out: list[int] = Field(default_factory=list, description="bargaining: partners left out of this step's "
                                "bargain, their plan older than controller.max_plan_age_steps (a dead controller)")


class Tick(_Msg):
    header: Header
    late: list[int] = Field(description="vehicles whose command for this period had not arrived")
    tick_error_ms: float = Field(0.0, description="wall-clock lateness of the tick (realtime)")
    lost: list[int] = Field(default_factory=list, description="lockstep: vehicles whose controller was declared "
                            "dead in this window (its window not done within faults.lockstep_dead_s)")
    collided: list[int] = Field(default_factory=list, description="followers whose gap to the vehicle ahead "
                                "reached faults.collision_gap_m or less in this period, for the first time")
    uncontrolled: list[int] = Field(default_factory=list, description="vehicles whose fallback has now lasted "
                                    "longer than faults.uncontrolled_s (each once, until its controller is back)")

    @model_serializer(mode="wrap")
    def _dump(self, handler):
        data = handler(self)
        for name in ("collided", "uncontrolled"):  # a tick without them reads as it did in schema 1
            if not data.get(name):
                data.pop(name, None)
        return data


class NetEvent(_Msg):
    header: Header
    topic: str
    msg_sender: str
    msg_seq: int
    receiver: str
    link: Literal["sensor", "actuation", "v2v"]
    delay_ms: float | None = Field(description="the network model's delay: the message counts as arrived at its "
                                   "send time plus this (null: dropped)")
    dropped: bool
    late_ms: float = Field(0.0, description="real time: how much later than send time + delay it reached the "
                           "receiver (the bus was slower than the model); it then counts from its receipt")


class RunEnd(_Msg):
    header: Header
    reason: Literal["completed", "diverged", "collided", "uncontrolled", "interrupted", "failed"]
    steps: int
    detail: str = ""
    lost: list[int] = Field(default_factory=list, description="vehicles whose controller the run went on without")




class Hello(_Msg):
    """Start handshake: sent until every node has heard every other one."""

    header: Header
    heard: list[str] = Field(description="nodes this one has heard from so far")
    pid: int
    started: bool = Field(False, description="this node has the coordinator's start and is ready (its acknowledgement)")
    start_t0: float | None = Field(None, description="coordinator only: the run starts, header times count from this Unix time")


class ClockGo(_Msg):
    """Lockstep barrier: window `header.step` may run once the listed messages are in."""

    header: Header
    expect: dict[str, int] = Field(description="topic -> last seq published before this window")
    final: bool = False


class ClockDone(_Msg):
    """A follower's window is done (lockstep); with nothing in `sent`, a restarted agent
    says it is back at the barrier (bus.zenoh.lockstep)."""

    header: Header
    sent: dict[str, int] = Field(description="topic -> last seq this node has published")


class Bye(_Msg):
    """A node's last word: everything it published, so the recorder knows when it has all.
    The recorder's own (reason `log complete`) says the log is whole; the coordinator's
    last (`closed`, or `failed: ...`) ends the router and the nodes that linger for it."""

    header: Header
    sent: dict[str, int]
    reason: str = "done"
    rejected: dict[str, int] = Field(default_factory=dict, description="messages this node dropped on receipt, "
                                     "by reason (sender does not own the topic, another run)")


DENIED_BY_ZENOH = "denied by Zenoh:"  # how the reasons begin of what Zenoh's access rules denied (bus.zenoh.denials)
# why an agent kept a message out of every decision (the network model reordered it, or it
# came late): counted with the drops, but not bad traffic (tools.metrics)
STALE_PLAN = "stale plan (a newer one came first)"
STALE_STATE = "stale state (a newer one came first)"


class Diagnostics(_Msg):
    """What a node dropped on receipt so far, by reason (not JSON, does not match its
    schema, a number that is not finite, another run, sender does not own the topic,
    vehicle does not match the topic, old sequence number, unknown topic); sent when it
    changes, at most once a second, and before the node's bye."""

    header: Header
    rejected: dict[str, int]

