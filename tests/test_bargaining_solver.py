"""The conic bargaining solve against independent witnesses: scipy SLSQP from several
starts on random feasible instances, and the analytic answer of a one-term problem."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.optimize import minimize

from coopcruise.agents.conic import BargainProgram
from coopcruise.agents.costs import Bounds, LsqCost
from coopcruise.agents.qp import QuadProgram


def random_instance(rng, n=4, K=3, lam=False, slack=(0.2, 2.0)):
    terms = []
    for k in range(K):
        R = rng.normal(size=(6, n))
        d = rng.normal(size=6)
        c = abs(rng.normal())
        if lam and k == 0:
            terms.append(LsqCost(R, d, c, rng.normal(size=(3, n)), rng.normal(size=3), 0.5))
        else:
            terms.append(LsqCost(R, d, c, np.zeros((0, n)), np.zeros(0), 0.0))
    G = np.vstack([np.eye(n), -np.eye(n), rng.normal(size=(2, n))])
    h = np.concatenate([np.full(2 * n, 1.0), np.full(2, 2.0)])
    bounds = Bounds(G, h)
    z_feas = np.zeros(n)  # inside the box and the two random rows (h = 2 > 0)
    betas = np.array([t.value(z_feas) for t in terms]) + rng.uniform(*slack, size=K)
    weights = rng.uniform(0.3, 1.0, size=K)
    return terms, weights, betas, bounds


def slsqp_best(terms, weights, betas, bounds, starts):
    def f(z):
        s = betas - np.array([t.value(z) for t in terms])
        return np.inf if np.any(s <= 0) else -float(weights @ np.log(s))

    cons = [
        {"type": "ineq", "fun": lambda z: bounds.h - bounds.G @ z},
        {"type": "ineq", "fun": lambda z: betas - np.array([t.value(z) for t in terms]) - 1e-12},
    ]
    best = None
    for z0 in starts:
        r = minimize(f, z0, method="SLSQP", constraints=cons, options={"ftol": 1e-14, "maxiter": 1000})
        if np.isfinite(r.fun) and (best is None or r.fun < best.fun):
            best = r
    return -best.fun


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
@given(st.integers(0, 2**31 - 1), st.booleans())
def test_conic_matches_slsqp_and_satisfies_constraints(seed, lam):
    rng = np.random.default_rng(seed)
    terms, weights, betas, bounds = random_instance(rng, lam=lam)
    res = BargainProgram(terms, weights, bounds).solve(terms, betas, bounds)
    assert res.found, res
    z = res.z
    kap = np.array([t.value(z) for t in terms])
    assert np.all(kap < betas)
    assert np.all(bounds.G @ z <= bounds.h + 1e-7)
    starts = [np.zeros(z.size)] + [rng.uniform(-0.05, 0.05, z.size) for _ in range(3)]
    ref = slsqp_best(terms, weights, betas, bounds, starts)
    # the conic optimum is never beaten; on smooth instances SLSQP reaches it (with the
    # L1 term the objective is not differentiable and SLSQP is no reliable witness)
    assert res.objective >= ref - 1e-6 * max(1.0, abs(ref))
    if not lam:
        assert abs(res.objective - ref) <= 1e-6 * max(1.0, abs(ref))


def test_one_term_bargain_is_the_cost_minimiser():
    """With one term, max log(beta - kappa) is attained where kappa is least: the QP."""
    rng = np.random.default_rng(3)
    terms, weights, betas, bounds = random_instance(rng, K=1)
    res = BargainProgram(terms, weights, bounds).solve(terms, betas, bounds)
    qp = QuadProgram(terms, bounds).solve(terms, bounds)
    assert res.found and qp.found
    assert np.allclose(res.z, qp.z, atol=1e-5)
    assert np.isclose(res.objective, weights[0] * np.log(betas[0] - qp.objective), rtol=1e-7)


def test_empty_domain_is_reported_infeasible():
    rng = np.random.default_rng(5)
    terms, weights, betas, bounds = random_instance(rng, K=2)
    floor = QuadProgram([terms[1]], bounds).solve([terms[1]], bounds).objective
    betas = betas.copy()
    betas[1] = 0.9 * floor  # below the least value term 1 can take
    res = BargainProgram(terms, weights, bounds).solve(terms, betas, bounds)
    assert res.status == "infeasible" and not res.found


@pytest.mark.parametrize("scale", [1e-12, 1.0, 1e8])
def test_scaling_leaves_the_solution_unchanged(scale):
    """Costs and betas scaled together by s (decisions by sqrt(s)): the same bargain."""
    rng = np.random.default_rng(11)
    terms, weights, betas, bounds = random_instance(rng)
    base = BargainProgram(terms, weights, bounds).solve(terms, betas, bounds)
    r = np.sqrt(scale)
    scaled = [LsqCost(t.R, t.d * r, t.c * scale, t.E, t.e, t.lam) for t in terms]
    b2 = Bounds(bounds.G, bounds.h * r)
    res = BargainProgram(scaled, weights, b2).solve(scaled, betas * scale, b2)
    assert res.found
    assert np.allclose(res.z / r, base.z, atol=1e-5)


def _capped_instance(rng, ill=1.0):
    """A random instance whose costs are tiny next to its bounds, so the bound cap is in
    play; `ill` < 1 squeezes one direction of every R (a long, thin log domain)."""
    terms, weights, betas, bounds = random_instance(rng, K=2)
    s = 1e-12
    squeeze = np.diag([ill] + [1.0] * (terms[0].R.shape[1] - 1))
    tiny = [LsqCost(t.R @ squeeze, t.d * np.sqrt(s), t.c * s, t.E, t.e, t.lam) for t in terms]
    betas = betas * s
    betas[1] *= rng.choice([0.05, 1.0])  # now and then below what term 1 can reach
    return tiny, weights, betas, bounds


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
@given(st.integers(0, 2**31 - 1), st.sampled_from([1.0, 1e-7]))
def test_the_bound_cap_test_is_sound(seed, ill):
    """Where the cap is declared inactive, solving without it gives the same answer."""
    from coopcruise.agents import conic

    rng = np.random.default_rng(seed)
    terms, weights, betas, bounds = _capped_instance(rng, ill)
    prog = BargainProgram(terms, weights, bounds)
    S = np.maximum(np.abs(betas), 1e-300)
    sigma = float(np.sqrt(np.max(S)))
    assert np.any(bounds.h / sigma > conic.BOUND_CAP)
    if not prog._cap_inactive(terms, betas, bounds, sigma):
        assert ill < 1.0  # only a thin domain reaches past the cap
        return
    values = prog._values(sigma, S)
    capped = prog._solve(terms, betas, bounds, sigma, S, values, conic.BOUND_CAP)
    free = prog._solve(terms, betas, bounds, sigma, S, values, np.inf)
    assert capped.status == free.status or "failed" in (capped.status, free.status)
    if capped.found and free.found:
        assert abs(capped.objective - free.objective) <= 1e-6 * max(1.0, abs(free.objective))


def test_a_domain_reaching_past_the_cap_is_solved_without_it():
    rng = np.random.default_rng(8)
    terms, weights, betas, bounds = _capped_instance(rng, ill=1e-9)
    prog = BargainProgram(terms, weights, bounds)
    sigma = float(np.sqrt(np.max(betas)))
    assert not prog._cap_inactive(terms, betas, bounds, sigma)


@pytest.mark.slow
def test_a_reused_program_answers_as_a_fresh_one_on_a_runs_instances():
    """Each step updates one Clarabel solver in place; on every bargaining instance of a
    run it must do as well as a solver built from scratch (an updated solver once stalled
    0.8 short of the optimum, in log units, and that iterate was taken)."""
    from coopcruise.scenarios.load import load_scenario
    from coopcruise.tools.bench import capture_instances

    sc = load_scenario("paper-sim-nonsymmetric", ["controller.Np=20", "duration_s=40"], None)
    programs = {}
    compared = 0
    for inst in capture_instances(sc):
        prog = programs.get(inst.key) or programs.setdefault(
            inst.key, BargainProgram(inst.terms, inst.weights, inst.bounds))
        reused = prog.solve(inst.terms, inst.betas, inst.bounds)
        fresh = BargainProgram(inst.terms, inst.weights, inst.bounds).solve(inst.terms, inst.betas, inst.bounds)
        if fresh.found:
            assert reused.found, (reused, fresh)
            assert reused.objective >= fresh.objective - 1e-6 * max(1.0, abs(fresh.objective))
            compared += 1
    assert compared > 1000
