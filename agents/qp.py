"""qpsolvers adapter for the quadratic baselines and the phase-one test (SPEC §3).

    min_z  sum_k w_k kappa_k(z)   s.t.  G z <= h        (w = 1 for the baselines)

over the lifted `x = [z, l]` of `exact` (the L1 terms in epigraph form). The solve is
exact and certified:

1. The centre `x_c`: z minimising the least-squares part `sum_k w_k |R_k z + d_k|^2`
   (by the normal equations refined once; by least squares where that is not certified
   or lies outside the bounds), each L1 slack at `|E z + e|`. Where no row binds there,
   it is the optimum, and no solver runs (most steps of a run).
2. Otherwise Clarabel, through qpsolvers, solves the problem in the deviation
   `y = x - x_c`: `min |R y|^2 + a'y`. The cost's constant `|R z_c + d|^2 + c`, which can
   dwarf what the bounds add (1.7e7 against 287 at step 0 of paper-emu-nonsymmetric),
   never reaches the solver's relative gap test.
3. The active-set finish of `exact` from the solver's point, and the KKT certificate.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from .costs import Bounds, LsqCost
from .certificate import CERTIFIED, kkt_residual
from .exact import Costs, Finish, Lifted, Outcome, WeightedSum, finish, settle, without_raising

QP_SOLVER = "clarabel"


@dataclass(frozen=True)
class QPResult:
    """`outcome` is OPTIMAL (certified: `residual <= certificate.CERTIFIED`) or FAILED. `x` is
    the lifted point (for warm starts), `finished`: the solver's own point was not
    certified and the active-set finish was needed."""

    outcome: Outcome
    z: np.ndarray | None
    objective: float
    residual: float = np.inf
    finished: bool = False
    detail: str = ""
    x: np.ndarray | None = None

    @property
    def found(self) -> bool:
        return self.outcome is Outcome.OPTIMAL


class QuadProgram:
    def __init__(self, terms: list[LsqCost], bounds: Bounds, solver: str = QP_SOLVER, lifted: Lifted | None = None):
        """`lifted`: the layout of these terms and bounds when another program already
        built it (the bargain's, for its phase-one test)."""
        self.L = lifted or Lifted(terms, bounds.G)
        self.n = self.L.n
        self.solver = solver
        self._unit = np.ones(len(terms))
        self._A = None  # the bounds as a sparse matrix, for the solver (rarely needed)

    @without_raising(lambda detail: QPResult(Outcome.FAILED, None, float("nan"), detail=detail))
    def solve(
        self, terms: list[LsqCost], bounds: Bounds, weights: np.ndarray | None = None,
        warm: np.ndarray | None = None, costs: Costs | None = None, b: np.ndarray | None = None,
    ) -> QPResult:
        """The certified optimum. `warm` (free moves inside the bounds, e.g. the previous
        plan's) is where the finish begins when the centre is outside the bounds; the
        solver runs only when neither finish certifies. `costs` and `b`: these terms'
        `Costs` and bounds' `b` on this program's layout, when the caller has them (a
        phase-one test solves one step's terms many times). A numerical error is FAILED,
        never raised."""
        w = self._unit if weights is None else np.asarray(weights, dtype=float)
        L = self.L
        costs = costs or Costs(L, terms)
        obj = WeightedSum(costs, w)
        b = L.b(terms, bounds) if b is None else b
        # the centre from the normal equations refined once (a third of least squares'
        # cost), least squares where that is not certified
        xc = L.lift(terms, costs.centre(w, exact=False, refine=True))
        tries = []
        if (L.A @ xc <= b).all():
            tries += [("centre", xc), ("least squares", None)]
        else:
            # least squares' centre for the warm finish and the solver: near-singular normal
            # equations (one term alone) can throw the centre far off, and the solver works
            # in the deviation from it
            xc = L.lift(terms, costs.centre(w))
            if (L.A @ xc <= b).all():
                tries.append(("centre", xc))
            elif warm is not None:
                x0 = L.lift(terms, np.asarray(warm, dtype=float))
                if (L.A @ x0 <= b).all():
                    tries.append(("warm", x0))
        tries.append(("solver", None))
        detail = ""
        for how, x0 in tries:
            if how == "least squares":
                x0 = xc = L.lift(terms, costs.centre(w))
                if not (L.A @ x0 <= b).all():
                    continue
            elif x0 is None:
                x0, detail = self._clarabel(terms, obj, b, xc)
                if x0 is None:
                    break
            if how in ("centre", "least squares") and L.m == L.n:  # no bound binds: the centre is the optimum
                fin = Finish(x0, (), np.zeros(L.A.shape[0]), 0, True, ())
            else:
                fin = finish(obj, L, b, x0)
            res = kkt_residual(obj, L, b, fin)
            if res > CERTIFIED and fin.active:  # the working set's point solved for, not stepped to
                settled = settle(obj, L, b, fin)
                if settled is not None and (again := kkt_residual(obj, L, b, settled)) <= CERTIFIED:
                    fin, res = settled, again
            if res <= CERTIFIED:
                z = fin.x[: self.n].copy()
                return QPResult(Outcome.OPTIMAL, z, obj.value(fin.x), res, how == "solver" and fin.changed, how, fin.x)
            detail = f"{how}: KKT residual {res:.2e} after {fin.iterations} iterations"
        return QPResult(Outcome.FAILED, None, float("nan"), detail=detail or "not certified")

    def _clarabel(self, terms, obj: WeightedSum, b, xc) -> tuple[np.ndarray | None, str]:
        """Clarabel's answer in the deviation y from the centre, `min y'Hy/2 + g'y` with
        the objective's own Hessian and its gradient at the centre (~0 there; kept
        exact), lifted back."""
        import qpsolvers  # here, like scipy.sparse: most runs never need the solver
        import scipy.sparse as sp

        L = self.L
        g, H, _ = obj.derivatives(xc)
        if self._A is None:
            self._A = sp.csc_matrix(self.L.A)
        try:
            problem = qpsolvers.Problem(sp.csc_matrix(H), g, self._A, b - L.A @ xc)
            # qpsolvers warns of every status but solved, on stderr; the status goes into
            # the result instead (an infeasible QP: a rejoined agent far from its last plan)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                sol = qpsolvers.solve_problem(problem, solver=self.solver)
        except (KeyboardInterrupt, SystemExit):
            raise
        except BaseException as exn:  # backend errors and panics become a result
            return None, f"solver: {exn!r}"
        status = str(sol.extras.get("status", ""))
        if status in ("PrimalInfeasible", "DualInfeasible"):  # certified so: its point starts no finish
            return None, f"solver: {status}"
        if sol.x is None or not np.all(np.isfinite(sol.x)):  # other statuses: the finish judges the point
            return None, "solver: no point"
        return L.lift(terms, xc[: L.n] + np.asarray(sol.x[: L.n])), ""
