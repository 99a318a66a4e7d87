"""The lockstep clock policy on Zenoh: one barrier per period, in virtual time (SPEC §5).

The plant leads. Window k starts with its states of step k, `clock/go` for k riding on
each of them, listing every state and plan sent so far. A follower (an agent) that has
its go and every message it lists runs the window's events in its driver, in the one
order, then sends what they sent: its plans and the rest, then its last command with
`clock/done` riding on it (alone when it sent none), listing all it has sent. Once every
follower's done is in (or `faults.lockstep_dead_s` has passed: the dead are left out)
and the commands they list, the plant's driver hands it the period's commands and the
plant integrates the period. Each node's network events ride on its next put. The last
go, marked final, goes out alone.

An agent declared dead in window k may come back at window k+1: the plant waits
`faults.lockstep_dead_s` once more for a restarted agent (`emulate --restart`) to say it
is back, a done of its own that lists nothing sent (`_come_back`); its vehicle had no
command for the windows it missed. The window it comes back at depends on the virtual
time it died at alone, so two runs whose agent dies at the same window give the same log.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

from pydantic import BaseModel

from ..engine.driver import NodeDriver
from ..engine.trace import Trace
from ..wire import topics
from ..wire.messages import ClockDone, ClockGo, Header, Plan, PlantState, Tick
from ...scenarios.instants import step_instant, window
from ...scenarios.schema import Scenario
from ...settings import SettingsError, settings
from .runtime import NodeRuntime

EXIT_INJECTED = 70  # the status of a node that COOPCRUISE_EXIT_AT had exit


def exits(name: str) -> set[int]:
    """The windows at which COOPCRUISE_EXIT_AT has node `name` exit (fault injection)."""
    out: set[int] = set()
    for part in filter(None, (p.strip() for p in settings("exit_at").exit_at.split(","))):
        node, _, k = part.rpartition("@")
        if not node or not k.isdigit():
            raise SettingsError(f"COOPCRUISE_EXIT_AT: {part!r}: not NODE@WINDOW (e.g. agent/1@40)")
        if node == name:
            out.add(int(k))
    return out


@dataclass(frozen=True)
class Rejoin:
    """What a restarted follower needs before it says it is back: `since`, the step of its
    own last plan (what its partners sent before that, its predecessor had), and `expect`,
    the newest message on each topic it reads (topic -> seq, from the run's catch-up store)."""
    since: int
    expect: dict[str, int] = field(default_factory=dict)


def _take(driver: NodeDriver, takes: set[str]):
    """A sink that hands the node's own topics to its driver at their send time (virtual)."""
    def sink(inc) -> None:
        if inc.topic in takes:
            driver.deliver(inc.topic, inc.msg, inc.msg.header.t)
    return sink


class Riders:
    """A node's network events, held to ride on its next put instead of being a put each."""

    def __init__(self, bus):
        self.bus = bus
        self.held: list[tuple[str, BaseModel]] = []

    def add(self, topic: str, event: BaseModel) -> None:
        self.held.append((topic, event))

    def take(self) -> list[tuple[str, BaseModel]]:
        """What is held since the last call, to ride on the next put."""
        out, self.held = self.held, []
        return out

    def flush(self) -> None:
        """Publish what is held, each message alone (nothing left to ride on)."""
        for topic, msg in self.take():
            self.bus.publish(topic, msg)


def _policy(side, driver: NodeDriver, rt: NodeRuntime, sc: Scenario, takes: set[str], timeout: float) -> None:
    """Run one side of the barrier (`_follow`, `_lead`) with the node's network events held
    to ride on its puts, and where its windows go traced."""
    riders = Riders(rt.bus)
    driver.log_net = riders.add
    with Trace(driver.node.name) as trace:
        side(driver, rt, riders, sc, takes, timeout, trace)


def follow(driver: NodeDriver, rt: NodeRuntime, sc: Scenario, takes: set[str], timeout: float,
           rejoin: Rejoin | None = None) -> None:
    """Run windows until the final go; `takes`: the topics the node subscribed to (a
    restarted node's, with history: `rejoin`)."""
    def side(driver, rt, riders, sc, takes, timeout, trace):
        if rejoin is not None:
            _come_back(driver, rt, riders, sc, takes, timeout, rejoin)
        _follow(driver, rt, riders, sc, takes, timeout, trace)

    _policy(side, driver, rt, sc, takes, timeout)


def _come_back(driver: NodeDriver, rt: NodeRuntime, riders: Riders, sc: Scenario, takes: set[str], timeout: float,
               rejoin: Rejoin) -> None:
    """Take what the partners sent since this node's last plan (their publishers' caches),
    then say it is back: a done of the window after that plan, sending nothing."""
    sink = _take(driver, takes)

    def take(inc) -> None:
        if isinstance(inc.msg, Plan) and inc.msg.header.step < rejoin.since:
            return  # its predecessor had it
        sink(inc)

    rt.wait_for(rejoin.expect, timeout, take)
    k = rejoin.since + 1
    back = ClockDone(header=Header(run_id=rt.run_id, sender=driver.node.name, seq=k, step=k,
                                   t=step_instant(k, sc.dt)), sent={})
    rt.bus.publish(topics.done(rt.run_id, driver.node.name), back, riders=riders.take())


def _follow(driver: NodeDriver, rt: NodeRuntime, riders: Riders, sc: Scenario, takes: set[str], timeout: float,
            trace) -> None:
    out: list = []
    driver.send = lambda topic, msg: out.append((topic, msg))  # sent at the end of the window
    name, run_id, dt = driver.node.name, rt.run_id, sc.dt
    sink = _take(driver, takes)
    leave = exits(name)
    k_next = 0
    while True:
        got: list[ClockGo] = []

        def take(inc) -> None:
            if isinstance(inc.msg, ClockGo):
                got.append(inc.msg)
                return
            sink(inc)
            if isinstance(inc.barrier, ClockGo) and inc.barrier.header.step >= k_next:
                got.append(inc.barrier)

        rt.until(lambda: bool(got), timeout, take, lambda: f"for clock/go {k_next}")
        go = got[0]
        if not go.final and go.header.step in leave:  # as if killed: nothing of this window goes out
            print(f"{name}: exiting as window {go.header.step} begins (COOPCRUISE_EXIT_AT)", flush=True)
            os._exit(EXIT_INJECTED)
        rt.wait_for({t: s for t, s in go.expect.items() if t in takes}, timeout, sink)
        if go.final:
            riders.flush()
            return
        k = go.header.step
        k_next = k + 1
        trace.mark("go", k)
        out.clear()
        driver.run(lambda t: window(t, dt) <= k)
        trace.mark("stepped", k)
        sent = dict(rt.bus.sent)
        for topic, msg in out:
            sent[topic] = max(sent.get(topic, -1), msg.header.seq)
        done = ClockDone(header=Header(run_id=run_id, sender=name, seq=k, step=k, t=step_instant(k, dt)), sent=sent)
        last = max((n for n, (topic, _) in enumerate(out) if topic.endswith("/command")), default=None)
        # the done goes last: it lists this window's plans, and a node killed between the
        # done and a plan would leave the agents that wait for that plan stuck (the plant
        # would declare them dead with it). The bus keeps a node's puts in order.
        for n, (topic, msg) in enumerate(out):
            if n != last:
                rt.bus.publish(topic, msg)
        if last is None:
            rt.bus.publish(topics.done(run_id, name), done, riders=riders.take())
        else:
            rt.bus.publish(*out[last], barrier=done, riders=riders.take())
        trace.mark("sent", k)


def lead(driver: NodeDriver, rt: NodeRuntime, sc: Scenario, takes: set[str], timeout: float) -> None:
    """The plant's side: run the periods until the plant is done."""
    _policy(_lead, driver, rt, sc, takes, timeout)


def _lead(driver: NodeDriver, rt: NodeRuntime, riders: Riders, sc: Scenario, takes: set[str], timeout: float,
          trace) -> None:
    plant, run_id, name = driver.node, rt.run_id, topics.PLANT
    agents = [topics.agent(i) for i in range(sc.n_vehicles)]
    dead: set[str] = set()  # agents declared dead: the barrier goes on without them
    plan_topics = {topics.plan(run_id, i) for i in range(sc.n_vehicles)}
    sink = _take(driver, takes)
    said_back: dict[str, int] = {}  # restarted agents that said they are back: the step of their word

    def note(inc) -> ClockDone | None:
        """Hand `inc` on; the done it is or carries, a restarted agent's (it sends nothing) noted."""
        sink(inc)
        done = inc.msg if isinstance(inc.msg, ClockDone) else inc.barrier
        if not isinstance(done, ClockDone):
            return None
        if not done.sent:
            said_back[done.header.sender] = done.header.step
        return done

    def back(k: int) -> set[str]:
        """The agents back for window k: their word is of k or later (an older one was a
        restart that is in the barrier again)."""
        return {a for a, step in said_back.items() if step >= k}

    expect: dict[str, int] = {}
    out = plant.start()
    k = 0
    while True:
        expect.update({t: m.header.seq for t, m in out if isinstance(m, PlantState)})
        go = ClockGo(header=Header(run_id=run_id, sender=name, seq=k, step=k, t=step_instant(k, sc.dt)),
                     expect=dict(expect), final=plant.done)
        trace.mark("publish", k)
        for topic, msg in out:
            rt.bus.publish(topic, msg, barrier=go if isinstance(msg, PlantState) and not plant.done else None,
                           riders=riders.take() if isinstance(msg, Tick) else ())
        if plant.done:
            riders.flush()
            rt.bus.publish(topics.go(run_id), go)
            return
        reported: dict[str, int] = {}
        waiting = set(agents) - dead

        def take(inc, k=k) -> None:
            done = note(inc)
            if done is not None and done.sent and done.header.step == k:
                waiting.discard(done.header.sender)
                reported.update(done.sent)

        # an agent that has not finished its window within lockstep_dead_s is dead, and
        # so is one whose restart says it is back: go on without it
        rt.within(lambda: not waiting - back(k), sc.faults.lockstep_dead_s, take)
        lost = tuple(sorted(int(a.rsplit("/", 1)[1]) for a in waiting))
        if waiting:
            dead.update(waiting)
            print(f"plant: window {k}: no clock/done from {sorted(waiting)}"
                  + ("" if waiting <= back(k) else f" within {sc.faults.lockstep_dead_s:g} s") + ": going on without them",
                  flush=True)
        trace.mark("dones", k)
        rt.wait_for({t: s for t, s in reported.items() if t.endswith("/command")}, timeout, note)
        expect.update({t: s for t, s in reported.items() if t in plan_topics})
        driver.run_before(step_instant(k + 1, sc.dt))  # the period's commands
        out = plant.end_period(lost)
        k += 1
        if waiting and not plant.done:  # once more as long for them to come back (`_come_back`)
            rt.within(lambda: waiting <= back(k - 1), sc.faults.lockstep_dead_s, note)
            returned = waiting & back(k - 1)
            if returned:
                dead.difference_update(returned)
                plant.rejoin([int(a.rsplit("/", 1)[1]) for a in returned])
                print(f"plant: {sorted(returned)} back for window {k}", flush=True)
