"""The real-time clock policy on Zenoh: wall time on the run's clock (SPEC §5).

The plant ticks every period of run time on a monotonic clock: its driver hands it the
commands that arrived within the period (each in force from its arrival, the network
model's delay included), it integrates, and its tick says how late it woke. A follower
(an agent) runs its driver's events when their time comes. One that has heard no state
for `faults.plant_silence_periods` periods is cut off (the bus or the plant is gone): it
waits for the states to come back (a Zenoh client reconnects by itself) and goes on with
them, until the run ends, the coordinator gives the run up, or `faults.bus_lost_s` passes
(then it gives up: NodeTimeout, exit status 1).

A node without a clock of its own (the coordinator, the recorder) is `serve`d: each
message is its own at its receipt, in the order it came.
"""

from __future__ import annotations

from ..engine.clock import RunClock
from ..engine.driver import NodeDriver
from ..engine.events import EventQueue
from ..wire.messages import PlantState, RunEnd, Tick
from ...scenarios.instants import step_instant
from ...scenarios.schema import Scenario
from .runtime import NodeRuntime, NodeTimeout


def served(node) -> NodeDriver:
    """The driver of a node that is served: no network model at its end, and nothing sent
    through it (it asks for no step)."""
    return NodeDriver(node, EventQueue(), send=None, log_net=None)


def hand_to(driver: NodeDriver):
    """A sink that gives the node each message at its receipt, whole (the recorder logs the
    bytes that crossed the bus), and runs what it asks for at once."""
    def every(t: float) -> bool:
        return True

    def take(inc) -> None:
        driver.deliver(inc.topic, inc, inc.wall)
        driver.run(every)
    return take


def serve(driver: NodeDriver, rt: NodeRuntime, done, idle=None, poll: float = 0.2) -> None:
    """Every message the gate admits to the node (`hand_to`), until `done()`; `idle()` runs
    before each wait for the next (the node's timers and watches: at least every `poll`
    seconds)."""
    take = hand_to(driver)
    while not done():
        if idle is not None:
            idle()
        inc = rt.get(timeout=poll)
        if inc is not None:
            take(inc)


def follow(driver: NodeDriver, rt: NodeRuntime, rc: RunClock, sc: Scenario, takes: set[str]) -> None:
    """Events when their time comes, until run/end (or the coordinator's last word)."""
    driver.send_time = rc.now
    name, f = driver.node.name, sc.faults
    silence = f.plant_silence_periods * sc.dt
    last_state = None  # the silence counts from the first state (the plant may start late)
    cut_off = False
    while True:
        now = rc.now()
        driver.run(lambda t: t <= now)
        # judged only with nothing waiting to be read: a node that was off the CPU for a
        # while has states queued, and it is not cut off
        if last_state is not None and now - last_state > silence and not rt.waiting():
            if not cut_off:
                cut_off = True
                print(f"{name}: no state for {f.plant_silence_periods} periods ({silence:.1f} s) at t={now:.1f} s: "
                      f"cut off; waiting for the bus (faults.bus_lost_s = {f.bus_lost_s:g} s)", flush=True)
            if now - last_state > f.bus_lost_s:
                raise NodeTimeout(f"{name}: no state for {f.bus_lost_s:g} s (faults.bus_lost_s) at t={now:.1f} s: "
                                  "the bus or the plant is gone; giving up")
        nxt = driver.next_time()
        wait = (nxt - rc.now()) if nxt is not None else 0.2
        inc = rt.get(timeout=max(0.0, min(wait, 0.2, silence)))
        if inc is None:
            continue
        if isinstance(inc.msg, RunEnd) or rt.heed(inc.msg):
            return
        if isinstance(inc.msg, PlantState):
            if cut_off:
                cut_off = False
                print(f"{name}: states again at t={rc.now():.1f} s, after {rc.now() - last_state:.1f} s: "
                      "back in the run", flush=True)
            last_state = inc.wall if last_state is None else max(last_state, inc.wall)
        if inc.topic in takes:
            driver.deliver(inc.topic, inc.msg, inc.wall)


def lead(driver: NodeDriver, rt: NodeRuntime, rc: RunClock, sc: Scenario, takes: set[str]) -> None:
    """The plant's ticks, until it is done."""
    plant = driver.node

    def take(inc) -> None:
        if inc is not None and inc.topic in takes:
            driver.deliver(inc.topic, inc.msg, inc.wall)

    rc.sleep_until(0.0)
    for topic, msg in plant.start():
        rt.bus.publish(topic, msg)
    k = 0
    while not plant.done:
        target = step_instant(k + 1, sc.dt)
        while (left := target - rc.now()) > 0:
            take(rt.get(timeout=left))
        for inc in rt.drain():  # whatever came in the last instant
            take(inc)
        late_s = max(0.0, rc.now() - target)
        driver.run_before(target)  # the period's commands
        for topic, msg in plant.end_period():
            if isinstance(msg, Tick):
                msg = msg.model_copy(update={"tick_error_ms": late_s * 1e3})
            rt.bus.publish(topic, msg)
        k += 1
