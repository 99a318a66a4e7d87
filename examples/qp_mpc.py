"""A distributed MPC on another QP solver: each vehicle minimises its own horizon cost
against its neighbours' latest plans, solved by DAQP through qpsolvers (any solver
qpsolvers knows will do: `controller.params.solver`). No bargain, no disagreement point:
the plain decentralized scheme the paper's bargaining improves on, written from scratch.

    psi_i(U) = sum_j w_ij |X - X_j|_Q^2 + g_i |X - X_ref|_Q^2 + r |U|^2,   X = Phi x + G U,
    subject to |u| <= u_max over the horizon.

Run it:  coopcruise simulate paper-emu-nonsymmetric --set controller.kind=examples/qp_mpc.py:QpMpc
"""

import numpy as np
import qpsolvers
from pydantic import BaseModel, ConfigDict, Field

from coopcruise.agents.plugin import Controller


class Params(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    solver: str = Field("daqp", description="a qpsolvers solver name")
    options: dict = Field(default_factory=dict, description="the solver's own settings")
    r: float = Field(0.1, gt=0, description="input weight")


class QpMpc(Controller):
    Params = Params

    def control(self, inp, memory):
        pred, pl, i = self.pred, self.platoon, self.i
        Np = pred.Np
        Q = np.kron(np.eye(Np), np.diag(self.cfg.Q))  # the state weight over the horizon
        free = pred.Phi @ inp.x  # the horizon's states with no input
        targets = [(w, inp.plans[j].X.ravel()) for j, w in pl.in_edges[i]]
        if pl.pinned[i]:
            targets.append((pl.pinned[i], inp.Xref.ravel()))
        total = sum(w for w, _ in targets)
        mean = sum(w * X for w, X in targets) / total
        # sum_j w |free + G U - X_j|_Q^2 + r |U|^2 = U' P U / 2 + q' U + const
        P = 2 * (total * pred.G.T @ Q @ pred.G + self.params.r * np.eye(Np))
        q = 2 * total * pred.G.T @ Q @ (free - mean)
        bound = np.full(Np, pl.u_max)
        U = qpsolvers.solve_qp(P, q, lb=-bound, ub=bound, solver=self.params.solver, **self.params.options)
        if U is None:
            raise RuntimeError(f"{self.params.solver}: no solution")
        return U
