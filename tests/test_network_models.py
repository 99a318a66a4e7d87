"""The network models of the literature against their definitions: bursty loss (Gilbert-
Elliott), per-link overrides, blackouts, duplicates, reordering and delay traces. Expected
values come from the definitions (closed forms, the scenario's own numbers), never from the
model under test."""

import math
import random

import numpy as np
import pytest

from coopcruise.bus.engine.delivery import Receiver
from coopcruise.bus.engine.network import PLANT_ID, NetworkModel
from coopcruise.bus.wire.messages import Header, Plan
from coopcruise.scenarios.load import ScenarioError, load_scenario
from coopcruise.scenarios.schema import GilbertElliott, Link, Network


def _streams(net: NetworkModel, n_streams: int, n_msgs: int, link="v2v") -> np.ndarray:
    """(streams, messages) of dropped, each stream its own (sender, receiver, kind)."""
    return np.array([[net.deliver(link, 1, 2, kind, q).dropped for q in range(n_msgs)] for kind in range(n_streams)])


def _bursts(lost: np.ndarray) -> list[int]:
    out = []
    for row in lost:
        run = 0
        for x in row:
            if x:
                run += 1
            elif run:
                out.append(run)
                run = 0
    return out


def test_gilbert_chain_has_its_stationary_loss_and_burst_length():
    """Gilbert's chain (no loss when good, all when bad): the stationary share of the bad
    state is p_gb / (p_gb + p_bg) = 0.05 / 0.30, a burst is a stay in the bad state,
    geometric with mean 1 / p_bg = 4 messages. Within 4 standard errors over 300 streams."""
    ge = GilbertElliott(p_good_bad=0.05, p_bad_good=0.25)
    assert ge.stationary_loss == pytest.approx(1 / 6) and ge.mean_burst == pytest.approx(4.0)
    lost = _streams(NetworkModel(Network(v2v=Link(burst=ge)), seed=3), 300, 1000)
    rates = lost.mean(axis=1)
    assert abs(rates.mean() - 1 / 6) < 4 * rates.std(ddof=1) / math.sqrt(len(rates))
    bursts = np.array(_bursts(lost))
    assert abs(bursts.mean() - 4.0) < 4 * bursts.std(ddof=1) / math.sqrt(len(bursts))
    # bursts, not independent loss: a loss follows a loss far more often than the average
    both = (lost[:, 1:] & lost[:, :-1]).sum() / lost[:, :-1].sum()
    assert both > 0.6  # 1 - p_bg = 0.75, against 1/6 for independent loss


def test_elliott_chain_loses_in_both_states_as_its_parameters_say():
    """Loss in both states: the stationary loss is pi_g l_g + pi_b l_b (pi_b = 0.1 / 0.5);
    the mean burst, from the chain's two-step law (P(lost) / (P(lost) - P(lost twice)))
    computed here by matrix algebra, matches the draws."""
    ge = GilbertElliott(p_good_bad=0.1, p_bad_good=0.4, loss_good=0.02, loss_bad=0.7)
    P = np.array([[0.9, 0.1], [0.4, 0.6]])
    w, v = np.linalg.eig(P.T)
    pi = np.real(v[:, np.argmin(abs(w - 1))])
    pi /= pi.sum()
    lo = np.diag([0.02, 0.7])
    p_lost = pi @ lo @ np.ones(2)
    p_twice = pi @ lo @ P @ lo @ np.ones(2)
    assert ge.stationary_loss == pytest.approx(p_lost) and ge.mean_burst == pytest.approx(p_lost / (p_lost - p_twice))
    lost = _streams(NetworkModel(Network(sensor=Link(burst=ge)), seed=8), 300, 1000, link="sensor")
    rates = lost.mean(axis=1)
    assert abs(rates.mean() - p_lost) < 4 * rates.std(ddof=1) / math.sqrt(len(rates))
    bursts = np.array(_bursts(lost))
    assert abs(bursts.mean() - p_lost / (p_lost - p_twice)) < 4 * bursts.std(ddof=1) / math.sqrt(len(bursts))


def test_every_fate_depends_on_the_message_alone_in_any_order_asked():
    """The chain, the copies, the held-back messages and a random trace: asked in a random
    order, a fresh model gives every message the fate it gave in sequence order."""
    lk = Link(delay_ms=20, jitter_ms=5, burst=GilbertElliott(p_good_bad=0.2, p_bad_good=0.3), duplicate=0.3,
              duplicate_delay_ms=15, reorder=0.2, reorder_delay_ms=90)
    traced = Link(trace={"delays_ms": [5, 50, 500], "order": "random"}, duplicate=0.5)
    for link in (lk, traced):
        keys = [(s, r, k, q) for s in (0, 1) for r in (2, 3) for k in (7, 9) for q in range(300)]
        model = NetworkModel(Network(v2v=link), 4)
        first = {key: model.deliver("v2v", *key) for key in keys}
        shuffled = keys[:]
        random.Random(1).shuffle(shuffled)
        other = NetworkModel(Network(v2v=link), 4)
        assert all(other.deliver("v2v", *key) == first[key] for key in shuffled)


def test_duplicates_and_reordering_come_as_often_and_as_late_as_asked():
    lk = Link(delay_ms=30, distribution="constant", duplicate=0.25, duplicate_delay_ms=40, reorder=0.1,
              reorder_delay_ms=200)
    net = NetworkModel(Network(v2v=lk), 2)
    fates = [net.deliver("v2v", 0, 1, 5, q) for q in range(20000)]
    held = np.array([f.delay_s > 0.031 for f in fates])
    copies = np.array([f.again_s is not None for f in fates])
    for share, p in ((held.mean(), 0.1), (copies.mean(), 0.25)):
        assert abs(share - p) < 4 * math.sqrt(p * (1 - p) / len(fates))
    assert {round(f.delay_s, 9) for f in fates} == {0.03, 0.23}  # on time, or held 200 ms more
    assert all(round(f.again_s - f.delay_s, 9) == 0.04 for f in fates if f.again_s is not None)


def test_a_sequential_trace_gives_each_message_its_delay_in_turn_and_a_random_one_draws_from_it():
    trace = [12.0, 3.0, 250.0, 40.0]
    net = NetworkModel(Network(actuation=Link(trace={"delays_ms": trace})), 0)
    assert [net.deliver("actuation", 1, PLANT_ID, 3, q).delay_s * 1e3 for q in range(10)] == pytest.approx(
        [trace[q % 4] for q in range(10)])
    net = NetworkModel(Network(actuation=Link(trace={"delays_ms": trace, "order": "random"})), 0)
    drawn = [net.deliver("actuation", 1, PLANT_ID, 3, q).delay_s * 1e3 for q in range(4000)]
    counts = {d: sum(1 for x in drawn if x == pytest.approx(d)) for d in trace}
    assert sum(counts.values()) == 4000
    assert all(abs(c - 1000) < 4 * math.sqrt(4000 * 0.25 * 0.75) for c in counts.values())


def test_an_override_changes_its_link_only():
    base = Network(v2v=Link(delay_ms=100, jitter_ms=20, loss=0.1), sensor=Link(delay_ms=10, jitter_ms=5))
    over = Network.model_validate({**base.model_dump(), "links": [
        {"sender": 1, "receiver": 2, "delay_ms": 77.0, "distribution": "constant", "loss": 0.0},
        {"sender": "plant", "receiver": 3, "loss": 0.5}]})
    a, b = NetworkModel(base, 6), NetworkModel(over, 6)
    pairs = [("v2v", s, r) for s in range(4) for r in range(4) if s != r] + [("sensor", PLANT_ID, r) for r in range(4)]
    for link, s, r in pairs:
        fates_a = [a.deliver(link, s, r, 11, q) for q in range(200)]
        fates_b = [b.deliver(link, s, r, 11, q) for q in range(200)]
        if (s, r) == (1, 2):
            assert all(f.delay_s == pytest.approx(0.077) and not f.dropped for f in fates_b)
        elif (s, r) == (PLANT_ID, 3):
            share = np.mean([f.dropped for f in fates_b])
            assert abs(share - 0.5) < 4 * math.sqrt(0.25 / 200)
            kept = [f.delay_s for f in fates_b if not f.dropped]
            assert kept and all(0.005 - 1e-12 <= d <= 0.015 + 1e-12 for d in kept)  # the class's delay and jitter
        else:
            assert fates_a == fates_b


def test_a_blackout_drops_exactly_its_window_on_its_links():
    lk = Link(delay_ms=30, jitter_ms=10)
    plain = Network(v2v=lk, sensor=lk, actuation=lk)
    cut = Network.model_validate({**plain.model_dump(), "blackouts": [
        {"start_s": 2.0, "end_s": 3.5, "vehicle": 2}, {"start_s": 5.0, "end_s": 6.0, "link": "sensor"}]})
    a, b = NetworkModel(plain, 1), NetworkModel(cut, 1)
    times = [round(0.1 * k, 9) for k in range(80)]
    links = [("v2v", 1, 2), ("v2v", 2, 3), ("v2v", 0, 1), ("sensor", PLANT_ID, 2), ("sensor", PLANT_ID, 1),
             ("actuation", 2, PLANT_ID), ("actuation", 1, PLANT_ID)]
    for link, s, r in links:
        for q, t in enumerate(times):
            down = (2.0 <= t < 3.5 and 2 in (s, r)) or (5.0 <= t < 6.0 and link == "sensor")
            got = b.deliver(link, s, r, 4, q, t)
            assert got.dropped == down, (link, s, r, t)
            if not down:
                assert got == a.deliver(link, s, r, 4, q, t)


def _plan(seq: int, t: float) -> Plan:
    return Plan(header=Header(run_id="r", sender="agent/1", seq=seq, step=seq, t=t), vehicle=1, x_measured=(0.0, 0.0),
                plan_u=[0.0], plan_x=[(0.0, 0.0)], beta=None, psi=0.0, status="baseline", used=[], solve_ms=0.0,
                controller="linear-consensus")


def test_a_receiver_delivers_a_duplicate_twice_and_logs_both():
    sc = load_scenario("paper-emu-nonsymmetric", ["network.v2v.delay_ms=50", "network.v2v.distribution=constant",
                                                  "network.v2v.duplicate=1", "network.v2v.duplicate_delay_ms=30"])
    rx = Receiver("r", "agent/2", NetworkModel.of(sc))
    got = rx.receive("coopcruise/r/vehicle/1/plan", _plan(4, 1.0), received=1.0)
    assert got.arrival == 1.05 and got.again == 1.08
    assert (got.event.delay_ms, got.again_event.delay_ms) == pytest.approx((50.0, 80.0))
    assert got.event.msg_seq == got.again_event.msg_seq == 4 and got.again_event.header.seq == got.event.header.seq + 1


@pytest.mark.parametrize("sets, why", [
    (["network.v2v.burst={\"p_good_bad\": 0, \"p_bad_good\": 0.5}"], "network.v2v.burst.p_good_bad"),
    (["network.v2v.burst={\"p_good_bad\": 0.1, \"p_bad_good\": 0.5}", "network.v2v.loss=0.1"], "network.v2v.burst"),
    (["network.v2v.duplicate=1.5"], "network.v2v.duplicate"),
    (["network.links=[{\"sender\": 1, \"receiver\": 7}]"], "network.links.0.receiver: vehicle 7"),
    (["network.links=[{\"sender\": 1, \"receiver\": 1}]"], "network.links.0.receiver"),
    (["network.links=[{\"sender\": 1, \"receiver\": 2, \"loss\": 2}]"], "network.links.0: loss"),
    (["network.blackouts=[{\"start_s\": 4, \"end_s\": 1}]"], "network.blackouts.0.end_s"),
    (["network.blackouts=[{\"start_s\": 1, \"end_s\": 2, \"vehicle\": 9}]"], "network.blackouts.0.vehicle"),
    (["network.v2v.trace={\"delays_ms\": []}"], "network.v2v.trace.delays_ms"),
    (["network.v2v.trace={\"file\": \"nowhere.csv\"}"], "nowhere.csv: cannot read"),
])
def test_a_bad_network_is_one_line_naming_its_field(sets, why):
    with pytest.raises(ScenarioError) as exn:
        load_scenario("paper-emu-nonsymmetric", sets)
    assert why in str(exn.value) and "\n" not in str(exn.value)


def test_a_delay_trace_file_is_read_relative_to_its_scenario_and_carried_in_the_scenario(tmp_path):
    (tmp_path / "traces").mkdir()
    (tmp_path / "traces" / "v2v.csv").write_text("delay_ms\n12.5\n80\n# a comment\n31\n")
    scenario = tmp_path / "s.toml"
    scenario.write_text('name = "t"\nduration_s = 2\n[graph]\ntopology = "pf"\n[network.v2v.trace]\n'
                        'file = "traces/v2v.csv"\n[[vehicles]]\na1 = 0\na2 = 0\nb1 = 1\nx0 = [0, 0]\n'
                        '[[vehicles]]\na1 = 0\na2 = 0\nb1 = 1\nx0 = [1, 0]\n')
    sc = load_scenario(str(scenario))
    assert sc.network.v2v.trace.delays_ms == (12.5, 80.0, 31.0)
    again = type(sc).model_validate(sc.model_dump(mode="json"))  # as a node reads it from run/meta
    assert again == sc
    (tmp_path / "traces" / "v2v.csv").write_text("12\nfast\n")
    with pytest.raises(ScenarioError, match=r"v2v.csv: line 2: not a number"):
        load_scenario(str(scenario))


def test_scenario_command_prints_a_chains_stationary_loss_and_burst(capsys):
    from coopcruise.tools.cli import main

    assert main(["scenario", "paper-emu-nonsymmetric", "--set",
                 'network.v2v.burst={"p_good_bad": 0.05, "p_bad_good": 0.25}']) == 0
    err = capsys.readouterr().err
    assert "network.v2v.burst: stationary loss 16.67%, mean burst 4 messages" in err
