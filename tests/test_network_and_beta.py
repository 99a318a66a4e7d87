"""The network model (seeded, order-independent, shaped as configured) and the
disagreement-point update (SPEC §4, §5)."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from coopcruise.agents.disagreement import update_beta
from coopcruise.bus.engine.network import NetworkModel
from coopcruise.scenarios.load import load_scenario
from coopcruise.scenarios.schema import Link, Network


def test_delivery_is_a_function_of_the_message_not_of_call_order():
    net = NetworkModel(Network(v2v=Link(delay_ms=20, jitter_ms=10, loss=0.2)), seed=7)
    keys = [(s, r, 1, q) for s in range(3) for r in range(3) for q in range(30)]
    first = {k: net.deliver("v2v", *k) for k in keys}
    again = {k: net.deliver("v2v", *k) for k in reversed(keys)}
    assert first == again
    other = NetworkModel(net.network, seed=8)
    assert any(other.deliver("v2v", *k) != first[k] for k in keys)


def test_uniform_jitter_stays_in_its_band_and_loss_rate_is_met():
    net = NetworkModel(Network(sensor=Link(delay_ms=30, jitter_ms=5, loss=0.1)), seed=1)
    fates = [net.deliver("sensor", 10_000, 2, 3, q) for q in range(4000)]
    kept = [f.delay_s for f in fates if not f.dropped]
    assert 0.08 < 1 - len(kept) / len(fates) < 0.12
    assert min(kept) >= 0.025 - 1e-12 and max(kept) <= 0.035 + 1e-12
    assert abs(np.mean(kept) - 0.030) < 5e-4


def test_pareto_tail_is_heavier_than_normal():
    p = NetworkModel(Network(v2v=Link(delay_ms=10, jitter_ms=5, distribution="pareto")), seed=2)
    n = NetworkModel(Network(v2v=Link(delay_ms=10, jitter_ms=5, distribution="normal")), seed=2)
    dp = np.array([p.deliver("v2v", 0, 1, 0, q).delay_s for q in range(5000)])
    dn = np.array([n.deliver("v2v", 0, 1, 0, q).delay_s for q in range(5000)])
    assert dp.min() >= 0.010 - 1e-12  # the heavy tail only adds to the base delay
    assert np.percentile(dp, 99.9) - 0.010 > np.percentile(dn, 99.9) - 0.010


def test_ideal_link_delivers_at_once():
    net = NetworkModel(Network(), seed=0)
    f = net.deliver("actuation", 1, 10_000, 5, 9)
    assert not f.dropped and f.delay_s == 0.0


@given(st.floats(0, 1e3), st.floats(1e-6, 1e3), st.floats(0, 0.9), st.integers(1, 20))
def test_beta_approaches_psi_geometrically_from_above(psi, excess, mu, n):
    """n updates toward a fixed psi solve the recurrence beta_{k+1} - psi = (1 - mu)(beta_k - psi):
    beta_n - psi = (1 - mu)^n (beta_0 - psi), never below psi (the floor lies far below)."""
    beta = psi + excess
    for _ in range(n):
        beta = update_beta(beta, psi, mu, 1e-3, 1e-9)
        assert beta >= psi
    ulp = np.spacing(psi + excess)  # each update rounds to the floats about psi
    assert np.isclose(beta - psi, (1 - mu) ** n * excess, rtol=1e-9, atol=4 * (n + 1) * ulp)


@given(st.floats(0, 1e3), st.floats(1e-9, 1.0), st.floats(1e-12, 1e-6), st.floats(1e-12, 1e-3))
def test_beta_below_psi_jumps_above_it_by_the_least_margin_both_tolerances_allow(psi, short, eps_abs, eps_rel):
    """From below, the next bargain's interior is never empty: beta lands above psi by at
    least eps_abs and at least eps_rel |psi|, and by no more than the larger of the two."""
    new = update_beta(psi - short, psi, 0.5, eps_rel, eps_abs)
    margin, ulp = new - psi, 2 * np.spacing(new)  # new - psi, to the floats about psi
    assert margin > 0 and margin >= eps_abs - ulp and margin >= eps_rel * psi - ulp
    assert abs(margin - eps_abs) <= ulp or abs(margin - eps_rel * psi) <= ulp


@pytest.mark.slow
def test_a_long_run_keeps_beta_above_psi_and_every_decision_certified():
    """Seven minutes of the paper's platoon in agreement: psi and beta both tend to zero.
    Beta never comes closer to psi than BETA_FLOOR of the run's cost scale, so the bargain
    keeps a slack a float holds and every decision a finite certificate. (Beta used to
    reach 1e-308 after about six minutes, and the run ended on an undefined residual.)"""
    from coopcruise.agents.disagreement import BETA_FLOOR
    from coopcruise.bus.wire.messages import Plan
    from coopcruise.tools.simulate import simulate

    sc = load_scenario("paper-emu-nonsymmetric", ["duration_s=420"])
    plans = []
    summary = simulate(sc, lambda topic, msg: plans.append(msg) if isinstance(msg, Plan) else None)
    assert summary.reason == "completed" and len(plans) == 4 * sc.n_steps
    assert all(p.certificate in ("optimal", "infeasible") and np.isfinite(p.kkt_residual) for p in plans)
    assert min(p.beta for p in plans) < 1e-90 * plans[0].cost_scale  # psi and beta went that far down
    assert all(p.beta - p.psi >= 0.99 * BETA_FLOOR * p.cost_scale for p in plans)
