"""`coopcruise node coordinator`: the run protocol, a node of its own.

The coordinator is the one node that knows the scenario before the run. The local
launcher runs it in its own process (with its children watched while it waits); in
containers it is a service like the others. It

1. waits until every node of the run hears every other one (the hello mesh),
2. sends `run/meta` with the scenario in full, and repeats it, with the start in its
   hellos, until every node acknowledges it (a node acknowledges once it has subscribed to
   what that scenario needs: every other node runs the scenario it receives here, so none
   needs a scenario file and none can run a different one),
3. waits for `run/end` (the plant's last word), says its bye, and
   While the run goes, it serves what a restarted node needs to rejoin (bus.zenoh.catchup).
4. as a node of its own, waits for the recorder's bye (the log is complete) and says its
   last word, a bye saying `closed` (or `failed: ...`), which ends the router and the
   nodes that linger for it in containers.

The plant starts its clock only once every node has acknowledged the start.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

from .wire import topics
from .zenoh import presence, realtime
from .zenoh.catchup import CatchUp
from .engine.clock import RunClock, stopwatch, unix_now
from .wire.messages import Bye, Hello, RunEnd, Tick
from .zenoh.runtime import CLOSED, NodeRuntime, NodeTimeout
from .zenoh.bus import ZenohBus, ZenohEndpoints, open_session
from ..scenarios.schema import Scenario
from .run import node_names, run_meta

NAME = topics.COORDINATOR
START_ACK_S = 3.0  # every node acknowledges the start within this, or the start failed
START_MARGIN_S = 0.5  # realtime: the run's clock starts this long after run/meta (the default platoon's run) ...
START_MARGIN_PER_NODE_S = 0.1  # ... and this much later per node beyond its seven
MESH_S = 15.0  # every node hears every other within this (containers start in any order)


def start_margin_s(n_nodes: int) -> float:
    """How long after run/meta a real-time run's clock starts: every node must have
    subscribed, declared its publishers and heard every other one's acknowledgement by
    then, or the plant's first ticks are late, and that takes longer the more nodes there
    are (docs/benchmarks.md)."""
    return START_MARGIN_S + START_MARGIN_PER_NODE_S * max(0, n_nodes - 7)


class RunFailed(RuntimeError):
    """The run could not start or complete; the message is one line."""

    logs: Path | None = None  # where the launcher kept the nodes' output, for whoever looks into it


class StartFailed(RunFailed):
    """The nodes did not all come up and acknowledge the start (a launcher may retry)."""


@dataclass
class RunOutcome:
    end: RunEnd
    startup_s: float  # until run/meta (every node up, the mesh verified)
    run_s: float  # run/meta until run/end
    pids: dict[str, int] = field(default_factory=dict)
    # the catch-up store, serving run/meta until the log is closed (`close`): a recorder
    # restarted after run/end must still find that its run is going
    serving: CatchUp | None = None


class CoordinatorNode:
    """The coordinator as a node of its driver (bus.engine.driver, served:
    bus.zenoh.realtime): it takes the nodes' hellos (the start's acknowledgements), the
    ticks (progress), run/end and the recorder's bye, and asks for no step; what it sends
    (run/meta, the start, its byes) follows from the protocol's timers in `coordinate` and
    `close`."""

    name = NAME

    def __init__(self, rt: NodeRuntime, progress=None, n_steps: int = 0):
        self.rt, self.progress, self.n_steps = rt, progress, n_steps
        self.end: RunEnd | None = None  # the plant's last word
        self.recorded = False  # the recorder's bye: the log is complete

    def on_message(self, topic: str, inc, arrival: float) -> None:
        msg = inc.msg
        if isinstance(msg, Hello):
            self.rt.start.note_hello(msg)
        elif isinstance(msg, Tick) and self.progress:
            self.progress(msg.header.step + 1, self.n_steps)
        elif isinstance(msg, RunEnd) and self.end is None:
            self.end = msg
            if self.progress:  # the steps done, whatever ticks are still on their way
                self.progress(msg.steps, self.n_steps, final=True)
        elif isinstance(msg, Bye) and msg.header.sender == topics.RECORDER:
            self.recorded = True


def coordinate(scenario: Scenario, run_id: str, clock: str, rt: NodeRuntime, rc: RunClock, names: list[str],
               timeout: float, watch=None, progress=None, interrupted=lambda: False, rejoin: bool = True) -> RunOutcome:
    """Run the protocol over `rt` (subscribed to run/end, the nodes' hellos and, to show
    progress, the ticks). `watch(error_class)` is called while waiting (the launcher
    checks its children there); `interrupted()` true raises KeyboardInterrupt. `rejoin`
    False: no node will be restarted, so the catch-up store keeps only run/meta."""
    t_start = stopwatch()
    watch = watch or (lambda error: None)
    _mesh(rt, rc, names, timeout, watch, interrupted)
    pids = {n: p for n, p in {**rt.start.pids, NAME: os.getpid()}.items() if n in names}
    t0 = unix_now() + start_margin_s(len(names)) if clock == "realtime" else 0.0
    if clock == "realtime":
        rc.set_origin(t0)  # its header times on the run's clock, like every node's
    meta = run_meta(scenario, run_id, "emulate", clock, names, pids, t0)
    rt.bus.publish(topics.meta(run_id), meta)
    # what a restarted node needs to rejoin the running run
    catch_up = CatchUp(rt.bus.session, run_id, meta.model_dump_json().encode(), rejoin=rejoin,
                       riders=clock == "lockstep")
    handed = False
    try:
        node = CoordinatorNode(rt, progress, scenario.n_steps)
        rt.start.announce(t0, rc.now())
        started = stopwatch()
        others = set(names) - {NAME}
        last = [started]
        limit = timeout + scenario.duration_s * (2 if clock == "realtime" else 50)

        def timers() -> None:  # the start's repeats, the waits' limits, the launcher's watch
            all_started = others <= rt.start.started_nodes()
            if not all_started and stopwatch() - last[0] > 0.1:  # run/meta and the start, again
                rt.bus.publish(topics.meta(run_id), meta)
                rt.start.announce(t0, rc.now())
                last[0] = stopwatch()
            if not all_started and stopwatch() - started > START_ACK_S:
                raise StartFailed(f"no start acknowledged by {sorted(others - rt.start.started_nodes())}")
            if interrupted():
                raise KeyboardInterrupt
            watch(RunFailed if all_started else StartFailed)
            if all_started and stopwatch() - started > limit:
                raise RunFailed(f"no run/end after {stopwatch() - started:.0f} s")

        realtime.serve(realtime.served(node), rt, lambda: node.end is not None, idle=timers)
        end = node.end
        ended = stopwatch()
        rt.bye(rc.now() if clock == "realtime" else end.header.t)
        handed = True
        return RunOutcome(end=end, startup_s=started - t_start, run_s=ended - started, pids=pids, serving=catch_up)
    except StartFailed:
        raise  # the launch is redone: nothing of it is logged
    except Exception as exn:  # a node died, a sweep's wall-time limit passed (not a Ctrl-C)
        # its last word, so that the log says the run failed rather than that it was stopped
        # (the recorder finishes the log on it); in lockstep, stamped at the run's last
        # instant, the newest its clock can reach
        rt.bye(rc.now() if clock == "realtime" else scenario.duration_s, reason=f"failed: {exn}")
        raise  # (`rt.gave_up()` says so: the launcher gives the recorder a moment to finish the log on it)
    finally:
        if not handed:
            catch_up.close()


SLOW_RECORDER_S = 1.0  # a recorder still finishing the log after this is slow (`close`'s `slow`)


def close(rt: NodeRuntime, rc: RunClock, timeout: float, watch=None, interrupted=lambda: False,
          serving: CatchUp | None = None, slow=None) -> bool:
    """After run/end: wait for the recorder's bye (the log is complete), then say the run is
    closed (or failed). The nodes wait for that word before they exit (NodeRuntime.linger):
    until then their publishers' caches are what a restarted recorder recovers the run
    from. True when the recorder finished. `watch()` is called while waiting (the launcher
    restarts a recorder that died there); `interrupted()` true raises KeyboardInterrupt, as
    in `coordinate` (a recorder that is slow to finish must not hold a Ctrl-C for
    `timeout`). `serving`: the run's catch-up store, closed with the run. `slow()` is called
    once if the recorder has not finished within SLOW_RECORDER_S (the launcher says so)."""
    t = stopwatch()
    node = CoordinatorNode(rt)

    def timers() -> None:
        nonlocal slow
        if slow is not None and stopwatch() - t > SLOW_RECORDER_S:
            slow()
            slow = None  # said once
        if interrupted():
            raise KeyboardInterrupt
        if watch is not None:
            watch()

    try:
        realtime.serve(realtime.served(node), rt, lambda: node.recorded or stopwatch() - t >= timeout, idle=timers)
    finally:
        if serving is not None:
            serving.close()
    recorded = node.recorded
    rt.bye(rc.now(), reason=CLOSED if recorded else "failed: the recorder did not finish the log")
    return recorded


def _mesh(rt: NodeRuntime, rc: RunClock, names: list[str], timeout: float, watch, interrupted) -> None:
    """Until every node says it hears every other one."""
    t0 = stopwatch()
    while True:
        try:
            rt.handshake(set(names), rc.now, timeout=1.0, until=lambda: rt.start.mesh_complete(set(names)))
            return
        except NodeTimeout:
            if interrupted():
                raise KeyboardInterrupt
            watch(StartFailed)
            if stopwatch() - t0 > min(timeout, MESH_S):
                heard = rt.start.heard() | {NAME}
                raise StartFailed(f"the nodes did not all hear each other (missing: {sorted(set(names) - heard)})")


def keys(run_id: str, progress: bool) -> list[str]:
    """What the coordinator listens to."""
    return [topics.end(run_id), topics.nodes(run_id)] + ([topics.tick(run_id)] if progress else [])


def main(scenario: Scenario, run_id: str, clock: str, endpoints: ZenohEndpoints, timeout: float = 60.0,
         log=print) -> int:
    """The coordinator as a node: 0 when the run completed and the recorder has the log,
    1 otherwise (with one line saying why)."""
    names = node_names(scenario.n_vehicles)
    with open_session(endpoints, NAME) as session:
        rc = RunClock()
        bus = ZenohBus(session, rc.now)
        for key in keys(run_id, True):
            bus.subscribe(key)
        rt = NodeRuntime(bus, run_id, NAME, os.getpid())
        here = presence.declare(session, run_id, NAME)  # the nodes watch it (a coordinator killed says no last word)
        log(f"coordinator: run {run_id}, {scenario.name}, {scenario.n_vehicles} vehicles, {clock}; "
            f"waiting for {', '.join(n for n in names if n != NAME)}")
        shown = [0]

        def progress(k: int, n: int, final: bool = False) -> None:  # a line every tenth of the run
            if 10 * k >= (shown[0] + 1) * n and not final:
                shown[0] = 10 * k // n
                log(f"coordinator: step {k}/{n} ({100 * k // n}%, t = {k * scenario.dt:.1f} s)")

        try:
            out = coordinate(scenario, run_id, clock, rt, rc, names, timeout, progress=progress)
        except RunFailed as exn:
            log(f"coordinator: {exn}")
            if not rt.gave_up():  # (a run that went: `coordinate` said it)
                rt.bye(rc.now(), reason=f"failed: {exn}")  # the waiting nodes give up
            return 1
        log(f"coordinator: run/end: {out.end.reason} after {out.end.steps} steps "
            f"({out.run_s:.1f} s); waiting for the recorder")
        recorded = close(rt, rc, timeout, serving=out.serving)
        here.undeclare()
        bus.close()
    if not recorded:
        log("coordinator: the recorder did not say it has the whole log")
        return 1
    log(f"coordinator: log complete; {out.end.reason}")
    return 0 if out.end.reason == "completed" else 1


def abort(run_id: str, endpoints: ZenohEndpoints, reason: str, repeat_s: float = 4.0) -> None:
    """Tell the nodes waiting for this run that it will not start (a coordinator whose
    scenario is bad): its bye, `reason` starting with "failed", repeated for `repeat_s`
    so that nodes still connecting hear it too."""
    from .engine.clock import sleep

    with open_session(endpoints, NAME) as session:
        rc = RunClock()
        rt = NodeRuntime(ZenohBus(session, rc.now), run_id, NAME, os.getpid())
        t = stopwatch()
        while stopwatch() - t < repeat_s:
            rt.bye(rc.now(), reason=reason)
            sleep(0.1)
