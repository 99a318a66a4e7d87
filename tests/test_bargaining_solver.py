"""The bargaining and QP solves against independent witnesses: the KKT conditions checked
by `kkt.py` (its own multipliers, no shared code), scipy SLSQP from several starts,
analytic answers (a one-term bargain is the QP; a cost's constant moves no optimum; two
costs whose sublevel sets are disjoint by a known margin), and instances harvested from
whole runs of the paper presets."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.optimize import minimize

from coopcruise.agents.conic import BargainProgram
from coopcruise.agents.costs import Bounds, LsqCost
from coopcruise.agents.certificate import CERTIFIED
from coopcruise.agents.exact import Costs, NashProduct, Outcome, finish
from coopcruise.agents.qp import QuadProgram

from kkt import kkt_violation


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
def test_bargain_is_certified_and_matches_slsqp(seed, lam):
    rng = np.random.default_rng(seed)
    terms, weights, betas, bounds = random_instance(rng, lam=lam)
    res = BargainProgram(terms, weights, bounds).solve(terms, betas, bounds)
    assert res.outcome is Outcome.OPTIMAL and res.residual <= CERTIFIED, res
    z = res.z
    assert np.all(np.array([t.value(z) for t in terms]) < betas)
    assert np.all(bounds.G @ z <= bounds.h + 1e-12)
    if not lam:
        assert kkt_violation(terms, bounds, z, weights, betas) <= CERTIFIED
    starts = [np.zeros(z.size)] + [rng.uniform(-0.05, 0.05, z.size) for _ in range(3)]
    ref = slsqp_best(terms, weights, betas, bounds, starts)
    # the certified optimum is never beaten; on smooth instances SLSQP reaches it (with the
    # L1 term the objective is not differentiable and SLSQP is no reliable witness)
    assert res.objective >= ref - 1e-9 * max(1.0, abs(ref))
    if not lam:
        assert abs(res.objective - ref) <= 1e-6 * max(1.0, abs(ref))


@given(st.integers(0, 2**31 - 1), st.booleans())
def test_clarabel_alone_lands_near_the_certified_bargain(seed, lam):
    """A second solver: Clarabel's interior point (to its own tolerance) is within 1e-6 of
    the certified optimum in the log objective, and never above it."""
    rng = np.random.default_rng(seed)
    terms, weights, betas, bounds = random_instance(rng, lam=lam)
    prog = BargainProgram(terms, weights, bounds)
    res = prog.solve(terms, betas, bounds)
    z, how = prog.clarabel_point(terms, betas, bounds)
    assert res.found and z is not None and how == "solved"
    kap = np.array([t.value(z) for t in terms])
    assert np.all(kap < betas)
    other = float(weights @ np.log(betas - kap))
    assert res.objective - 1e-6 * max(1.0, abs(res.objective)) <= other <= res.objective + 1e-12


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
@given(st.integers(0, 2**31 - 1), st.sampled_from([1.0, 1e-6, 1e-12]))
def test_a_warm_start_anywhere_in_the_domain_gives_the_same_bargain(seed, scale):
    """Where the finish starts (the shifted plan, the centre, Clarabel's point) changes
    no answer, at any scale of the costs."""
    rng = np.random.default_rng(seed)
    terms, weights, betas, bounds = random_instance(rng)
    r = np.sqrt(scale)
    terms = [LsqCost(t.R, t.d * r, t.c * scale, t.E, t.e, t.lam) for t in terms]
    bounds = Bounds(bounds.G, bounds.h * r)
    betas = betas * scale
    prog = BargainProgram(terms, weights, bounds)
    cold = prog.solve(terms, betas, bounds)
    warm = prog.solve(terms, betas, bounds, warm=rng.uniform(-0.2, 0.2, cold.z.size) * r)
    assert cold.found and warm.found
    assert np.allclose(warm.z, cold.z, rtol=0, atol=1e-7 * r)
    assert kkt_violation(terms, bounds, warm.z, weights, betas) <= CERTIFIED


def test_one_term_bargain_is_the_cost_minimiser():
    """With one term, max log(beta - kappa) is attained where kappa is least: the QP."""
    rng = np.random.default_rng(3)
    terms, weights, betas, bounds = random_instance(rng, K=1)
    res = BargainProgram(terms, weights, bounds).solve(terms, betas, bounds)
    qp = QuadProgram(terms, bounds).solve(terms, bounds)
    assert res.found and qp.found
    assert np.allclose(res.z, qp.z, rtol=0, atol=1e-9)
    assert np.isclose(res.objective, weights[0] * np.log(betas[0] - qp.objective), rtol=1e-12)


@pytest.mark.parametrize("margin", [0.9, 1 - 1e-6])
def test_a_bargain_below_one_costs_floor_is_certified_infeasible(margin):
    """beta_1 below the least value kappa_1 can take over the bounds, by a known margin:
    INFEASIBLE with the exact test naming term 1, never a failure."""
    rng = np.random.default_rng(5)
    terms, weights, betas, bounds = random_instance(rng, K=2)
    floor = QuadProgram([terms[1]], bounds).solve([terms[1]], bounds).objective
    betas = betas.copy()
    betas[1] = margin * floor
    res = BargainProgram(terms, weights, bounds).solve(terms, betas, bounds)
    assert res.outcome is Outcome.INFEASIBLE and not res.found, res
    assert res.detail.startswith("term 1:")


@pytest.mark.parametrize("ratio, expect", [(0.95, Outcome.INFEASIBLE), (1.05, Outcome.OPTIMAL)])
def test_two_costs_each_feasible_alone_but_not_together(ratio, expect):
    """kappa_0 = |z - a|^2, kappa_1 = |z + a|^2, beta = ratio |a|^2 each: each alone can get
    below its beta (at +-a, cost 0), both together exactly when ratio > 1 (at best z = 0,
    where both equal |a|^2; weights 1/2 give min (kappa_0 + kappa_1)/2 = |a|^2)."""
    n = 3
    a = np.array([1.0, -2.0, 0.5])
    I = np.eye(n)
    terms = [LsqCost(I, -a, 0.0, np.zeros((0, n)), np.zeros(0), 0.0),
             LsqCost(I, a, 0.0, np.zeros((0, n)), np.zeros(0), 0.0)]
    bounds = Bounds(np.vstack([I, -I]), np.full(2 * n, 10.0))
    betas = np.full(2, ratio * float(a @ a))
    res = BargainProgram(terms, np.ones(2), bounds).solve(terms, betas, bounds)
    assert res.outcome is expect, res
    if expect is Outcome.OPTIMAL:
        assert np.allclose(res.z, 0.0, atol=1e-12)
    else:
        assert res.detail.startswith("weights")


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
    assert res.found and res.residual <= CERTIFIED
    assert np.allclose(res.z / r, base.z, rtol=0, atol=1e-9)


def test_tiny_costs_far_inside_wide_bounds_are_solved_exactly():
    """Costs of 1e-12 with |u| <= 30 (the late steps of a run): the bounds are 1e7 times
    the domain, which stalls an interior-point method; the answer is the unconstrained
    bargain, certified."""
    rng = np.random.default_rng(8)
    terms, weights, betas, bounds = random_instance(rng, K=2)
    s = 1e-12
    tiny = [LsqCost(t.R, t.d * np.sqrt(s), t.c * s, t.E, t.e, t.lam) for t in terms]
    wide = Bounds(bounds.G, bounds.h * 30.0)
    res = BargainProgram(tiny, weights, wide).solve(tiny, betas * s, wide)
    assert res.found and kkt_violation(tiny, wide, res.z, weights, betas * s) <= CERTIFIED


def _qp_instance(rng, n=5, shift=None):
    """Two least-squares costs with a binding box `|z - shift| <= 0.1`, posed in z: the
    same problem as at shift 0, moved. A large shift gives a cost whose value at z = 0
    (the constant qpsolvers leaves out) dwarfs its optimum, as a free response that the
    inputs cancel does at step 0 of paper-emu-nonsymmetric (1.7e7 against 287)."""
    v = np.zeros(n) if shift is None else shift
    terms = []
    for _ in range(2):
        R = rng.normal(size=(12, n))
        d = 3.0 * rng.normal(size=12)
        terms.append(LsqCost(R, d - R @ v, 0.0, np.zeros((0, n)), np.zeros(0), 0.0))
    G = np.vstack([np.eye(n), -np.eye(n)])
    bounds = Bounds(G, np.full(2 * n, 0.1) + G @ v)
    return terms, bounds


def test_a_qp_whose_constant_dwarfs_its_optimum_is_exact():
    """Moved by v (|v| ~ 1e3, the cost at z = 0 is 1e7 times its optimum), the
    minimiser moves by v, to round-off."""
    v = np.array([800.0, -1200.0, 500.0, 900.0, -700.0])
    base_terms, base_bounds = _qp_instance(np.random.default_rng(2))
    far_terms, far_bounds = _qp_instance(np.random.default_rng(2), shift=v)
    base = QuadProgram(base_terms, base_bounds).solve(base_terms, base_bounds)
    far = QuadProgram(far_terms, far_bounds).solve(far_terms, far_bounds)
    assert base.found and far.found
    at_zero = sum(t.value(np.zeros(5)) for t in far_terms)
    assert at_zero > 1e5 * far.objective
    assert np.any(np.isclose(np.abs(base.z), 0.1))  # a bound binds
    assert np.allclose(far.z - v, base.z, rtol=0, atol=1e-9)
    assert abs(far.objective - base.objective) <= 1e-9 * base.objective
    assert kkt_violation(far_terms, far_bounds, far.z) <= CERTIFIED


@given(st.integers(0, 2**31 - 1))
def test_qp_is_certified_and_no_feasible_point_does_better(seed):
    rng = np.random.default_rng(seed)
    v = rng.choice([0.0, 1e3]) * rng.normal(size=5)
    terms, bounds = _qp_instance(rng, shift=v)
    res = QuadProgram(terms, bounds).solve(terms, bounds)
    assert res.found and res.residual <= CERTIFIED
    assert kkt_violation(terms, bounds, res.z) <= CERTIFIED
    for _ in range(20):  # feasible perturbations never lower the cost
        z = v + np.clip(res.z - v + rng.normal(scale=1e-3, size=res.z.size), -0.1, 0.1)
        assert sum(t.value(z) for t in terms) >= res.objective * (1 - 1e-12)


@given(st.floats(0.02, 0.98), st.floats(0.1, 10.0), st.floats(0.0, 3.0))
def test_the_two_term_search_closes_in_on_the_top_of_a_concave_g(top, curve, kink):
    """`_Bracket` on `g(t) = -curve (t - top)^2 - kink |t - top|` (smooth, or with a kink at
    its top, as the phase-one g can have): every trial strictly inside the bracket, the
    ends' slopes keep their signs, and the top is found to 1e-6 within 60 trials."""
    from coopcruise.agents.conic import _Bracket

    def g(t):
        return -curve * (t - top) ** 2 - kink * abs(t - top), -2 * curve * (t - top) - kink * np.sign(t - top)

    search = _Bracket((0.0, *g(0.0)), (1.0, *g(1.0)))
    for _ in range(60):
        t = search.next()
        assert search.lo[0] < t < search.hi[0]
        search.add(t, *g(t))
        assert search.lo[2] > 0 >= search.hi[2]
        if search.hi[0] - search.lo[0] <= 1e-6 or abs(t - top) <= 1e-6:
            break
    assert min(abs(search.lo[0] - top), abs(search.hi[0] - top), abs(t - top)) <= 1e-6


def _ill_conditioned_qp(rng, decades: float, n=5):
    """Two least-squares costs whose R have singular values from 1 to 10^-decades, in
    bounds that never bind: the optimum is the centre."""
    terms = []
    for _ in range(2):
        U = np.linalg.qr(rng.normal(size=(12, n)))[0]
        V = np.linalg.qr(rng.normal(size=(n, n)))[0]
        R = (U * np.logspace(0, -decades, n)) @ V.T
        terms.append(LsqCost(R, 3.0 * rng.normal(size=12), 0.0, np.zeros((0, n)), np.zeros(0), 0.0))
    G = np.vstack([np.eye(n), -np.eye(n)])
    return terms, Bounds(G, np.full(2 * n, 1e30))


def _stacked_minimum(terms) -> float:
    """The minimum of the costs' sum by least squares on their stacked, unreduced rows."""
    z = np.linalg.lstsq(np.vstack([t.R for t in terms]), -np.concatenate([t.d for t in terms]), rcond=None)[0]
    return sum(t.value(z) for t in terms)


@given(st.integers(0, 2**31 - 1), st.floats(0.0, 12.0))
def test_an_ill_conditioned_centre_is_certified_and_minimal(seed, decades):
    """The centre from the refined normal equations, against least squares on the
    unreduced rows: certified, and the same minimum up to round-off of the conditioning
    (1e-11 relative at a condition of 1e12)."""
    terms, bounds = _ill_conditioned_qp(np.random.default_rng(seed), decades)
    res = QuadProgram(terms, bounds).solve(terms, bounds)
    assert res.found and res.residual <= CERTIFIED
    best = _stacked_minimum(terms)
    assert abs(res.objective - best) <= 1e-10 * best


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
@given(st.integers(0, 2**31 - 1), st.floats(0.0, 8.0), st.sampled_from([(30,), (2, 3)]), st.booleans())
def test_a_bargain_whose_rows_zero_at_once_is_their_least_squares_point(seed, decades, rows, binding):
    """Where the costs' reduced rows are square (one cost of any rows, or several with n
    rows in all), the finish solves them once instead of Newton. Its answer against least
    squares on the unreduced rows, a second method: inside the bounds every cost is at
    its least there, at any conditioning; where a bound binds the answer is the QP's.
    Certified either way, and a warm start anywhere in the domain changes nothing."""
    rng = np.random.default_rng(seed)
    n = 5
    terms = []
    for p in rows:
        if p >= n:  # singular values from 1 to 10^-decades
            U, V = np.linalg.qr(rng.normal(size=(p, n)))[0], np.linalg.qr(rng.normal(size=(n, n)))[0]
            R = (U * np.logspace(0, -decades, n)) @ V.T
        else:
            R = rng.normal(size=(p, n))
        terms.append(LsqCost(R, 3.0 * rng.normal(size=p), abs(rng.normal()), np.zeros((0, n)), np.zeros(0), 0.0))
    R_all, d_all = np.vstack([t.R for t in terms]), np.concatenate([t.d for t in terms])
    z_ls = np.linalg.lstsq(R_all, -d_all, rcond=None)[0]
    G = np.vstack([np.eye(n), -np.eye(n)])
    half = 0.5 * float(np.abs(z_ls).max()) if binding else 2.0 * float(np.abs(z_ls).max()) + 1.0
    bounds = Bounds(G, np.full(2 * n, half))
    z_in = np.clip(z_ls + rng.uniform(-0.5, 0.5, n), -half, half)  # inside the bounds, off the optimum
    betas = np.array([t.value(z_in) for t in terms]) + rng.uniform(0.2, 2.0, size=len(terms))
    weights = rng.uniform(0.3, 1.0, size=len(terms))
    prog = BargainProgram(terms, weights, bounds)
    res = prog.solve(terms, betas, bounds)
    assert res.outcome is Outcome.OPTIMAL and res.residual <= CERTIFIED, res
    assert np.all(bounds.G @ res.z <= bounds.h * (1 + 1e-12))
    if binding:
        if len(terms) == 1:  # one cost: its bargain is its QP
            qp = QuadProgram(terms, bounds).solve(terms, bounds)
            assert abs(terms[0].value(res.z) - qp.objective) <= 1e-10 * max(qp.objective, 1.0)
    else:
        for t in terms:  # equal to within the round-off of evaluating |R z + d|^2 at z
            best, r = t.value(z_ls), t.R @ z_ls + t.d
            round_off = 2e-15 * float(np.abs(r) @ (np.abs(t.R) @ np.abs(z_ls) + np.abs(t.d)))
            assert abs(t.value(res.z) - best) <= 1e-12 * max(best, 1.0) + round_off
        # and it took the one solve, not Newton's iterations
        L = prog.L
        nash = NashProduct(Costs(L, terms), weights, betas)
        fin = finish(nash, L, L.b(terms, bounds), L.lift(terms, z_in))
        assert fin.converged and fin.iterations == 1 and not fin.active
    warm = prog.solve(terms, betas, bounds, warm=z_in)
    assert warm.outcome is Outcome.OPTIMAL
    assert abs(warm.objective - res.objective) <= 1e-10 * max(abs(res.objective), 1.0)


def test_a_centre_the_certificate_rejects_is_redone_by_least_squares(monkeypatch):
    """Where the refined normal equations' centre does not certify (here: moved off the
    optimum), the QP takes least squares' centre, not the solver."""
    from coopcruise.agents import exact

    terms, bounds = _ill_conditioned_qp(np.random.default_rng(7), 2.0)
    true_centre = exact.Costs.centre

    def off(self, weights, exact=True, refine=False):
        z = true_centre(self, weights, exact, refine)
        return z if exact else z + 1e-3
    monkeypatch.setattr(exact.Costs, "centre", off)
    res = QuadProgram(terms, bounds).solve(terms, bounds)
    assert res.found and res.detail == "least squares" and res.residual <= CERTIFIED
    best = _stacked_minimum(terms)
    assert abs(res.objective - best) <= 1e-12 * best


# -- instances harvested from whole runs ---------------------------------------------

PAPER = ["paper-sim-symmetric", "paper-sim-nonsymmetric", "paper-emu-symmetric", "paper-emu-nonsymmetric"]


def harvest(preset: str, kind: str):
    """Every program the agents of a whole run posed, with what they answered:
    `(kind, terms, weights, betas, bounds, result)`."""
    from coopcruise.scenarios.load import load_scenario
    from coopcruise.tools.simulate import simulate

    sc = load_scenario(preset, [f"controller.kind={kind}"], None)
    found = []

    def hook(agent):
        ctrl = agent.controller
        qp, bargain = ctrl._solve_qp, ctrl._solve_bargain

        def spy_qp(key, terms, bounds, warm=None):
            r = qp(key, terms, bounds, warm)
            found.append(("qp", terms, None, None, bounds, r))
            return r

        def spy_bargain(key, terms, weights, betas, bounds, warm=None):
            r = bargain(key, terms, weights, betas, bounds, warm)
            found.append(("bargain", terms, np.asarray(weights), np.asarray(betas), bounds, r))
            return r

        ctrl._solve_qp, ctrl._solve_bargain = spy_qp, spy_bargain

    simulate(sc, lambda topic, msg: None, agent_hook=hook)
    return found


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["bargaining", "centralized"])
@pytest.mark.parametrize("preset", PAPER)
def test_every_solve_of_a_whole_run_is_certified(preset, kind):
    """Each decision of a 60 s run (the late steps, where costs are 1e-9 of their start,
    included) passes the independent KKT check, or is an infeasible bargain whose
    certificate the exact test reproduces; none fails."""
    found = harvest(preset, kind)
    counts = {"qp": 0, "bargain": 0, "infeasible": 0}
    tiny = 0
    for what, terms, weights, betas, bounds, r in found:
        assert r.outcome is not Outcome.FAILED, (what, r.detail)
        if r.outcome is Outcome.INFEASIBLE:
            k = int(r.detail.split(":")[0].split()[1]) if r.detail.startswith("term") else None
            if k is not None:  # re-derive the floor of term k with a separate program
                floor = QuadProgram([terms[k]], bounds).solve([terms[k]], bounds)
                assert floor.found and betas[k] <= floor.objective * (1 + 1e-9)
            counts["infeasible"] += 1
            continue
        assert r.residual <= CERTIFIED
        assert kkt_violation(terms, bounds, r.z, weights, betas) <= CERTIFIED, (what, len(terms))
        counts[what] += 1
        if what == "bargain" and betas.max() < 1e-6:
            tiny += 1
    if kind == "bargaining":
        assert counts["bargain"] > 1000 and tiny > 0, counts
    else:
        assert counts["qp"] >= 600, counts


@pytest.mark.parametrize("scale", [1e-120, 1e-250, 1e-305])
def test_costs_near_the_floating_point_floor_never_crash(scale):
    """A long run drives costs towards the smallest doubles: the solve still answers (a
    failure there is a fallback, never an exception), and is exact while the numbers it
    needs stay representable."""
    rng = np.random.default_rng(4)
    terms, weights, betas, bounds = random_instance(rng, K=2)
    r = np.sqrt(scale)
    tiny = [LsqCost(t.R, t.d * r, t.c * scale, t.E, t.e, t.lam) for t in terms]
    b2 = Bounds(bounds.G, bounds.h * r)
    res = BargainProgram(tiny, weights, b2).solve(tiny, betas * scale, b2)
    qp = QuadProgram(tiny, b2).solve(tiny, b2)
    assert res.outcome in set(Outcome) and qp.outcome in set(Outcome)
    if scale >= 1e-120:
        assert res.found and qp.found


def test_an_infeasible_qp_says_why_in_its_result_and_warns_nobody():
    """Bounds no point meets (z <= -1 and z >= 1): the solver's status is the result's
    detail, and qpsolvers' warning of it does not reach stderr (a rejoined agent far from
    its last plan printed it on every such step)."""
    import warnings

    rng = np.random.default_rng(7)
    terms, _w, _b, bounds = random_instance(rng, K=1)
    n = bounds.G.shape[1]
    bad = Bounds(bounds.G[: 2 * n], np.full(2 * n, -1.0))
    with warnings.catch_warnings(record=True) as said:
        warnings.simplefilter("always")
        res = QuadProgram(terms, bad).solve(terms, bad)
    assert not res.found and "Infeasible" in res.detail, res.detail
    assert [str(w.message) for w in said] == []


def test_a_vehicle_standing_at_its_speed_bound_gets_a_certified_decision():
    """The degenerate vertex of a vehicle at standstill that wants to go back: its speed
    over a 30-step horizon, `v(t) = 0.1 (u_1 + ... + u_min(t,4)) + 0.1 (t - 4)^+ u_5` (inputs
    held after Nu = 5), must stay >= 0, so 30 rows are tight at the optimum u = 0 with only
    5 moves to share them. The optimum is u = 0 (the first row makes u_1 >= 0, the cost pulls
    it down to 0; then u_2, ... in turn): the decision is that, certified (it fell back,
    uncertified, before). The independent KKT check has nothing to measure a row of zero
    size against, so feasibility is checked here absolutely."""
    rows = [[0.1] * min(t, 4) + [0.0] * (4 - min(t, 4)) + [0.1 * max(t - 4, 0)] for t in range(1, 31)]
    G = np.vstack([-np.array(rows), np.eye(5), -np.eye(5)])
    bounds = Bounds(G, np.concatenate([np.zeros(30), np.full(10, 30.0)]))
    terms = [LsqCost(np.eye(5), np.ones(5), 0.0, np.zeros((0, 5)), np.zeros(0), 0.0)]  # min |u + 1|^2
    res = QuadProgram(terms, bounds).solve(terms, bounds)
    assert res.found and res.residual <= CERTIFIED
    assert np.allclose(res.z, 0.0, atol=1e-12) and res.objective == pytest.approx(5.0, rel=1e-12)
    assert (bounds.G @ res.z <= bounds.h + 1e-12).all()


@given(st.integers(8, 40), st.integers(2, 6), st.floats(0.05, 0.2),
       st.lists(st.floats(-2.0, -0.01), min_size=6, max_size=6))
def test_every_vehicle_standing_at_its_speed_bound_gets_the_other_solvers_decision_certified(Np, Nu, dt, want):
    """Standstill, as above, over random horizons, move counts, periods and wishes to go
    back: far more rows tight than moves, and round-off of the active set's steps that
    differs from machine to machine. Each decision is certified and is the one a second
    solver (DAQP, a dual active-set method) finds."""
    import qpsolvers

    rows = [[dt] * min(t, Nu - 1) + [0.0] * (Nu - 1 - min(t, Nu - 1)) + [dt * max(t - Nu + 1, 0)]
            for t in range(1, Np + 1)]
    G = np.vstack([-np.array(rows), np.eye(Nu), -np.eye(Nu)])
    h = np.concatenate([np.zeros(Np), np.full(2 * Nu, 30.0)])
    c = np.asarray(want[:Nu])
    terms = [LsqCost(np.eye(Nu), -c, 0.0, np.zeros((0, Nu)), np.zeros(0), 0.0)]  # min |u - c|^2
    res = QuadProgram(terms, Bounds(G, h)).solve(terms, Bounds(G, h))
    other = qpsolvers.solve_qp(2 * np.eye(Nu), -2 * c, G, h, solver="daqp")
    assert res.found and res.residual <= CERTIFIED
    assert np.allclose(res.z, other, atol=1e-9)
    assert (G @ res.z <= h + 1e-12).all()


def test_the_finish_solves_as_numpys_public_solve_bit_for_bit():
    """`exact._lin_solve` calls the kernel behind np.linalg.solve without its checks: the
    same numbers, over random systems of the finish's sizes; a singular one gives no
    finite step where np.linalg.solve raises."""
    from coopcruise.agents.exact import _lin_solve

    rng = np.random.default_rng(7)
    for _ in range(300):
        n = int(rng.integers(1, 31))
        a, b = rng.standard_normal((n, n)), rng.standard_normal(n)
        assert np.array_equal(_lin_solve(a, b), np.linalg.solve(a, b))
    singular = np.array([[1.0, 2.0], [2.0, 4.0]])
    with pytest.raises(np.linalg.LinAlgError):
        np.linalg.solve(singular, np.ones(2))
    with np.errstate(invalid="ignore"):
        assert not np.all(np.isfinite(_lin_solve(singular, np.ones(2))))
