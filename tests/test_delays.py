"""The delays a run applies are the ones its scenario asks for: a message counts as arrived
at its send time plus the network model's draw, in every engine. In virtual time
(`simulate`, lockstep) that holds exactly; in real time the bus's excess is logged."""

import numpy as np
import pytest

from coopcruise.bus.engine.delivery import Receiver, node_id, topic_kind
from coopcruise.scenarios.instants import instant
from coopcruise.bus.wire.messages import Header, NetEvent, PlantState
from coopcruise.bus.engine.network import NetworkModel
from coopcruise.bus.log.recorder import McapRecorder, read_log
from coopcruise.scenarios.load import load_scenario
from coopcruise.tools.emulate import emulate
from coopcruise.tools.metrics import compute_metrics
from coopcruise.tools.runlog import load_run
from coopcruise.tools.simulate import simulate

from netref import reference_deliver


NET = ["network.v2v.delay_ms=130", "network.v2v.jitter_ms=60", "network.v2v.loss=0.1",
       "network.sensor.delay_ms=40", "network.sensor.jitter_ms=30", "network.sensor.distribution=normal",
       "network.actuation.delay_ms=50", "network.actuation.jitter_ms=20", "network.actuation.distribution=pareto",
       "seed=11"]


def _draw(sc, ev: NetEvent) -> tuple[bool, float]:
    """The fate of one delivery by the model's definition (tests/netref.py, written apart
    from the model), drawn afresh from the scenario, not from the run."""
    fate = reference_deliver(NetworkModel(sc.network, sc.seed), ev.link, node_id(ev.msg_sender), node_id(ev.receiver),
                             topic_kind(ev.topic), ev.msg_seq)
    return fate.dropped, fate.delay_s * 1e3


def _check_virtual(sc, log):
    sent = {}  # (topic, seq) -> send time
    events = []
    for lm in read_log(log):
        if isinstance(lm.msg, NetEvent):
            events.append(lm.msg)
        elif hasattr(lm.msg, "header"):
            sent[(lm.topic, lm.msg.header.seq)] = lm.msg.header.t
    assert len(events) > 500 and {e.link for e in events} == {"sensor", "actuation", "v2v"}
    for e in events:
        dropped, delay = _draw(sc, e)
        assert e.dropped == dropped and e.late_ms == 0.0
        if not dropped:
            assert e.delay_ms == delay
            assert e.header.t == sent[(e.topic, e.msg_seq)]  # received as sent: arrival = send + draw
    m = compute_metrics(load_run(log))
    assert all(m[f"delay_error_ms_{link}_max"] == 0.0 for link in ("sensor", "actuation", "v2v"))


def test_simulate_applies_the_models_draw_exactly(tmp_path):
    sc = load_scenario("paper-emu-nonsymmetric", ["duration_s=6", *NET])
    log = tmp_path / "sim.mcap"
    with McapRecorder.to_path(log) as rec:
        simulate(sc, rec.write)
    _check_virtual(sc, log)


@pytest.mark.procs
@pytest.mark.slow
def test_lockstep_applies_the_models_draw_exactly(tmp_path):
    sc = load_scenario("paper-emu-nonsymmetric", ["duration_s=6", *NET])
    log = emulate(sc, clock="lockstep", out=tmp_path / "ls.mcap", timeout=30).out
    _check_virtual(sc, log)


def _state(t: float, seq: int = 3) -> PlantState:
    return PlantState(header=Header(run_id="r", sender="plant", seq=seq, step=seq, t=t), vehicle=1, x=(0.0, 0.0),
                      u_applied=0.0, speed=25.0, gap=20.0)


def test_a_message_the_bus_brings_early_is_held_and_a_late_one_counts_from_receipt():
    sc = load_scenario("paper-emu-nonsymmetric", ["network.sensor.delay_ms=40", "network.sensor.jitter_ms=10"])
    rx = Receiver("r", "agent/1", NetworkModel(sc.network, sc.seed))
    msg = _state(t=1.0)
    delay = reference_deliver(NetworkModel(sc.network, sc.seed), "sensor", node_id("plant"), 1,
                              topic_kind("coopcruise/r/plant/1/state"), 3).delay_s
    early = rx.receive("coopcruise/r/plant/1/state", msg, received=1.002)  # the bus took 2 ms
    assert early.arrival == instant(1.0 + delay) and early.event.late_ms == 0.0  # (to the nanosecond)
    late = rx.receive("coopcruise/r/plant/1/state", msg, received=1.0 + delay + 0.007)  # 7 ms past the model
    assert late.arrival == 1.0 + delay + 0.007 and np.isclose(late.event.late_ms, 7.0)
    assert late.event.delay_ms == early.event.delay_ms == delay * 1e3


def _decisions(sets: list[str]) -> list[tuple[int, int, tuple[float, ...]]]:
    """Every plan of a short simulated run: (step, vehicle, its planned inputs)."""
    sc = load_scenario("paper-emu-nonsymmetric", ["duration_s=8", *sets])
    out = []

    def record(topic, msg):
        if topic.endswith("/plan"):
            out.append((msg.header.step, msg.vehicle, tuple(msg.plan_u)))

    simulate(sc, record)
    return out


def test_a_v2v_delay_counts_in_whole_periods():
    """A plan counts from the first step after it arrives (SPEC §2), so what a delay changes
    is how many periods late a plan is: every delay under one period gives the run of an
    ideal link, and with uniform jitter around one period only the sign of each draw
    counts, not the jitter's size (why a delay x jitter grid has equal cells: docs/how-to/sweeps.md,
    Sweeps). A delay of exactly one period reaches the next step in time for it, whatever
    the round-off of `t + 0.1` (`bus.engine.events.instant`), and so does one that adds up to a
    period with the sensor's."""
    ideal = _decisions([])
    assert _decisions(["network.v2v.delay_ms=50", "network.v2v.jitter_ms=40"]) == ideal
    assert _decisions(["network.v2v.delay_ms=100"]) == ideal  # on the next step: in time for it
    late = _decisions(["network.v2v.delay_ms=150"])
    assert late != ideal
    around = _decisions(["network.v2v.delay_ms=100", "network.v2v.jitter_ms=10"])
    assert around not in (ideal, late)
    assert _decisions(["network.v2v.delay_ms=100", "network.v2v.jitter_ms=40"]) == around
    assert _decisions(["network.v2v.delay_ms=150", "network.v2v.jitter_ms=40"]) == late
    sensed = ["network.sensor.delay_ms=40"]  # every step 40 ms into its period
    assert _decisions([*sensed, "network.v2v.delay_ms=100"]) == _decisions(sensed)
