"""The one event order (bus.engine.events) and the in-memory transport that drives simulate:
(time, priority, insertion), deliveries before the timer before the steps."""

import pytest
from hypothesis import given, strategies as st

from coopcruise.bus.engine.clock import RunClock
from coopcruise.bus.engine.events import PRIORITY_COMPUTE, PRIORITY_TIMER, EventQueue, delivery_priority
from coopcruise.scenarios.instants import instant, step_instant
from coopcruise.bus.engine.delivery import Receiver
from coopcruise.bus.engine.driver import NodeDriver
from coopcruise.bus.engine.memory import MemoryBus, VirtualClock
from coopcruise.bus.wire.messages import Header, PlantState, Tick
from coopcruise.bus.engine.network import NetworkModel
from coopcruise.bus.engine.transport import Clock, Transport
from coopcruise.scenarios.load import load_scenario

events = st.lists(st.tuples(st.sampled_from([0.0, 0.1, 0.2, 0.30000000000000004]), st.integers(0, 4)), max_size=60)


@given(events)
def test_events_come_out_by_time_then_priority_then_insertion(evs):
    q = EventQueue()
    for n, (t, prio) in enumerate(evs):
        q.push(t, prio, n)
    got = [item for _t, item in q.pop_until(lambda t: True)]
    assert got == [n for n, _ in sorted(enumerate(evs), key=lambda ne: (ne[1][0], ne[1][1], ne[0]))]


@given(events, st.sampled_from([0.0, 0.1, 0.2]))
def test_pop_until_stops_at_the_first_later_event_and_keeps_the_rest(evs, horizon):
    q = EventQueue()
    for n, (t, prio) in enumerate(evs):
        q.push(t, prio, n)
    first = [t for t, _ in q.pop_until(lambda t: t <= horizon)]
    assert all(t <= horizon for t in first) and len(first) == sum(t <= horizon for t, _ in evs)
    assert q.next_time() is None or q.next_time() > horizon
    assert len(q) == len(evs) - len(first)


def test_an_event_pushed_while_popping_takes_its_place():
    q = EventQueue()
    q.push(1.0, PRIORITY_COMPUTE, "step")
    q.push(1.0, delivery_priority("x/plan"), "plan")
    out = []
    for t, item in q.pop_until(lambda t: t <= 1.0):
        out.append(item)
        if item == "plan":
            q.push(1.0, PRIORITY_TIMER, "timer")  # before the step of the same instant
    assert out == ["plan", "timer", "step"]


class _Heard:
    """A node that keeps what it is handed, and when, and asks for no step."""

    def __init__(self, clock, got):
        self.clock, self.got = clock, got

    def on_message(self, topic, msg, arrival):
        self.got.append((topic.rsplit("/", 1)[1], arrival, self.clock.now()))


def test_the_memory_bus_delivers_at_arrival_in_the_event_order():
    """A state behind a 40 ms sensor link and a tick (never networked) sent after it: each
    reaches its subscriber's driver at its arrival in virtual time, the tick first; the
    recorder sees both messages and the state's network event."""
    sc = load_scenario("paper-emu-nonsymmetric", ["network.sensor.delay_ms=40"])
    clock = VirtualClock()
    logged = []
    record = lambda t, m: logged.append(t.split("/", 2)[2])  # noqa: E731
    bus = MemoryBus(clock, record)
    assert isinstance(bus, Transport) and isinstance(clock, Clock) and isinstance(RunClock(), Clock)
    network = NetworkModel(sc.network, sc.seed)
    got = []
    one, two = _Heard(clock, got), _Heard(clock, got)
    bus.subscribe("coopcruise/r/plant/1/state", NodeDriver(one, clock.queue, bus.publish, record,
                                                          Receiver("r", "agent/1", network)))
    bus.subscribe("coopcruise/r/plant/tick", NodeDriver(two, clock.queue, bus.publish, record,
                                                       Receiver("r", "agent/2", network)))
    h = Header(run_id="r", sender="plant", seq=0, step=0, t=0.0)
    bus.publish("coopcruise/r/plant/1/state", PlantState(header=h, vehicle=1, x=(0.0, 0.0), u_applied=0.0,
                                                        speed=25.0, gap=20.0))
    bus.publish("coopcruise/r/plant/tick", Tick(header=h, late=[]))
    clock.run(until=lambda: False)
    assert got == [("tick", 0.0, 0.0), ("state", 0.04, 0.04)]
    assert logged == ["plant/1/state", "net/agent/1/events", "plant/tick"]


@pytest.mark.parametrize("dt", [0.1, 0.05, 0.02, 0.25])
def test_two_ways_to_one_instant_give_one_float(dt):
    assert 12 * 0.1 + 0.1 != 13 * 0.1  # why instants are rounded at all
    period_ms = round(dt * 1e3, 6)  # a link's delay_ms of one period
    for k in range(1, 36_000):
        for n in (1, 2, 3):
            delay_s = n * period_ms / 1e3  # as the network model makes it seconds
            assert instant(step_instant(k, dt) + delay_s) == step_instant(k + n, dt)  # a delay of n periods
        trigger = instant(step_instant(k, dt) + 0.013)  # a state's arrival after a sensor delay
        sent = instant(step_instant(k - 1, dt) + 0.013)  # a plan of the step before, sent on its arrival
        assert instant(sent + period_ms / 1e3) == trigger
        assert abs(instant(step_instant(k, dt) + 0.0123456) - (k * dt + 0.0123456)) <= 5e-10
