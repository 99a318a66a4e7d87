"""The controllers' statuses and certificates on hand-set disagreement points: a bargain
below its floor applies the decentralized solution, round-off counts as agreed, a
feasible bargain is certified by the independent KKT check."""

import numpy as np
import pytest

from coopcruise.agents.disagreement import update_beta
from coopcruise.agents.controllers import Memory, StepInputs, initial_plan_view, make_controller
from coopcruise.agents.certificate import CERTIFIED
from coopcruise.agents.platoon import build_platoon
from coopcruise.agents.qp import QuadProgram
from coopcruise.scenarios.load import load_scenario

from kkt import kkt_violation

I = 1  # a follower: its bargain at step 0 has its own term only (no partner's beta yet)


def _setup(kind="bargaining"):
    sc = load_scenario("paper-emu-nonsymmetric", [f"controller.kind={kind}"])
    pl = build_platoon(sc)
    plans = {j: initial_plan_view(pl, j, sc.vehicles[j].x0) for j in range(pl.n)}
    Np = sc.controller.Np
    inp = StepInputs(step=0, x=np.asarray(sc.vehicles[I].x0, dtype=float), plans=plans,
                     Xref=np.zeros((Np, 2)), xref_now=np.zeros(2))
    ctrl = make_controller(kind, pl, I, sc.controller)
    own, bounds = ctrl.own(inp), ctrl.bounds(I, inp.x)
    floor = QuadProgram([own], bounds).solve([own], bounds)
    assert floor.found
    return sc, pl, inp, ctrl, own, bounds, floor


def test_a_bargain_below_its_floor_applies_the_decentralized_solution():
    sc, pl, inp, ctrl, own, bounds, floor = _setup()
    beta = 0.5 * floor.objective
    d = ctrl.decide(inp, Memory(beta=beta, cost_scale=floor.objective))
    dec = make_controller("decentralized", pl, I, sc.controller).decide(inp, Memory())
    assert (d.status, d.certificate) == ("disagreement", "infeasible")
    assert d.detail.startswith("term 0:")
    # the decentralized optimum, found by the phase-one test's own-term QP: the same certified
    # optimum of the same strictly convex program, to round-off
    assert d.u == pytest.approx(dec.u, rel=1e-12) and np.allclose(d.plan_u, dec.plan_u, rtol=1e-12, atol=1e-14)
    assert d.kkt_residual <= CERTIFIED
    c = sc.controller  # beta < psi: the disagreement point moves by its rule (witnessed in test_network_and_beta)
    assert d.psi == pytest.approx(floor.objective, rel=1e-9)  # the cost of the decentralized optimum it applied
    assert d.beta == update_beta(beta, d.psi, c.mu, c.eps_rel, c.eps_abs, floor.objective) and d.beta > d.psi


def test_an_infeasibility_within_round_off_counts_as_agreed():
    sc, pl, inp, ctrl, own, bounds, floor = _setup()
    beta = floor.objective * (1 - 1e-12)  # below the floor by far less than feasibility_tol
    d = ctrl.decide(inp, Memory(beta=beta, cost_scale=floor.objective))
    assert (d.status, d.certificate) == ("agreed", "infeasible")


def test_a_feasible_bargain_is_agreed_and_certified():
    sc, pl, inp, ctrl, own, bounds, floor = _setup()
    beta = 2.0 * floor.objective
    d = ctrl.decide(inp, Memory(beta=beta, cost_scale=floor.objective))
    assert (d.status, d.certificate) == ("agreed", "optimal") and d.kkt_residual <= CERTIFIED
    z = d.plan_u[: sc.controller.Nu]
    assert kkt_violation([own], bounds, z, [1.0], np.array([beta])) <= CERTIFIED
    # one term: the bargain is the cost minimiser, the decentralized solution
    assert np.allclose(z, floor.z, rtol=0, atol=1e-9)
    c = sc.controller  # the disagreement point moves by its rule (witnessed in test_network_and_beta)
    assert d.psi == pytest.approx(floor.objective, rel=1e-9)  # one term: the cost minimiser's cost
    assert d.beta == update_beta(beta, d.psi, c.mu, c.eps_rel, c.eps_abs, floor.objective)


@pytest.mark.parametrize("kind", ["decentralized", "centralized"])
def test_the_baselines_are_certified(kind):
    sc, pl, inp, ctrl, own, bounds, floor = _setup(kind)
    states = {j: np.asarray(v.x0, dtype=float) for j, v in enumerate(sc.vehicles)}
    inp = StepInputs(inp.step, inp.x, inp.plans, inp.Xref, inp.xref_now, states)
    d = ctrl.decide(inp, Memory())
    assert (d.status, d.certificate) == ("baseline", "optimal") and d.kkt_residual <= CERTIFIED


def test_linear_consensus_claims_no_certificate():
    from coopcruise.plant.dynamics import VehicleModel

    sc, pl, inp, _, _, _, _ = _setup("linear-consensus")
    v = sc.vehicles[I]
    ctrl = make_controller("linear-consensus", pl, I, sc.controller, VehicleModel(v.a1, v.a2, v.b1))
    d = ctrl.decide(inp, Memory())
    assert (d.status, d.certificate, d.kkt_residual) == ("baseline", "none", None)
