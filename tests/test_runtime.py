"""The node runtime on a real Zenoh bus (two sessions in this process, loopback)."""

import math
import time

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
import zenoh

from coopcruise.bus import topics
from coopcruise.bus.clock import RunClock
from coopcruise.bus.messages import ClockGo, Header, PlantState
from coopcruise.bus.runtime import NOT_FINITE, NodeRuntime
from coopcruise.bus.zenoh_bus import Received, ZenohBus, ZenohEndpoints, free_ports, zenoh_config
from coopcruise.scenarios.load import load_scenario
from coopcruise.bus.coordinator import run_meta

RUN = "rt0001"


@pytest.fixture
def two_sessions():
    port = free_ports(1)[0]
    a = zenoh.open(zenoh_config(ZenohEndpoints(listen=(f"tcp/127.0.0.1:{port}",), gossip=False)))
    b = zenoh.open(zenoh_config(ZenohEndpoints(connect=(f"tcp/127.0.0.1:{port}",), gossip=False)))
    yield a, b
    b.close()
    a.close()


def test_messages_before_the_start_are_kept_and_the_start_still_seen(two_sessions):
    """States that arrive before run/meta are set aside by the handshake and handed out
    after it; they must not keep the node from reading the start."""
    a, b = two_sessions
    rc = RunClock()
    bus = ZenohBus(a, rc.now)
    for key in (topics.state(RUN, 0), topics.state(RUN, 1), topics.meta(RUN), f"{topics.root(RUN)}/node/**"):
        bus.subscribe(key)
    rt = NodeRuntime(bus, RUN, "agent/0", None, 1)
    other = ZenohBus(b, rc.now)

    def state(i, seq):
        h = Header(run_id=RUN, sender="plant", seq=seq, step=0, t=0.0)
        return PlantState(header=h, vehicle=i, x=(0.0, 0.0), u_applied=0.0, speed=20.0, gap=None)

    # a subscription this new may miss a put (Zenoh 1.10 drops some for a few ms even
    # once the publisher sees it matched): send until both states are in the inbox
    wanted = {topics.state(RUN, 0), topics.state(RUN, 1)}
    seq = 0
    t0 = time.monotonic()
    while not wanted <= {r.topic for r in list(bus.inbox.queue)}:
        assert time.monotonic() - t0 < 5.0
        for i in (0, 1):
            other.publish(topics.state(RUN, i), state(i, seq))
        seq += 1
        time.sleep(0.02)
    sc = load_scenario("paper-emu-nonsymmetric")
    other.publish(topics.meta(RUN), run_meta(sc, RUN, "emulate", "lockstep", ["agent/0"]))
    rt.handshake({"agent/0"}, rc.now, timeout=3.0)
    assert rt.meta_seen
    kept = {inc.topic for inc in rt.drain()}
    assert wanted <= kept and topics.meta(RUN) in kept


def test_a_barrier_rides_on_a_message_and_is_not_part_of_its_payload(two_sessions):
    a, b = two_sessions
    rc = RunClock()
    bus = ZenohBus(a, rc.now)
    bus.subscribe(topics.state(RUN, 2))
    rt = NodeRuntime(bus, RUN, "agent/2", None, 1)
    other = ZenohBus(b, rc.now)
    go = ClockGo(header=Header(run_id=RUN, sender="plant", seq=7, step=7, t=0.7), expect={topics.state(RUN, 2): 7})
    st = PlantState(header=Header(run_id=RUN, sender="plant", seq=7, step=7, t=0.7), vehicle=2, x=(0.5, -0.25),
                    u_applied=1.0, speed=25.0, gap=20.0)
    got = None
    t0 = time.monotonic()
    while got is None:  # (a new subscription may miss the first puts)
        assert time.monotonic() - t0 < 5.0
        other.publish(topics.state(RUN, 2), st, barrier=go)
        got = rt.get(timeout=0.05)
    assert got.barrier == go
    assert got.msg == st and got.payload == st.model_dump_json().encode()


@pytest.fixture(scope="module")
def one_session():
    session = zenoh.open(zenoh_config(ZenohEndpoints(gossip=False)))
    yield session
    session.close()


@settings(max_examples=400, deadline=None)
@given(st.one_of(st.from_regex(r"\A-?(0|[1-9][0-9]{0,400})(\.[0-9]{1,20})?([eE][+-]?[0-9]{1,4})?\Z"),
                 st.sampled_from(["NaN", "Infinity", "-Infinity"])))
def test_a_number_that_is_not_finite_is_dropped_and_every_finite_one_taken(one_session, literal):
    """Any JSON number literal in a state: the receiver takes it exactly when it decodes to
    a finite float (Python's own reading is the witness), and otherwise drops the state
    as 'a number that is not finite'."""
    bus = ZenohBus(one_session, lambda: 0.0)
    rt = NodeRuntime(bus, RUN, "agent/1", None, 1)
    payload = ('{"header": {"run_id": "%s", "sender": "plant", "seq": 0, "step": 0, "t": 0.0}, "vehicle": 1, '
               '"x": [%s, 0.0], "u_applied": 0.0, "speed": 25.0, "gap": null}' % (RUN, literal)).encode()
    got = rt._decode(Received(topics.state(RUN, 1), payload, 0.0))
    if math.isfinite(float(literal)):
        assert got is not None and got.msg.x[0] == float(literal) and not rt.rejected
    else:
        assert got is None and rt.rejected == {NOT_FINITE: 1}
