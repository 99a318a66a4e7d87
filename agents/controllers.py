"""The five controllers of SPEC §3 behind one interface.

A controller belongs to one vehicle i. Each step it gets `StepInputs` (its measured state,
the latest plans of the vehicles it reads, already shifted to this step, the state
estimates of every vehicle for the centralized kinds, the leader's reference) and the
`Memory` it returned last time, and returns a `Decision`: the input to apply, the plan
(inputs and states over the horizon), its disagreement point after the update, its
realised cost psi_i and a status. With the solve time the node measures around it, the
decision is what goes on the bus.

Choices the paper leaves open, made here and in docs/design.md:
* Before a vehicle's first plan arrives, others assume its initial state carried on at its
  speed (`controller.plan_tail`; held under "hold")
  (`platoon.initial_plan`). A vehicle whose beta is not yet known (no message yet) is left
  out of the bargain, so at step 0 each vehicle bargains with itself only.
* At the first step beta(0) = (1 + rho) psi_i(u_dec) + eps_abs with u_dec the
  decentralized solution, unless the scenario gives beta0. The run's cost scale is
  max(psi_i(u_dec), eps_abs).
* Infeasible bargain: the decentralized solution is applied; if it violates no
  `kappa_r < beta_r` by more than `feasibility_tol` times the cost scale the step is
  `agreed` (round-off near convergence), else `disagreement`.
* Solver failure: the previous plan, shifted, is applied (`fallback`).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field, replace
from typing import Mapping

import numpy as np

from ..scenarios.schema import CONTROLLER_KINDS, Controller as ControllerConfig
from .conic import BargainProgram
from .costs import (
    Bounds,
    LsqCost,
    central_cost,
    neighbour_cost,
    own_cost,
    psi_value,
    stack_bounds,
    vehicle_bounds,
)
from .exact import Outcome
from .disagreement import initial_beta, update_beta
from .platoon import Platoon, initial_plan, initial_state_now
from .prediction import shift_plan, state_now
from .qp import QPResult, QuadProgram


@dataclass(frozen=True)
class PlanView:
    """Another vehicle's latest plan as seen by this agent, shifted to the current step.
    `seq = -1` marks the assumed initial plan (no message yet)."""

    sender: int
    seq: int
    step: int
    age: int
    X: np.ndarray  # (Np, 2) states x(k+1 .. k+Np)
    U: np.ndarray  # (Np,) inputs u(k .. k+Np-1)
    beta: float | None
    x_now: np.ndarray  # its estimate of the sender's state at this step


@dataclass(frozen=True)
class StepInputs:
    step: int
    x: np.ndarray
    plans: Mapping[int, PlanView]  # includes the agent's own previous plan
    Xref: np.ndarray  # (Np, 2) reference over the horizon
    xref_now: np.ndarray
    states: Mapping[int, np.ndarray] = field(default_factory=dict)  # centralized kinds


@dataclass(frozen=True)
class Memory:
    """What one agent carries between steps."""

    beta: float | None = None
    betas: tuple[float, ...] | None = None  # centralized-bargaining: every vehicle's
    plan_u: np.ndarray | None = None
    plan_x: np.ndarray | None = None
    plan_step: int = -1
    cost_scale: float | None = None


@dataclass(frozen=True)
class Decision:
    u: float
    plan_u: np.ndarray
    plan_x: np.ndarray
    beta: float | None
    psi: float
    status: str
    solve_ms: float
    memory: Memory
    certificate: str = "none"  # "optimal" | "infeasible" | "none" (see Certified)
    kkt_residual: float | None = None
    detail: str = ""
    left_out: tuple[int, ...] = ()  # partners whose plan was too old to bargain with


@dataclass(frozen=True)
class Certified:
    """The free moves a step applies and what shows they are right: `optimal` (the
    program's KKT residual), `infeasible` (the bargain's domain is empty, `detail` says
    why; the residual is the applied decentralized solution's), or `none` with `z` None
    (a solver failed with neither: the step falls back)."""

    status: str
    z: np.ndarray | None
    certificate: str
    residual: float | None
    detail: str = ""


def initial_plan_view(platoon: Platoon, j: int, x0: np.ndarray, tail: str = "hold", dt: float = 0.0,
                      step: int = 0) -> PlanView:
    X, U = initial_plan(platoon.predictors[j], x0, tail, dt, step)
    return PlanView(j, -1, -1, 1, X, U, None, initial_state_now(x0, tail, dt, step))


def plan_view(sender: int, seq: int, plan_step: int, step: int, plan_x, plan_u, beta, tail: str = "hold",
              dt: float = 0.0) -> PlanView:
    """A received plan re-indexed to `step` (it predicts from `plan_step + 1`; its horizon
    filled by `tail`, SPEC §2)."""
    age = step - plan_step
    if isinstance(plan_x, list):  # a message's (s, v) pairs: flattened without a nested-sequence walk
        px = np.fromiter(itertools.chain.from_iterable(plan_x), float, 2 * len(plan_x)).reshape(-1, 2)
    else:
        px = np.asarray(plan_x, dtype=float).reshape(-1, 2)
    pu = np.asarray(plan_u, dtype=float)
    X, U = shift_plan(px, pu, age, tail, dt)
    x_now = state_now(px, age, tail, dt)
    return PlanView(sender, seq, plan_step, age, X, U, beta, x_now)


class BaseController:
    kind = "base"

    def __init__(self, platoon: Platoon, i: int, config: ControllerConfig):
        self.platoon = platoon
        self.i = i
        self.cfg = config
        self.pred = platoon.predictors[i]
        self._qp: dict[tuple, QuadProgram] = {}
        self._bargain: dict[tuple, BargainProgram] = {}

    # -- shared pieces -------------------------------------------------------------
    def _neighbours(self, i: int, plans: Mapping[int, PlanView], skip: int | None = None):
        return [(w, plans[j].X) for j, w in self.platoon.in_edges[i] if j != skip]

    def own(self, inp: StepInputs) -> LsqCost:
        return own_cost(
            self.pred, inp.x, self._neighbours(self.i, inp.plans),
            self.platoon.pinned[self.i], inp.Xref, self.platoon.weights,
        )

    def bounds(self, i: int, x: np.ndarray) -> Bounds:
        pl = self.platoon
        return vehicle_bounds(pl.predictors[i], x, pl.u_max, pl.v_lo, pl.v_hi)

    def _solve_qp(self, key: tuple, terms: list[LsqCost], bounds: Bounds, warm=None):
        prog = self._qp.get(key)
        if prog is None:
            prog = self._qp[key] = QuadProgram(terms, bounds)
        return prog.solve(terms, bounds, warm=warm)

    def _solve_bargain(self, key: tuple, terms, weights, betas, bounds, warm=None):
        prog = self._bargain.get(key)
        if prog is None:
            prog = self._bargain[key] = BargainProgram(terms, weights, bounds)
        return prog.solve(terms, betas, bounds, warm=warm)

    def _warm(self, inp: StepInputs, memory: Memory) -> np.ndarray | None:
        """The previous plan's free moves shifted to now (where the exact finish starts;
        it changes no answer, only how fast it is found), or None before the first plan."""
        if memory.plan_u is None:
            return None
        _, U = shift_plan(memory.plan_x, memory.plan_u, inp.step - memory.plan_step)
        return U[: self.pred.Nu]

    def decentralized(self, inp: StepInputs, memory: Memory | None = None):
        """`min psi_i(u_i)` given the neighbours' plans: the certified QP result."""
        warm = None if memory is None else self._warm(inp, memory)
        return self._solve_qp(("dec",), [self.own(inp)], self.bounds(self.i, inp.x), warm)

    def _fallback(self, inp: StepInputs, memory: Memory) -> tuple[np.ndarray, np.ndarray]:
        """The previous plan shifted to now, or no input at all if there is none."""
        if memory.plan_u is None:
            U = np.zeros(self.pred.Np)
        else:
            _, U = shift_plan(memory.plan_x, memory.plan_u, inp.step - memory.plan_step)
        X = (self.pred.Phi @ inp.x + self.pred.G @ U).reshape(-1, 2)
        return U, X

    def _psi(self, inp, U, X, psi=None) -> float:
        """The realised local cost: `psi` where the solve gave it, else from the trajectories."""
        if psi is None:
            psi = psi_value(
                X, U, self._neighbours(self.i, inp.plans), self.platoon.pinned[self.i],
                inp.Xref, self.platoon.weights,
            )
        return float(psi)

    def _finish(self, inp, memory, U, X, status, beta=None, betas=None, psi=None, cert: Certified | None = None):
        psi = self._psi(inp, U, X, psi)
        mem = replace(memory, plan_u=U, plan_x=X, plan_step=inp.step, beta=beta, betas=betas)
        return Decision(
            u=float(U[0]), plan_u=U, plan_x=X, beta=beta, psi=float(psi), status=status,
            solve_ms=0.0, memory=mem,
            certificate=cert.certificate if cert else "none",
            kkt_residual=cert.residual if cert else None, detail=cert.detail if cert else "",
        )

    def _from_moves(self, x: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.pred.inputs(z), self.pred.trajectory(x, z)

    def _settle(self, res, terms, betas, memory: Memory, dec, decentralized) -> Certified:
        """SPEC §3's outcome of a bargaining solve: `agreed` with the certified bargain; on
        a certified empty log domain the decentralized solution (`dec`, or computed by
        `decentralized()`), `agreed` if it exceeds no beta_r by more than
        `feasibility_tol` times the run's cost scale (round-off near convergence), else
        `disagreement`; `fallback` when a solve is certified neither way."""
        if res.found:
            return Certified("agreed", res.z, "optimal", res.residual)
        if res.outcome is not Outcome.INFEASIBLE:
            return Certified("fallback", None, "none", None, f"bargain: {res.detail}")
        if dec is None:
            dec = decentralized()
        if not dec.found:
            return Certified("fallback", None, "none", None, f"{res.detail}; decentralized: {dec.detail}")
        excess = max(t.value(dec.z) - b for t, b in zip(terms, betas))
        near = excess <= self.cfg.feasibility_tol * memory.cost_scale
        return Certified("agreed" if near else "disagreement", dec.z, "infeasible", dec.residual, res.detail)

    def _qp_outcome(self, res) -> Certified:
        if res.found:
            return Certified("baseline", res.z, "optimal", res.residual)
        return Certified("fallback", None, "none", None, res.detail)

    def _update(self, beta: float, psi: float, scale: float) -> float:
        c = self.cfg
        return update_beta(beta, psi, c.mu, c.eps_rel, c.eps_abs, scale)

    def decide(self, inp: StepInputs, memory: Memory) -> Decision:  # pragma: no cover
        raise NotImplementedError


class Decentralized(BaseController):
    """`min psi_i(u_i)` with the neighbours' latest plans fixed; no bargaining."""

    kind = "decentralized"

    def decide(self, inp: StepInputs, memory: Memory) -> Decision:
        cert = self._qp_outcome(self.decentralized(inp, memory))
        if cert.z is None:
            U, X = self._fallback(inp, memory)
        else:
            U, X = self._from_moves(inp.x, cert.z)
        return self._finish(inp, memory, U, X, cert.status, cert=cert)


class Bargaining(BaseController):
    """The paper's distributed problem (SPEC §3), one solve per step:
    `max_{u_i} sum_{r in B_i} log(beta_r - kappa_r(u_i))` s.t. input and speed bounds."""

    kind = "bargaining"

    def __init__(self, platoon: Platoon, i: int, config: ControllerConfig):
        super().__init__(platoon, i, config)
        self._affected = tuple((r, platoon.w(r, i)) for r in platoon.affected_by(i))  # (r, w_ri), r in B_i \ {i}

    def _rest(self, r: int, inp: StepInputs) -> float:
        """Every term of psi_r that does not involve i, on the latest plans."""
        pv = inp.plans[r]
        return psi_value(
            pv.X, pv.U, self._neighbours(r, inp.plans, skip=self.i), self.platoon.pinned[r],
            inp.Xref, self.platoon.weights,
        )

    def decide(self, inp: StepInputs, memory: Memory) -> Decision:
        pl, c = self.platoon, self.cfg
        own = self.own(inp)
        bounds = self.bounds(self.i, inp.x)
        dec = None
        if memory.beta is None:
            dec = self.decentralized(inp, memory)
            psi_dec = own.value(dec.z) if dec.found else own.value(np.zeros(self.pred.Nu))
            beta = c.beta0[self.i] if c.beta0 else initial_beta(psi_dec, c.rho, c.eps_abs)
            memory = replace(memory, beta=beta, cost_scale=max(psi_dec, c.eps_abs))
        terms, betas, key = [own], [memory.beta], [self.i]
        left_out = []
        for r, w_ri in self._affected:
            view = inp.plans[r]
            if view.beta is None:
                continue  # r's disagreement point is not known yet
            if view.seq >= 0 and view.age > c.max_plan_age_steps:
                left_out.append(r)  # r has not planned for a while: its controller is presumed dead
                continue
            X_r = view.X
            terms.append(neighbour_cost(self.pred, inp.x, w_ri, X_r, self._rest(r, inp), pl.weights))
            betas.append(view.beta)
            key.append(r)
        betas_arr = np.array(betas)
        warm = self._warm(inp, memory)
        res = self._solve_bargain(tuple(key), terms, np.ones(len(terms)), betas_arr, bounds, warm)
        # terms[0] is psi_i: the phase-one test's minimum of it alone is the decentralized solution
        cert = self._settle(res, terms, betas_arr, memory, dec or res.first_alone,
                            lambda: self.decentralized(inp, memory))
        if cert.z is None:
            U, X = self._fallback(inp, memory)
            psi = None
        else:
            U, X = self._from_moves(inp.x, cert.z)
            psi = own.value(cert.z)
        psi = self._psi(inp, U, X, psi)
        beta = self._update(memory.beta, psi, memory.cost_scale)
        d = self._finish(inp, memory, U, X, cert.status, beta=beta, psi=psi, cert=cert)
        return replace(d, left_out=tuple(left_out)) if left_out else d


class Centralized(BaseController):
    """One QP over every vehicle's inputs, `min sum_i psi_i(u)`, solved by each agent
    from every vehicle's state; it applies its own part."""

    kind = "centralized"

    def _central_terms(self, inp: StepInputs) -> tuple[list[LsqCost], Bounds, list[np.ndarray]]:
        pl = self.platoon
        xs = [np.asarray(inp.states[j]) if j != self.i else inp.x for j in range(pl.n)]
        terms = [
            central_cost(i, list(pl.predictors), xs, list(pl.in_edges[i]), pl.pinned[i], inp.Xref, pl.weights)
            for i in range(pl.n)
        ]
        bounds = stack_bounds([self.bounds(i, xs[i]) for i in range(pl.n)])
        return terms, bounds, xs

    def _own_moves(self, z: np.ndarray) -> np.ndarray:
        Nu = self.pred.Nu
        return z[self.i * Nu : (self.i + 1) * Nu]

    def decide(self, inp: StepInputs, memory: Memory) -> Decision:
        terms, bounds, _ = self._central_terms(inp)
        cert = self._qp_outcome(self._solve_qp(("central",), terms, bounds))
        if cert.z is None:
            U, X = self._fallback(inp, memory)
            return self._finish(inp, memory, U, X, cert.status, cert=cert)
        U, X = self._from_moves(inp.x, self._own_moves(cert.z))
        return self._finish(inp, memory, U, X, cert.status, psi=terms[self.i].value(cert.z), cert=cert)


class CentralizedBargaining(Centralized):
    """One problem over all inputs, `max sum_i lam_i log(beta_i - psi_i(u))`. Each agent
    solves it and keeps every vehicle's beta itself (they evolve identically)."""

    kind = "centralized-bargaining"

    def _decentralized_all(self, inp: StepInputs) -> QPResult:
        """Each vehicle's decentralized solution, stacked (the disagreement fallback),
        certified when every part is (the residual is the largest of theirs)."""
        pl, parts, worst = self.platoon, [], 0.0
        for j in range(pl.n):
            xj = inp.x if j == self.i else np.asarray(inp.states[j])
            neigh = [(w, inp.plans[m].X) for m, w in pl.in_edges[j]]
            cost = own_cost(pl.predictors[j], xj, neigh, pl.pinned[j], inp.Xref, pl.weights)
            res = self._solve_qp(("dec", j), [cost], self.bounds(j, xj))
            if not res.found:
                return res
            parts.append(res.z)
            worst = max(worst, res.residual)
        z = np.concatenate(parts)
        return QPResult(Outcome.OPTIMAL, z, float("nan"), worst)

    def decide(self, inp: StepInputs, memory: Memory) -> Decision:
        c, pl = self.cfg, self.platoon
        terms, bounds, _ = self._central_terms(inp)
        dec = None
        if memory.betas is None:
            dec = self._decentralized_all(inp)
            zz = dec.z if dec.found else np.zeros(pl.n * self.pred.Nu)
            psis = [t.value(zz) for t in terms]
            betas0 = c.beta0 or tuple(initial_beta(p, c.rho, c.eps_abs) for p in psis)
            memory = replace(memory, betas=tuple(betas0), cost_scale=max(max(psis), c.eps_abs))
        lam = np.array(c.bargain_weights) if c.bargain_weights else np.full(pl.n, 1.0 / pl.n)
        betas = np.array(memory.betas)
        res = self._solve_bargain(("central",), terms, lam, betas, bounds)
        cert = self._settle(res, terms, betas, memory, dec, lambda: self._decentralized_all(inp))
        if cert.z is None:
            U, X = self._fallback(inp, memory)
            d = self._finish(inp, memory, U, X, cert.status, cert=cert)
            new = list(betas)
            new[self.i] = self._update(betas[self.i], d.psi, memory.cost_scale)
        else:
            U, X = self._from_moves(inp.x, self._own_moves(cert.z))
            psis = [t.value(cert.z) for t in terms]
            d = self._finish(inp, memory, U, X, cert.status, psi=psis[self.i], cert=cert)
            new = [self._update(b, p, memory.cost_scale) for b, p in zip(betas, psis)]
        beta = new[self.i]
        return replace(d, beta=beta, memory=replace(d.memory, beta=beta, betas=tuple(new)))


class LinearConsensus(BaseController):
    """Classical distributed state feedback (a CACC-style consensus law) with the
    vehicle's own model compensated:

        u_i = (-a1 s_i - a2 v_i + sum_j w_ij [kp (s_j - s_i) + kd (v_j - v_i)]
               + g_i [kp (s_ref - s_i) + kd (v_ref - v_i)]) / b1,   clipped to |u| <= u_max

    The neighbours' states are their latest plans' predictions for now. Its plan is the
    ZOH prediction with the input held."""

    kind = "linear-consensus"

    def __init__(self, platoon: Platoon, i: int, config: ControllerConfig, model):
        super().__init__(platoon, i, config)
        self.model = model

    def decide(self, inp: StepInputs, memory: Memory) -> Decision:
        c, pl = self.cfg, self.platoon
        x = inp.x
        nu = 0.0
        for j, w in pl.in_edges[self.i]:
            xj = inp.plans[j].x_now
            nu += w * (c.kp * (xj[0] - x[0]) + c.kd * (xj[1] - x[1]))
        g = pl.pinned[self.i]
        if g:
            nu += g * (c.kp * (inp.xref_now[0] - x[0]) + c.kd * (inp.xref_now[1] - x[1]))
        u = (-self.model.a1 * x[0] - self.model.a2 * x[1] + nu) / self.model.b1
        u = float(np.clip(u, -pl.u_max, pl.u_max))
        U = np.full(self.pred.Np, u)
        X = (self.pred.Phi @ x + self.pred.G @ U).reshape(-1, 2)
        return self._finish(inp, memory, U, X, "baseline")


def make_controller(kind: str, platoon: Platoon, i: int, config: ControllerConfig, model=None, scenario=None):
    """Vehicle i's controller of `kind`: a built-in one, or a plug-in (scenarios.plugins)
    behind the checks that make its failures fallbacks (agents.plugin)."""
    if kind not in CONTROLLER_KINDS:
        from ..scenarios.plugins import resolve
        from .plugin import Guarded

        params = config.params if kind == config.kind else {}  # a counterfactual's: its own defaults
        return Guarded(resolve(kind)(platoon, i, config, params, model, scenario), kind)
    classes = {
        "bargaining": Bargaining,
        "centralized-bargaining": CentralizedBargaining,
        "centralized": Centralized,
        "decentralized": Decentralized,
    }
    if kind == "linear-consensus":
        return LinearConsensus(platoon, i, config, model)
    return classes[kind](platoon, i, config)
