"""The node runtime on a real Zenoh bus (two sessions in this process, loopback)."""

import time

import pytest
import zenoh

from coopcruise.bus import topics
from coopcruise.bus.clock import RunClock
from coopcruise.bus.messages import Header, PlantState
from coopcruise.bus.runtime import NodeRuntime
from coopcruise.bus.zenoh_bus import ZenohBus, ZenohEndpoints, free_ports, zenoh_config
from coopcruise.scenarios.load import load_scenario
from coopcruise.tools.simulate import run_meta

RUN = "rt0001"


@pytest.fixture
def two_sessions():
    port = free_ports(1)[0]
    a = zenoh.open(zenoh_config(ZenohEndpoints(listen=(f"tcp/127.0.0.1:{port}",), gossip=False)))
    b = zenoh.open(zenoh_config(ZenohEndpoints(connect=(f"tcp/127.0.0.1:{port}",), gossip=False)))
    yield a, b
    b.close()
    a.close()


def _until(cond, timeout=5.0):
    t0 = time.monotonic()
    while not cond():
        assert time.monotonic() - t0 < timeout
        time.sleep(0.01)


def test_messages_before_the_start_are_kept_and_the_start_still_seen(two_sessions):
    """A state that arrives before run/meta is set aside by the handshake and handed out
    after it, in order; it must not keep the node from reading the start."""
    a, b = two_sessions
    rc = RunClock()
    bus = ZenohBus(a, rc.now)
    for key in (topics.state(RUN, 0), topics.state(RUN, 1), topics.meta(RUN), f"{topics.root(RUN)}/node/**"):
        bus.subscribe(key)
    rt = NodeRuntime(bus, RUN, "agent/0", None, 1)
    other = ZenohBus(b, rc.now)
    _until(lambda: a.info.peers_zid() and b.info.peers_zid())
    time.sleep(0.2)  # both subscriptions known on the other side

    def state(i):
        h = Header(run_id=RUN, sender="plant", seq=0, step=0, t=0.0)
        return PlantState(header=h, vehicle=i, x=(0.0, 0.0), u_applied=0.0, speed=20.0, gap=None)

    other.publish(topics.state(RUN, 0), state(0))
    other.publish(topics.state(RUN, 1), state(1))
    _until(lambda: bus.inbox.qsize() >= 2)  # both states are in before the start is sent
    sc = load_scenario("paper-emu-nonsymmetric")
    other.publish(topics.meta(RUN), run_meta(sc, RUN, "emulate", "lockstep", ["agent/0"]))
    rt.handshake({"agent/0"}, rc.now, timeout=3.0)
    assert rt.meta_seen
    got = [rt.get(timeout=1.0) for _ in range(2)]
    assert [g.topic for g in got] == [topics.state(RUN, 0), topics.state(RUN, 1)]
