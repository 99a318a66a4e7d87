"""Whole runs of `simulate`: the paper's results, determinism, and the log contract."""

import json

import numpy as np
import pytest
from mcap.reader import make_reader

from coopcruise.agents.costs import central_cost, own_cost, vehicle_bounds, stack_bounds
from coopcruise.agents.platoon import build_platoon, initial_plan
from coopcruise.agents.qp import QuadProgram
from coopcruise.bus.wire.messages import Plan, PlantState
from coopcruise.bus.log.recorder import read_log
from coopcruise.scenarios.load import load_scenario

from runs import run_log, run_metrics

PAPER = ["paper-sim-symmetric", "paper-sim-nonsymmetric", "paper-emu-symmetric", "paper-emu-nonsymmetric"]


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["bargaining", "centralized", "decentralized"])
@pytest.mark.parametrize("preset", PAPER)
def test_paper_presets_synchronize(preset, kind):
    m = run_metrics(preset, f"controller.kind={kind}")
    assert m["completed"] and not m["diverged"]
    assert m["sync_error_final"] < 0.05 * m["sync_error_initial"]
    assert m["synchronized"] and m["agreement_time_s"] is not None


@pytest.mark.slow
@pytest.mark.parametrize("preset", ["paper-sim-nonsymmetric", "paper-emu-nonsymmetric"])
def test_disagreement_points_converge_in_the_nonsymmetric_game(preset):
    m = run_metrics(preset, "controller.kind=bargaining")
    assert m["bargain_reached"] is True


@pytest.mark.slow
def test_nonbargaining_is_reported_as_no_agreement():
    """The vehicles settle at offsets the model cannot explain: no synchronization, no
    agreement. The disagreement points settle too (exact bargains move them smoothly),
    but at the positive costs the offsets leave, not near zero as in an agreement."""
    m = run_metrics("nonbargaining")
    assert m["completed"]
    assert m["synchronized"] is False and m["agreement_time_s"] is None
    assert m["beta_final_ratio"] > 1e-2
    agreed = run_metrics("paper-emu-nonsymmetric", "controller.kind=bargaining")
    assert agreed["beta_final_ratio"] < 1e-6


@pytest.mark.slow
def test_centralized_bargaining_and_linear_consensus_run_and_synchronize():
    for kind in ("centralized-bargaining", "linear-consensus"):
        m = run_metrics("paper-emu-symmetric", f"controller.kind={kind}")
        assert m["completed"] and m["synchronized"], (kind, m)


def _trajectory(path):
    states, plans = [], []
    for lm in read_log(path):
        if isinstance(lm.msg, PlantState):
            states.append(lm.msg.model_dump(exclude={"header": {"run_id", "t"}}))
        elif isinstance(lm.msg, Plan):
            p = lm.msg.model_dump(exclude={"solve_ms": True, "header": {"run_id"}})
            for u in p["used"]:
                u["topic"] = u["topic"].split("/", 2)[2]  # drop coopcruise/<run_id>/
            plans.append(p)
    return states, plans


def test_same_seed_same_run_with_a_lossy_jittery_network():
    net = ["duration_s=6", "network.v2v.delay_ms=30", "network.v2v.jitter_ms=20", "network.v2v.loss=0.1",
           "network.sensor.delay_ms=5", "network.sensor.jitter_ms=4", "network.actuation.delay_ms=20",
           "network.actuation.distribution=pareto", "network.actuation.jitter_ms=10"]
    a = _trajectory(run_log("paper-emu-nonsymmetric", *net, "seed=3"))
    b = _trajectory(run_log("paper-emu-nonsymmetric", *net, "seed=3", "name=again"))
    c = _trajectory(run_log("paper-emu-nonsymmetric", *net, "seed=4"))
    assert a == b
    assert a[0] != c[0]  # the seed reaches the network model
    assert len(a[0]) == 61 * 4


def test_network_delay_changes_the_run_and_is_logged():
    clean = _trajectory(run_log("paper-emu-nonsymmetric", "duration_s=3"))[0]
    late = run_log("paper-emu-nonsymmetric", "duration_s=3", "network.actuation.delay_ms=150")
    assert _trajectory(late)[0] != clean
    events = [lm.msg for lm in read_log(late) if lm.topic.endswith("/events")]
    assert events and all(abs(e.delay_ms - 150) < 1e-9 for e in events if e.link == "actuation")
    ticks = [lm.msg for lm in read_log(late) if lm.topic.endswith("plant/tick")]
    assert sum(len(t.late) for t in ticks) == 4 * 30  # every command misses its own tick


def test_centralized_total_cost_is_never_above_decentralized():
    """On the same state, the joint input of the decentralized solutions is one candidate
    of the centralized QP, so the QP's total cost cannot exceed its cost."""
    sc = load_scenario("paper-sim-nonsymmetric")
    pl = build_platoon(sc)
    rng = np.random.default_rng(0)
    Np = sc.controller.Np
    Xref = np.zeros((Np, 2))
    for _ in range(15):
        xs = [rng.normal(scale=2.0, size=2) for _ in range(pl.n)]
        plans = [initial_plan(p, x)[0] for p, x in zip(pl.predictors, xs)]
        terms = [central_cost(i, list(pl.predictors), xs, list(pl.in_edges[i]), pl.pinned[i], Xref, pl.weights)
                 for i in range(pl.n)]
        parts = [vehicle_bounds(pl.predictors[i], xs[i], pl.u_max, pl.v_lo, pl.v_hi) for i in range(pl.n)]
        central = QuadProgram(terms, stack_bounds(parts)).solve(terms, stack_bounds(parts))
        z_dec = []
        for i in range(pl.n):
            own = own_cost(pl.predictors[i], xs[i], [(w, plans[j]) for j, w in pl.in_edges[i]], pl.pinned[i], Xref, pl.weights)
            z_dec.append(QuadProgram([own], parts[i]).solve([own], parts[i]).z)
        z_dec = np.concatenate(z_dec)
        assert central.found
        assert central.objective <= sum(t.value(z_dec) for t in terms) + 1e-9


def test_log_follows_the_contract():
    path = run_log("paper-emu-nonsymmetric", "duration_s=1", "network.v2v.delay_ms=10")
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        chans = {c.topic: c for c in summary.channels.values()}
        schemas = summary.schemas
        by_topic = {}
        for schema, channel, message in reader.iter_messages():
            by_topic.setdefault(channel.topic, []).append(json.loads(message.data))
    run_id = next(iter(by_topic[next(t for t in by_topic if t.endswith("run/meta"))]))["header"]["run_id"]
    prefix = f"coopcruise/{run_id}/"
    assert all(t.startswith(prefix) for t in chans)
    for c in chans.values():
        assert c.message_encoding == "json" and schemas[c.schema_id].encoding == "jsonschema"
        json.loads(schemas[c.schema_id].data)  # a real JSON schema
    meta = by_topic[prefix + "run/meta"][0]
    assert {"scenario", "seed", "engine", "clock", "version"} <= set(meta)
    assert meta["scenario"]["vehicles"][0]["a1"] == -0.25 and meta["engine"] == "simulate"
    header = {"run_id", "sender", "seq", "step", "t"}
    for i in range(4):
        st = by_topic[f"{prefix}plant/{i}/state"]
        assert len(st) == 11 and {"header", "x", "u_applied", "speed", "gap"} <= set(st[0])
        assert header == set(st[0]["header"])
        cmd = by_topic[f"{prefix}vehicle/{i}/command"]
        assert len(cmd) == 10 and {"header", "u"} <= set(cmd[0])
        plan = by_topic[f"{prefix}vehicle/{i}/plan"]
        need = {"header", "x_measured", "plan_u", "plan_x", "beta", "psi", "status", "solve_ms", "used"}
        assert need <= set(plan[0]) and plan[0]["status"] in {"agreed", "disagreement", "fallback", "baseline"}
        assert plan[0]["header"]["sender"] == f"agent/{i}"
        # 'used' names the own measurement and, from step 1 on, the neighbours' plans
        assert {"topic": f"{prefix}plant/{i}/state", "sender": "plant", "seq": 0} in plan[0]["used"]
        if i > 0:
            assert any(u["topic"] == f"{prefix}vehicle/{i - 1}/plan" for u in plan[5]["used"])
    assert any(t.startswith(prefix + "net/") and t.endswith("/events") for t in by_topic)
