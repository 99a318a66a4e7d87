"""A CACC law as the platooning literature writes it: Ploeg et al., "Design and
experimental evaluation of cooperative adaptive cruise control" (ITSC 2011). Each follower
keeps a time-gap spacing to its predecessor,

    e_i = gap_i - (spacing_m + h v_i)        (v_i: speed above the cruise speed)
    h xi_i' = -xi_i + kp e_i + kd e_i' + xi_{i-1},    e_i' = v_{i-1} - v_i - h a_i,

with `xi_i` its desired acceleration and `xi_{i-1}` its predecessor's, here the one the
predecessor's latest plan predicts for now (the feed-forward over V2V). The leader tracks
the reference the same way. The input realises the desired acceleration through the
vehicle's own model, `a = a1 s + a2 v + b1 u`.

Run it:  coopcruise simulate paper-emu-nonsymmetric --set controller.kind=examples/cacc.py:PloegCacc
"""

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from coopcruise.agents.plugin import Controller


class Params(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    h: float = Field(0.7, gt=0, description="time gap (s)")
    kp: float = Field(0.2, ge=0, description="gain on the spacing error (1/s^2)")
    kd: float = Field(0.7, ge=0, description="gain on its rate (1/s)")


class PloegCacc(Controller):
    Params = Params

    def _acceleration(self, x, u) -> float:
        m = self.model
        return m.a1 * x[0] + m.a2 * x[1] + m.b1 * u

    def control(self, inp, memory):
        p, dt, i, x = self.params, self.scenario.dt, self.i, inp.x
        # the desired acceleration of the last step, from this vehicle's own last plan
        if memory.plan_u is None:
            xi = 0.0
        else:
            u0 = memory.plan_u[0]
            x_then = np.linalg.solve(self.pred.Ad, memory.plan_x[0] - np.ravel(self.pred.Bd) * u0)
            xi = self._acceleration(x_then, u0)
        if i == 0:  # the leader: its reference is its predecessor
            ahead, ahead_next = inp.xref_now, inp.Xref[0]
        else:
            plan = inp.plans[i - 1]  # KeyError if the graph does not let i read i - 1: a fallback
            ahead, ahead_next = plan.x_now, plan.X[0]
        xi_ahead = (ahead_next[1] - ahead[1]) / dt
        e = (ahead[0] - x[0]) - p.h * x[1]
        e_rate = (ahead[1] - x[1]) - p.h * xi
        xi += dt / p.h * (-xi + p.kp * e + p.kd * e_rate + xi_ahead)
        m = self.model
        return (xi - m.a1 * x[0] - m.a2 * x[1]) / m.b1
