"""The literature's manoeuvres, networks and topologies in every engine: lockstep equals
`simulate`, and real time applies the same draws (a message is never early, a late one
counts from its receipt, a blackout drops by send time)."""

import pytest

from coopcruise.bus.log.recorder import McapRecorder, read_log
from coopcruise.bus.wire.messages import NetEvent
from coopcruise.scenarios.load import load_scenario
from coopcruise.tools.emulate import emulate
from coopcruise.tools.simulate import simulate

from runs import EVERY_MODEL, same_run

pytestmark = [pytest.mark.slow, pytest.mark.procs]

EVERYTHING = ["duration_s=6", *EVERY_MODEL]


def _events(log) -> tuple[dict, dict]:
    """The network's verdicts by (receiver, topic, message seq, copy), and every logged
    message's send time by (topic, seq)."""
    fates, sent, copies = {}, {}, {}
    for lm in read_log(log):
        if isinstance(lm.msg, NetEvent):
            e = lm.msg
            key = (e.receiver, _unrooted(e.topic), e.msg_seq)
            copies[key] = copies.get(key, -1) + 1
            fates[(*key, copies[key])] = e
        elif hasattr(lm.msg, "header"):
            sent[(_unrooted(lm.topic), lm.msg.header.seq)] = lm.msg.header.t
    return fates, sent


def _unrooted(topic: str) -> str:
    """A topic without its run's prefix (two runs of one scenario have two run ids)."""
    return topic.split("/", 2)[2]


def _simulated(tmp_path, sc):
    log = tmp_path / "sim.mcap"
    with McapRecorder.to_path(log) as rec:
        simulate(sc, rec.write)
    return log


def test_lockstep_equals_simulate_with_every_model_of_the_literature(tmp_path):
    sc = load_scenario("leader-brake", EVERYTHING)
    sim = _simulated(tmp_path, sc)
    res = emulate(sc, clock="lockstep", out=tmp_path / "ls.mcap", timeout=60)
    assert res.reason == "completed"
    same_run(sim, res.out)
    a, _ = _events(sim)
    b, _ = _events(res.out)
    assert a.keys() == b.keys()
    assert all((a[k].dropped, a[k].delay_ms, a[k].late_ms) == (b[k].dropped, b[k].delay_ms, b[k].late_ms) for k in a)
    copies = [k for k in a if k[3] == 1]
    assert copies and any(e.dropped for e in a.values())  # duplicates and drops were there to meet


def test_real_time_applies_the_same_draws_never_early_and_drops_by_send_time(tmp_path):
    sc = load_scenario("leader-brake", EVERYTHING)
    sim_fates, _ = _events(_simulated(tmp_path, sc))
    res = emulate(sc, clock="realtime", out=tmp_path / "rt.mcap", timeout=60)
    assert res.reason == "completed"
    fates, sent = _events(res.out)
    common = fates.keys() & sim_fates.keys()
    assert len(common) > 0.5 * len(sim_fates)
    blackout = 0
    for k, e in fates.items():
        t_sent = sent.get((_unrooted(e.topic), e.msg_seq))
        if t_sent is None:
            continue
        mine = "agent/1" in (e.receiver, e.msg_sender)  # vehicle 1's links: to or from its controller
        down = mine and 2.0 <= t_sent < 3.0
        if down and k[3] == 0:
            assert e.dropped, e
            blackout += 1
        if not e.dropped and e.late_ms > 0:  # a late one counts from its receipt
            assert e.header.t == pytest.approx(t_sent + e.delay_ms / 1e3 + e.late_ms / 1e3, abs=1e-6)
        near_edge = mine and min(abs(t_sent - 2.0), abs(t_sent - 3.0)) < 0.2
        if k in sim_fates and not down and not near_edge:
            # the fate is the message's own: the same draw as in virtual time
            assert (e.dropped, e.delay_ms) == (sim_fates[k].dropped, sim_fates[k].delay_ms), k
    assert blackout > 10


@pytest.mark.parametrize("manoeuvre", ["brake", "trace"])
def test_lockstep_equals_simulate_for_the_other_manoeuvres_and_topologies(tmp_path, manoeuvre):
    (tmp_path / "leader.csv").write_text("0,25\n1,23\n2.5,26\n4,24\n")
    sets = {"brake": ["leader.kind=brake", "leader.decel_mps2=6", "leader.start_s=0.5", "leader.target_speed_mps=15",
                      "graph.topology=plf"],
            "trace": ["leader.kind=trace", f"leader.file={tmp_path / 'leader.csv'}", "graph.topology=all",
                      'network.v2v={"delay_ms": 40, "trace": {"delays_ms": [20, 130, 60], "order": "sequential"}}']}
    sc = load_scenario("leader-brake", ["duration_s=4", "leader.profile=[]", "graph.edges=[]", *sets[manoeuvre]])
    sim = _simulated(tmp_path, sc)
    res = emulate(sc, clock="lockstep", out=tmp_path / "ls.mcap", timeout=60)
    assert res.reason == "completed"
    same_run(sim, res.out)


@pytest.mark.parametrize("clock", ["lockstep", "realtime"])
def test_a_collision_ends_an_emulated_run_as_it_ends_a_simulated_one(tmp_path, clock):
    from coopcruise.bus.wire.messages import RunEnd

    sc = load_scenario("leader-brake", ["vehicles.3.x0=[0, 8]", "controller.kind=linear-consensus",
                                        "controller.kp=0.01", "controller.kd=0.01", "faults.collision_gap_m=5",
                                        "duration_s=10"])
    sim = _simulated(tmp_path, sc)
    res = emulate(sc, clock=clock, out=tmp_path / f"{clock}.mcap", timeout=60)
    ends = [next(m.msg for m in read_log(log) if isinstance(m.msg, RunEnd)) for log in (sim, res.out)]
    assert res.reason == "collided" and [e.reason for e in ends] == ["collided", "collided"]
    if clock == "lockstep":
        same_run(sim, res.out)
        assert ends[0].detail == ends[1].detail and ends[0].steps == ends[1].steps
    else:  # real time: the same collision, within a few periods of the virtual one
        assert "vehicle 3 into vehicle 2" in ends[1].detail and abs(ends[0].steps - ends[1].steps) <= 3
