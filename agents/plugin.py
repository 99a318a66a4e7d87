"""Your own controller: the plug-in interface.

A controller belongs to one vehicle `i`. Every period the agent node hands it a
`StepInputs` and the `Memory` it returned the period before, and logs the `Decision` it
returns (the command, the plan, its psi and status) as that vehicle's command and plan:

* `inp.step`: the period k; `inp.x`: the vehicle's measured state `[s, v]`, its
  deviation from its cruise slot (m, m/s; the gap to the vehicle ahead is
  `spacing_m + s_{i-1} - s_i`).
* `inp.plans[j]` (a `PlanView`) for every vehicle j this one reads (the scenario's graph:
  `self.platoon.in_edges[i]`, with weights) and for itself (`j == i`): the latest plan
  that reached it, shifted to this step (`X`: the states over the horizon, `U`: the
  inputs, `x_now`: the state it predicts for now, `age` in steps; before a vehicle's
  first plan, its initial state carried on at its speed; the horizon past a plan's end is
  filled the same way, `controller.plan_tail`).
* `inp.Xref`, `inp.xref_now`: the leader's reference over the horizon and now
  (`self.platoon.pinned[i]` > 0 for the vehicles that see it).
* `memory`: what the previous `Decision` kept (its plan, its beta). A plug-in keeps its
  state there, not on `self`: `replay --check` from a later step rebuilds the memory from
  the log alone.

Derive from `Controller`, give it a pydantic `Params` model (the scenario's
`controller.params`, validated when the scenario is), and write `control`: the input now,
or the inputs over the horizon. The base class saturates them at `u_max`, predicts the
plan with the vehicle's own model and fills in the decision. Override `decide` instead
for full control (see `coopcruise.agents.controllers` for the built-in ones).

A plug-in that raises, or returns a decision with a non-finite number, the wrong shape
or an input beyond `u_max`, or (real time) decides later than `controller.budget_ms`
(default half the period), does not stop its node: the step is a `fallback` (the
previous plan, shifted), its detail says why, and the run goes on.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from pydantic import BaseModel, ConfigDict

from .controllers import BaseController, Decision, Memory, PlanView, StepInputs

__all__ = ["Controller", "Decision", "Memory", "NoParams", "PlanView", "StepInputs"]

STATUSES = ("agreed", "disagreement", "fallback", "baseline")


class NoParams(BaseModel):
    """A plug-in without parameters."""

    model_config = ConfigDict(extra="forbid", frozen=True)


class Controller(BaseController):
    """Base class of a controller plug-in. Attributes: `i` (the vehicle), `params` (its
    `Params`), `model` (the vehicle's a1, a2, b1), `platoon` (`n`, `in_edges`, `pinned`,
    `u_max`, `v_lo`, `v_hi`), `pred` (the vehicle's predictor: `Np`, `Ad`, `Bd`, and `Phi`,
    `G` with `X = Phi x + G U`), `cfg` (the scenario's `controller`), `scenario` (the
    whole of it: `dt`, `spacing_m`, `cruise_speed`, `vehicles`, ...)."""

    Params: type[BaseModel] = NoParams
    status = "baseline"  # what the plans say of a step decided (no bargain to agree on)

    def __init__(self, platoon, i: int, config, params: dict | None = None, model=None, scenario=None):
        super().__init__(platoon, i, config)
        self.params = self.Params.model_validate(params or {})
        self.model = model
        self.scenario = scenario

    def control(self, inp: StepInputs, memory: Memory):
        """The input now (a float, held over the horizon) or the inputs over the horizon
        (`pred.Np` of them, the last held if fewer)."""
        raise NotImplementedError(f"{type(self).__name__}: write control() or decide()")

    def decide(self, inp: StepInputs, memory: Memory) -> Decision:
        u = np.atleast_1d(np.asarray(self.control(inp, memory), dtype=float))
        Np = self.pred.Np
        U = np.concatenate([u[:Np], np.full(max(0, Np - len(u)), u[-1])]) if len(u) else np.zeros(Np)
        U = np.clip(U, -self.platoon.u_max, self.platoon.u_max)
        X = (self.pred.Phi @ inp.x + self.pred.G @ U).reshape(-1, 2)
        return self._finish(inp, memory, U, X, self.status)


class Guarded:
    """A plug-in behind the node's checks: what it gets wrong is a counted fallback, not a
    dead node."""

    def __init__(self, inner: BaseController, kind: str):
        self.inner, self.kind = inner, kind

    def decide(self, inp: StepInputs, memory: Memory) -> Decision:
        try:
            d = self.inner.decide(inp, memory)
            why = wrong(d, self.inner.pred.Np, self.inner.platoon.u_max)
        except Exception as exn:  # noqa: BLE001 - any failure of the plug-in is its step's fallback
            why = f"raised {type(exn).__name__}: {exn}"
        return d if why is None else self.fallback(inp, memory, why)

    def fallback(self, inp: StepInputs, memory: Memory, why: str) -> Decision:
        """The step's fallback (the previous plan, shifted), its detail saying why."""
        U, X = BaseController._fallback(self.inner, inp, memory)
        d = BaseController._finish(self.inner, inp, memory, U, X, "fallback")
        return replace(d, detail=f"{self.kind}: {why}"[:400])


def wrong(d, Np: int, u_max: float) -> str | None:
    """What is wrong with a plug-in's decision (None: nothing)."""
    if not isinstance(d, Decision):
        return f"returned a {type(d).__name__}, not a Decision"
    U, X = np.asarray(d.plan_u, dtype=float), np.asarray(d.plan_x, dtype=float)
    if U.shape != (Np,) or X.shape != (Np, 2):
        return f"a plan of shape {U.shape} inputs, {X.shape} states; Np = {Np} wants ({Np},), ({Np}, 2)"
    numbers = [d.u, d.psi] + ([] if d.beta is None else [d.beta])
    if not (np.all(np.isfinite(numbers)) and np.all(np.isfinite(U)) and np.all(np.isfinite(X))):
        return "a number that is not finite in its decision"
    if abs(d.u) > u_max * (1 + 1e-9) or np.any(np.abs(U) > u_max * (1 + 1e-9)):
        return f"an input beyond u_max = {u_max:g} (u = {d.u:g})"
    if d.u != U[0]:
        return f"u = {d.u:g} is not the plan's first input {U[0]:g}"
    if d.status not in STATUSES:
        return f"status {d.status!r}: one of {', '.join(STATUSES)}"
    return None
