"""The node runtime on a real Zenoh bus (two sessions in this process, loopback)."""

import math
import time

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
import zenoh

from coopcruise.bus.wire import topics
from coopcruise.bus.engine.clock import RunClock
from coopcruise.bus.wire.messages import ClockDone, ClockGo, Command, Header, NetEvent, PlantState
from coopcruise.bus.engine.gate import NOT_FINITE
from coopcruise.bus.log.sequences import EveryOnce
from coopcruise.bus.zenoh.runtime import NodeRuntime
from coopcruise.bus.zenoh.bus import (Received, ZenohBus, ZenohEndpoints, encode_attachment, zenoh_config)
from coopcruise.scenarios.load import load_scenario
from coopcruise.bus.run import run_meta

pytestmark = pytest.mark.zenoh

RUN = "rt0001"


def test_messages_before_the_start_are_kept_and_the_start_still_seen(two_sessions):
    """States that arrive before run/meta are set aside by the handshake and handed out
    after it; they must not keep the node from reading the start."""
    a, b = two_sessions
    rc = RunClock()
    bus = ZenohBus(a, rc.now)
    for key in (topics.state(RUN, 0), topics.state(RUN, 1), topics.meta(RUN), f"{topics.root(RUN)}/node/**"):
        bus.subscribe(key)
    rt = NodeRuntime(bus, RUN, "agent/0", 1)
    other = ZenohBus(b, rc.now)

    def state(i, seq):
        h = Header(run_id=RUN, sender="plant", seq=seq, step=0, t=0.0)
        return PlantState(header=h, vehicle=i, x=(0.0, 0.0), u_applied=0.0, speed=20.0, gap=None)

    # a subscription this new may miss a put (Zenoh 1.10 drops some for a few ms even
    # once the publisher sees it matched): send until both states are in the inbox
    wanted = {topics.state(RUN, 0), topics.state(RUN, 1)}
    seq = 0
    t0 = time.monotonic()
    def peek() -> set[str]:  # the topics the inbox holds, left in it
        held = [bus.inbox.get_nowait() for _ in range(bus.inbox.qsize())]
        for r in held:
            bus.inbox.put(r)
        return {r.topic for r in held}

    while not wanted <= peek():
        assert time.monotonic() - t0 < 5.0
        for i in (0, 1):
            other.publish(topics.state(RUN, i), state(i, seq))
        seq += 1
        time.sleep(0.02)
    sc = load_scenario("paper-emu-nonsymmetric")
    other.publish(topics.meta(RUN), run_meta(sc, RUN, "emulate", "lockstep", ["agent/0"]))
    rt.handshake({"agent/0"}, rc.now, timeout=3.0)
    assert rt.start.meta_seen
    kept = {inc.topic for inc in rt.drain()}
    assert wanted <= kept and topics.meta(RUN) in kept


def test_a_barrier_rides_on_a_message_and_is_not_part_of_its_payload(two_sessions):
    a, b = two_sessions
    rc = RunClock()
    bus = ZenohBus(a, rc.now)
    bus.subscribe(topics.state(RUN, 2))
    rt = NodeRuntime(bus, RUN, "agent/2", 1)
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
    rt = NodeRuntime(bus, RUN, "agent/1", 1)
    payload = ('{"header": {"run_id": "%s", "sender": "plant", "seq": 0, "step": 0, "t": 0.0}, "vehicle": 1, '
               '"x": [%s, 0.0], "u_applied": 0.0, "speed": 25.0, "gap": null}' % (RUN, literal)).encode()
    got = rt.admit(Received(topics.state(RUN, 1), payload, 0.0))
    if math.isfinite(float(literal)):
        assert got is not None and got.msg.x[0] == float(literal) and not rt.reporter.rejected
    else:
        assert got is None and rt.reporter.rejected == {NOT_FINITE: 1}


def _event(receiver: str, seq: int) -> NetEvent:
    h = Header(run_id=RUN, sender=f"{receiver}/net", seq=seq, step=3, t=0.3)
    return NetEvent(header=h, topic=topics.plan(RUN, 0), msg_sender="agent/0", msg_seq=3, receiver=receiver,
                    link="v2v", delay_ms=42.5, dropped=False)


def test_messages_riding_on_a_put_are_read_by_the_recorder_as_if_sent_alone(one_session):
    """Lockstep: an agent's network events ride on its command. The recorder reads each
    one as a message of its own (the same payload, judged and counted like one); a rider
    owned by another node than the carrier's is dropped; a node that does not read riders
    (the plant) sees the command and its barrier only."""
    h = Header(run_id=RUN, sender="agent/1", seq=3, step=3, t=0.3)
    cmd = Command(header=h, vehicle=1, u=0.25)
    done = ClockDone(header=h, sent={topics.command(RUN, 1): 3})
    mine = [(topics.net_events(RUN, "agent/1"), _event("agent/1", 0)), (topics.net_events(RUN, "agent/1"), _event("agent/1", 1))]
    forged = [(topics.net_events(RUN, "agent/2"), _event("agent/2", 0)),
              (topics.state(RUN, 0), PlantState(header=Header(run_id=RUN, sender="plant", seq=9, step=3, t=0.3),
                                                vehicle=0, x=(0.0, 0.0), u_applied=0.0, speed=25.0, gap=None))]
    raw = Received(topics.command(RUN, 1), cmd.model_dump_json().encode(), 0.3,
                   encode_attachment(done, [mine[0], forged[0], mine[1], forged[1]]))

    recorder = NodeRuntime(ZenohBus(one_session, lambda: 0.0), RUN, "recorder", 1, log=EveryOnce())
    got = recorder.admit(raw)
    assert got.msg == cmd and got.barrier is None and got.payload == raw.payload  # the barrier passed by
    riders = recorder.drain()
    assert [(r.topic, r.msg) for r in riders] == mine
    assert [r.payload for r in riders] == [m.model_dump_json().encode() for _, m in mine]
    assert recorder.has_all({topics.net_events(RUN, "agent/1"): 1})
    assert recorder.reporter.rejected == {"a rider of another node": 2}

    plant = NodeRuntime(ZenohBus(one_session, lambda: 0.0), RUN, "plant", 1)
    got = plant.admit(raw)
    assert got.msg == cmd and got.barrier == done
    assert plant.drain() == [] and plant.reporter.rejected == {}


@settings(max_examples=60, deadline=None)
@given(st.data())
def test_a_replay_ahead_of_the_originals_costs_the_recorder_none_of_them(one_session, data):
    """A replay of a real message (the same bytes, by another way) can reach a lagging
    recorder before the originals sent ahead of it. The recorder logs every seq exactly
    once, the originals before the replay included, and drops only true repeats; a
    controller keeps the newest only (an older state is of no use to it)."""
    topic = topics.command(RUN, 1)
    n = data.draw(st.integers(2, 12))
    originals = list(range(n))  # in order, on the sender's own link
    replays = data.draw(st.lists(st.integers(0, n - 1), min_size=1, max_size=6))
    order = list(originals)
    for seq in replays:  # each replay comes after its original has been sent, anywhere later
        at = data.draw(st.integers(0, len(order)))
        order.insert(at, seq)

    def command(seq):
        h = Header(run_id=RUN, sender="agent/1", seq=seq, step=seq, t=0.1 * seq)
        return Received(topic, Command(header=h, vehicle=1, u=0.0).model_dump_json().encode(), 0.1 * seq)

    recorder = NodeRuntime(ZenohBus(one_session, lambda: 0.0), RUN, "recorder", 1, log=EveryOnce())
    plant = NodeRuntime(ZenohBus(one_session, lambda: 0.0), RUN, "plant", 1)
    logged, handed = [], []
    for seq in order:
        if (got := recorder.admit(command(seq))) is not None:
            logged.append(got.msg.header.seq)
        if (got := plant.admit(command(seq))) is not None:
            handed.append(got.msg.header.seq)
    assert sorted(logged) == originals
    assert recorder.reporter.rejected.get("old sequence number", 0) == len(order) - n
    assert recorder.has_all({topic: n - 1})
    assert handed == sorted(set(handed)) and handed[-1] == n - 1  # only ever newer


def test_the_recorder_takes_network_events_out_of_order_and_waits_for_the_gap(one_session):
    """After a restart the caches give the run back topic by topic: an agent's last event,
    sent alone at the end, can come before the earlier ones riding on its commands. The
    recorder takes those too (only a repeat is old), and has all only once the gap is
    filled (it stopped at the last one and lost the rest before)."""
    topic = topics.net_events(RUN, "agent/1")
    recorder = NodeRuntime(ZenohBus(one_session, lambda: 0.0), RUN, "recorder", 1, log=EveryOnce())

    def alone(seq):
        return Received(topic, _event("agent/1", seq).model_dump_json().encode(), 0.3)

    def riding(seq, events):
        h = Header(run_id=RUN, sender="agent/1", seq=seq, step=seq, t=0.1 * seq)
        done = ClockDone(header=h, sent={})
        return Received(topics.command(RUN, 1), Command(header=h, vehicle=1, u=0.0).model_dump_json().encode(),
                        0.3, encode_attachment(done, [(topic, _event("agent/1", e)) for e in events]))

    assert recorder.admit(alone(4)).msg.header.seq == 4
    assert not recorder.has_all({topic: 4})
    for seq, events in ((0, [0, 1]), (1, [2, 3])):
        assert recorder.admit(riding(seq, events)) is not None
    assert [r.msg.header.seq for r in recorder.drain()] == [0, 1, 2, 3]
    assert recorder.has_all({topic: 4}) and recorder.reporter.rejected == {}
    assert recorder.admit(alone(2)) is None and recorder.reporter.rejected == {"old sequence number": 1}  # a repeat


def test_a_restarted_recorder_takes_the_riders_its_torn_file_lacks_and_fills_earlier_gaps(one_session):
    """A killed recorder's file can end among a command's riders: the command is logged and
    some of its events are not. The restarted recorder gets the command again from its
    cache: a repeat, but its missing riders are taken. A segment written after an earlier
    restart can hold events past a gap (they are taken out of order): those are repeats one
    by one, and the gap below them is waited for and filled."""
    from coopcruise.bus.log.recorder import LoggedMessage

    topic = topics.net_events(RUN, "agent/1")

    def command(seq):
        h = Header(run_id=RUN, sender="agent/1", seq=seq, step=seq, t=0.1 * seq)
        return Command(header=h, vehicle=1, u=0.0)

    def riding(seq, events):
        done = ClockDone(header=command(seq).header, sent={})
        return Received(topics.command(RUN, 1), command(seq).model_dump_json().encode(), 0.3,
                        encode_attachment(done, [(topic, _event("agent/1", e)) for e in events]))

    earlier = [LoggedMessage(topics.command(RUN, 1), 0, command(0)),
               *(LoggedMessage(topic, 0, _event("agent/1", e)) for e in (0, 1)),
               LoggedMessage(topics.command(RUN, 1), 0, command(1)),
               LoggedMessage(topic, 0, _event("agent/1", 2)),  # the file ends here: event 3 of command 1 is lost
               LoggedMessage(topic, 0, _event("agent/1", 5))]  # past a gap (4), from a segment before
    seqs = EveryOnce()
    recorder = NodeRuntime(ZenohBus(one_session, lambda: 0.0), RUN, "recorder", 1, log=seqs)
    seqs.already_logged(earlier)
    assert not recorder.has_all({topic: 2, topics.command(RUN, 1): 2})

    assert recorder.admit(riding(0, [0, 1])) is None  # the caches give the run back from the start
    assert recorder.admit(riding(1, [2, 3])) is None
    assert recorder.admit(riding(2, [4])).msg == command(2)
    assert recorder.admit(Received(topic, _event("agent/1", 5).model_dump_json().encode(), 0.3)) is None
    assert [r.msg.header.seq for r in recorder.drain()] == [3, 4]
    assert recorder.has_all({topic: 5, topics.command(RUN, 1): 2})
    assert recorder.reporter.rejected == {}  # the repeats are expected


def test_a_put_carries_its_riders_and_counts_them_sent(one_session):
    """What `publish` puts in the attachment is what the recorder reads back; the riders'
    topics count as sent (a bye lists them, so the recorder waits for them)."""
    bus = ZenohBus(one_session, lambda: 0.0, history=0)
    inbox = NodeRuntime(bus, RUN, "recorder", 1, log=EveryOnce())
    bus.subscribe(topics.command(RUN, 1))
    h = Header(run_id=RUN, sender="agent/1", seq=0, step=0, t=0.0)
    events = [(topics.net_events(RUN, "agent/1"), _event("agent/1", n)) for n in range(3)]
    t0 = time.monotonic()
    seq = 0
    while not inbox.has_all({topics.command(RUN, 1): 0}):  # (a new subscription may miss the first puts): until one comes
        assert time.monotonic() - t0 < 5.0
        bus.publish(topics.command(RUN, 1), Command(header=h.model_copy(update={"seq": seq}), vehicle=1, u=0.0))
        seq += 1
        inbox.get(timeout=0.05)
    inbox.drain()
    bus.publish(topics.command(RUN, 1), Command(header=h.model_copy(update={"seq": seq}), vehicle=1, u=0.0),
                riders=events)
    got = inbox.get(timeout=2.0)
    assert got.msg.header.seq == seq
    assert [(r.topic, r.msg) for r in inbox.drain()] == events
    assert bus.sent[topics.net_events(RUN, "agent/1")] == 2


def test_a_copy_that_comes_first_does_not_take_the_originals_riders_with_it(one_session):
    """A command replayed without its attachment (bad traffic with a real payload) that
    reaches the recorder before the command itself takes the command's sequence number:
    the original, when it comes, is an old number, but the network events riding on it
    are still taken, so the recorder does not wait for them forever."""
    topic = topics.net_events(RUN, "agent/1")
    h = Header(run_id=RUN, sender="agent/1", seq=5, step=5, t=0.5)
    payload = Command(header=h, vehicle=1, u=0.1).model_dump_json().encode()
    riders = [(topic, _event("agent/1", e)) for e in (0, 1)]
    recorder = NodeRuntime(ZenohBus(one_session, lambda: 0.0), RUN, "recorder", 1, log=EveryOnce())
    assert recorder.admit(Received(topics.command(RUN, 1), payload, 0.5)) is not None  # the copy
    original = Received(topics.command(RUN, 1), payload, 0.6, encode_attachment(ClockDone(header=h, sent={}), riders))
    assert recorder.admit(original) is None and recorder.reporter.rejected == {"old sequence number": 1}
    assert [(r.topic, r.msg) for r in recorder.drain()] == riders
    assert recorder.has_all({topic: 1})
