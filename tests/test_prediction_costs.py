"""Prediction matrices against step-by-step recursion; the least-squares cost forms against
the direct evaluation of SPEC §2's psi over random instances."""

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from coopcruise.agents.costs import CostWeights, central_cost, neighbour_cost, own_cost, psi_value
from coopcruise.agents.prediction import build_predictor, shift_plan
from coopcruise.plant.dynamics import VehicleModel, zoh

seeds = st.integers(0, 2**31 - 1)


def _pred(rng, Np=8, Nu=3):
    m = VehicleModel(rng.uniform(-2, 1), rng.uniform(-1, 2.5), rng.uniform(0.3, 1.5))
    return build_predictor(zoh(m, 0.1), Np, Nu)


@given(seeds)
def test_stacked_prediction_equals_recursion(seed):
    rng = np.random.default_rng(seed)
    p = _pred(rng)
    x, u = rng.normal(size=2), rng.normal(size=p.Nu)
    U = p.inputs(u)
    xs, state = [], x
    for t in range(p.Np):
        state = p.Ad @ state + p.Bd * U[t]
        xs.append(state)
    assert np.allclose(p.trajectory(x, u), np.array(xs), atol=1e-12)
    assert np.all(U[p.Nu - 1 :] == u[-1])  # held after the control horizon


def test_shift_plan_reindexes_and_holds_the_tail():
    X = np.arange(10, dtype=float).reshape(5, 2)
    U = np.arange(5, dtype=float)
    Xs, Us = shift_plan(X, U, 2)
    assert np.array_equal(Xs[:3], X[2:]) and np.array_equal(Xs[3:], [X[-1], X[-1]])
    assert np.array_equal(Us, [2, 3, 4, 4, 4])


@given(seeds, st.integers(1, 30), st.integers(1, 12))
def test_a_shifted_plan_is_carried_on_at_constant_speed(seed, age, Np):
    """SPEC §2: past a plan's last state each added state is the one before advanced by a
    period at its speed, `[s + T v, v]` (the witness: that recursion, step by step), each
    added input repeats the last; what the plan holds is only re-indexed; what it predicts
    for now is the same carried state."""
    from coopcruise.agents.platoon import initial_plan, initial_state_now
    from coopcruise.agents.prediction import state_now

    rng = np.random.default_rng(seed)
    T = 0.1
    X, U = rng.normal(size=(Np, 2)), rng.normal(size=Np)
    Xs, Us = shift_plan(X, U, age, "constant_speed", T)
    full = X  # x(k'+1 ...), then on at constant speed
    while len(full) < age + Np:
        full = np.vstack([full, [full[-1][0] + T * full[-1][1], full[-1][1]]])
    assert np.allclose(Xs, full[age:age + Np], rtol=0, atol=1e-12)
    assert np.allclose(state_now(X, age, "constant_speed", T), full[age - 1], rtol=0, atol=1e-12)
    assert np.array_equal(Us, np.concatenate([U, np.full(age, U[-1])])[age:age + Np])
    held, _ = shift_plan(X, U, age)  # the earlier rule: the last state held
    assert np.array_equal(held, np.vstack([X, np.tile(X[-1], (age, 1))])[age:age + Np])
    x0 = rng.normal(size=2)
    p = build_predictor(zoh(VehicleModel(-1.0, -1.0, 1.0), T), Np, 1)
    Xi, Ui = initial_plan(p, x0, "constant_speed", T, age)
    path = [x0]
    for _ in range(age + Np):
        path.append(np.array([path[-1][0] + T * path[-1][1], path[-1][1]]))
    assert np.allclose(Xi, path[age + 1:], rtol=0, atol=1e-12) and not Ui.any()
    assert np.allclose(initial_state_now(x0, "constant_speed", T, age), path[age], rtol=0, atol=1e-12)
    assert np.array_equal(initial_plan(p, x0)[0], np.tile(x0, (Np, 1)))


@given(seeds, st.booleans(), st.sampled_from([0.0, 0.7]))
def test_own_cost_is_psi(seed, pinned, lam):
    rng = np.random.default_rng(seed)
    p = _pred(rng)
    w = CostWeights(Q=(rng.uniform(0.1, 2), rng.uniform(0.1, 2)), r=0.1, lam=lam)
    x = rng.normal(size=2)
    neigh = [(rng.uniform(0.5, 2), rng.normal(size=(p.Np, 2))) for _ in range(rng.integers(1, 4))]
    Xref = rng.normal(size=(p.Np, 2))
    g = 1.0 if pinned else 0.0
    cost = own_cost(p, x, neigh, g, Xref, w)
    for _ in range(3):
        u = rng.normal(size=p.Nu)
        direct = psi_value(p.trajectory(x, u), p.inputs(u), neigh, g, Xref, w)
        assert np.isclose(cost.value(u), direct, rtol=1e-10, atol=1e-10)


@given(seeds)
def test_neighbour_cost_is_psi_of_the_other_vehicle(seed):
    """kappa_r(u_i): psi_r with r's plan fixed and i's trajectory from u_i."""
    rng = np.random.default_rng(seed)
    p = _pred(rng)
    w = CostWeights(Q=(1.0, 1.0), r=0.1, lam=0.0)
    x_i = rng.normal(size=2)
    X_r, U_r = rng.normal(size=(p.Np, 2)), rng.normal(size=p.Np)
    others = [(1.3, rng.normal(size=(p.Np, 2)))]
    Xref = np.zeros((p.Np, 2))
    w_ri = 0.8
    rest = psi_value(X_r, U_r, others, 0.0, Xref, w)
    cost = neighbour_cost(p, x_i, w_ri, X_r, rest, w)
    u = rng.normal(size=p.Nu)
    direct = psi_value(X_r, U_r, others + [(w_ri, p.trajectory(x_i, u))], 0.0, Xref, w)
    assert np.isclose(cost.value(u), direct, rtol=1e-10)


@given(seeds, st.sampled_from([0.0, 0.4]))
def test_central_cost_is_psi_of_predicted_trajectories(seed, lam):
    rng = np.random.default_rng(seed)
    preds = [_pred(rng) for _ in range(4)]
    w = CostWeights(Q=(1.0, 0.5), r=0.1, lam=lam)
    xs = [rng.normal(size=2) for _ in preds]
    edges = {1: [(0, 1.0)], 2: [(1, 1.0), (0, 0.5)], 3: [(2, 2.0)], 0: []}
    Xref = rng.normal(size=(8, 2))
    z = rng.normal(size=4 * 3)
    traj = [p.trajectory(x, z[3 * k : 3 * k + 3]) for k, (p, x) in enumerate(zip(preds, xs))]
    for i in range(4):
        g = 1.0 if i == 0 else 0.0
        cost = central_cost(i, preds, xs, edges[i], g, Xref, w)
        direct = psi_value(traj[i], preds[i].inputs(z[3 * i : 3 * i + 3]), [(wj, traj[j]) for j, wj in edges[i]], g, Xref, w)
        assert np.isclose(cost.value(z), direct, rtol=1e-10)
