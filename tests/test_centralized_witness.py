"""A second centralized MPC, written here from SPEC §1-§3 alone and solved by another solver
(DAQP through qpsolvers), run in closed loop on its own Tustin plant: on the 7-vehicle
non-symmetric preset it gives coopcruise's centralized run and its agreement time. So the
slow agreement of the centralized baseline there (docs/comparison.md) is the formulation's,
not the solver's."""

import numpy as np
import pytest
from scipy.linalg import expm

from coopcruise.bus.log.recorder import McapRecorder
from coopcruise.scenarios.load import load_scenario
from coopcruise.tools.metrics import compute_metrics
from coopcruise.tools.runlog import load_run
from coopcruise.tools.simulate import simulate

pytestmark = pytest.mark.slow


def _matrices(v, T):
    A = np.array([[0.0, 1.0], [v.a1, v.a2]])
    b = np.array([0.0, v.b1])
    aug = np.zeros((3, 3))
    aug[:2, :2], aug[:2, 2] = A, b
    E = expm(aug * T)  # zero-order hold: the controllers' model
    I = np.eye(2)
    tustin_x = np.linalg.solve(I - A * T / 2, I + A * T / 2)  # the plant
    tustin_u = np.linalg.solve(I - A * T / 2, b * T)
    return E[:2, :2], E[:2, 2], tustin_x, tustin_u


def _prediction(Ad, Bd, Np, Nu):
    """x(k+t), t = 1..Np, as `Phi x(k) + Gam m` over the Nu moves m (held after Nu)."""
    Phi = np.zeros((2 * Np, 2))
    Gam = np.zeros((2 * Np, Nu))
    M = np.zeros((Np, Nu))  # input at k+s from the moves
    for s in range(Np):
        M[s, min(s, Nu - 1)] = 1.0
    for t in range(1, Np + 1):
        Phi[2 * (t - 1): 2 * t] = np.linalg.matrix_power(Ad, t)
        for s in range(t):  # u(k+s) acts through Ad^(t-1-s) Bd
            Gam[2 * (t - 1): 2 * t] += np.outer(np.linalg.matrix_power(Ad, t - 1 - s) @ Bd, M[s])
    return Phi, Gam, M


def _central_qp(sc, preds, xs):
    """`min sum_i psi_i` over every vehicle's moves as `|R z - d|^2`, and the bounds `G z <= h`."""
    c, n = sc.controller, sc.n_vehicles
    Np, Nu = c.Np, c.Nu
    q = np.sqrt(np.tile(c.Q, Np))
    rows, rhs = [], []

    def block(i):
        R = np.zeros((2 * Np, n * Nu))
        R[:, i * Nu:(i + 1) * Nu] = preds[i][1]
        return R, preds[i][0] @ xs[i]

    for i in range(n):
        Ri, fi = block(i)
        for j, k in sc.graph.edges:
            if k == i:  # j is an in-neighbour of i: |x_i - x_j|^2_Q
                Rj, fj = block(j)
                rows.append(q[:, None] * (Ri - Rj))
                rhs.append(q * (fj - fi))
        if i == 0:  # the pinned leader against x_ref = 0 (the preset's cruise slot)
            rows.append(q[:, None] * Ri)
            rhs.append(-q * fi)
        Ru = np.zeros((Np, n * Nu))
        Ru[:, i * Nu:(i + 1) * Nu] = np.sqrt(c.r) * preds[i][2]
        rows.append(Ru)
        rhs.append(np.zeros(Np))
    G, h = [], []
    v_lo, v_hi = sc.speed_min - sc.cruise_speed, sc.speed_max - sc.cruise_speed
    for i in range(n):
        Phi, Gam, _ = preds[i]
        E = np.zeros((Nu, n * Nu))
        E[:, i * Nu:(i + 1) * Nu] = np.eye(Nu)
        S = np.zeros((Np, n * Nu))
        S[:, i * Nu:(i + 1) * Nu] = Gam[1::2]
        free_v = (Phi @ xs[i])[1::2]
        G += [E, -E, S, -S]
        h += [np.full(Nu, sc.u_max), np.full(Nu, sc.u_max), v_hi - free_v, free_v - v_lo]
    return np.vstack(rows), np.concatenate(rhs), np.vstack(G), np.concatenate(h)


def test_a_centralized_mpc_written_from_the_spec_gives_the_same_run_and_agreement_time(tmp_path):
    import qpsolvers

    sc = load_scenario("paper-sim-nonsymmetric", ["controller.kind=centralized"])
    c, T, n = sc.controller, sc.dt, sc.n_vehicles
    mats = [_matrices(v, T) for v in sc.vehicles]
    preds = [_prediction(Ad, Bd, c.Np, c.Nu) for Ad, Bd, _, _ in mats]
    x = np.array([v.x0 for v in sc.vehicles], dtype=float)
    traj = [x.copy()]
    for _ in range(sc.n_steps):
        R, d, G, h = _central_qp(sc, preds, x)
        z = qpsolvers.solve_qp(2 * R.T @ R, -2 * R.T @ d, G, h, solver="daqp")
        assert z is not None
        u = z[:: c.Nu]  # every vehicle's first move
        x = np.array([mats[i][2] @ x[i] + mats[i][3] * u[i] for i in range(n)])
        traj.append(x.copy())
    traj = np.array(traj)

    log = tmp_path / "central.mcap"
    with McapRecorder.to_path(log) as rec:
        simulate(sc, rec.write)
    run = load_run(log)
    assert np.abs(run.x - traj).max() <= 1e-6

    # the agreement time, from this run alone: the first time from which every edge (and the
    # leader against its reference) stays within Delta to the end
    errs = [np.linalg.norm(traj[:, 0], axis=1)] + [np.linalg.norm(traj[:, i] - traj[:, j], axis=1)
                                                  for j, i in sc.graph.edges]
    below = np.max(errs, axis=0) < c.agreement_delta
    k = len(below) - 1
    while k > 0 and below[k - 1]:
        k -= 1
    assert below[-1] and compute_metrics(run)["agreement_time_s"] == pytest.approx(k * T)
    assert k * T > 15.0  # slower than the bargain and the decentralized MPC (docs/comparison.md)
