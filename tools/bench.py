"""`coopcruise bench solver`: the per-vehicle, per-step bargaining solve, timed on the
real problem instances of a run, against scipy's SLSQP (the stand-in for the paper's
fmincon) on the same instances in the same process.

The instances are captured while the scenario is simulated under `bargaining`; then each
is solved again by a fresh `BargainProgram` per vehicle (structure built once, as in a
run; the build is not timed). SLSQP runs twice on a subset:

* `slsqp_*`: as fmincon is used in the paper's setting, objective only (finite-difference
  gradients), started from zero inputs. `speedup` is against this.
* `slsqp_grad_*`: the strongest SLSQP we could set up, analytic gradients and a warm start
  from the decentralized solution (whose QP is not counted). `speedup_vs_grad` is
  against this.

Every solve is certified (optimal with its KKT residual, or infeasible); `failed` counts
those that are neither, `needed_exact_finish` the share of optimal bargains whose finish
changed the active set read off its starting point or needed the phase-one test or
Clarabel (the rest are Newton steps from the shifted plan or the centre).

`max_objective_gap` is the largest amount (in the log objective, i.e. relative in the
Nash product) by which either SLSQP run beat the conic solution; <= 0 means the conic
solve is at least as good everywhere.
"""

from __future__ import annotations

import os
import platform
from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize

from ..bus.engine.clock import stopwatch
from ..agents.conic import BargainProgram
from ..agents.costs import Bounds, LsqCost
from ..agents.exact import Outcome
from ..agents.qp import QuadProgram
from ..scenarios.schema import Scenario
from .simulate import simulate


@dataclass(frozen=True)
class Instance:
    key: tuple
    terms: list[LsqCost]
    weights: np.ndarray
    betas: np.ndarray
    bounds: Bounds
    warm: np.ndarray | None = None  # where the run's solve started (the shifted plan)


def capture_instances(scenario: Scenario) -> list[Instance]:
    """Simulate under `bargaining` and keep every bargaining problem an agent posed."""
    sc = scenario.model_copy(update={"controller": scenario.controller.model_copy(update={"kind": "bargaining"})})
    found: list[Instance] = []

    def hook(agent) -> None:
        ctrl = agent.controller
        inner = ctrl._solve_bargain

        def spy(key, terms, weights, betas, bounds, warm=None, vid=agent.i):
            found.append(Instance((vid, key), terms, np.asarray(weights), np.asarray(betas), bounds, warm))
            return inner(key, terms, weights, betas, bounds, warm)

        ctrl._solve_bargain = spy

    simulate(sc, lambda topic, msg: None, agent_hook=hook)
    return found


def nash_objective(terms, weights, betas, z) -> float:
    k = np.array([t.value(z) for t in terms])
    return float(weights @ np.log(betas - k)) if np.all(k < betas) else -np.inf


def slsqp_solve(inst: Instance, z0: np.ndarray, gradients: bool = True) -> tuple[np.ndarray, float]:
    """SLSQP on `max sum w log(beta - kappa)` with the bounds as linear constraints; the log
    is continued below a small slack by its second-order Taylor expansion so an
    infeasible start has a finite, smooth objective."""
    terms, w, beta, b = inst.terms, inst.weights, inst.betas, inst.bounds
    eps = 1e-9 * beta

    def f_and_g(z):
        val, grad = 0.0, np.zeros_like(z)
        for t, wk, bk, ek in zip(terms, w, beta, eps):
            r = t.R @ z + t.d
            g_k = 2.0 * t.R.T @ r
            kap = float(r @ r) + t.c
            if t.lam > 0:
                a = t.E @ z + t.e
                kap += t.lam * float(np.abs(a).sum())
                g_k = g_k + t.lam * t.E.T @ np.sign(a)
            s = bk - kap
            if s >= ek:
                val -= wk * np.log(s)
                grad += wk * g_k / s
            else:
                dv = (s - ek) / ek
                val -= wk * (np.log(ek) + dv - 0.5 * dv * dv)
                grad += wk * (1.0 - dv) / ek * g_k
        return val, grad

    if gradients:
        fun, jac = f_and_g, True
        cons = [{"type": "ineq", "fun": lambda z: b.h - b.G @ z, "jac": lambda z: -b.G}]
    else:
        fun, jac = (lambda z: f_and_g(z)[0]), None
        cons = [{"type": "ineq", "fun": lambda z: b.h - b.G @ z}]
    t0 = stopwatch()
    res = minimize(fun, z0, jac=jac, method="SLSQP", constraints=cons, options={"maxiter": 500, "ftol": 1e-12})
    return res.x, stopwatch() - t0


def bench_solver(scenario: Scenario, max_instances: int = 2000, slsqp_instances: int = 200, progress=None) -> dict:
    if progress:
        progress(f"capturing bargaining instances from {scenario.name} ...")
    instances = capture_instances(scenario)
    picked = instances[:: max(1, len(instances) // max_instances)][:max_instances]
    progress and progress(f"timing {len(picked)} conic solves ...")
    programs: dict[tuple, BargainProgram] = {}
    times, results = [], []
    for inst in picked:
        prog = programs.get(inst.key)
        if prog is None:
            prog = programs[inst.key] = BargainProgram(inst.terms, inst.weights, inst.bounds)
        t0 = stopwatch()
        res = prog.solve(inst.terms, inst.betas, inst.bounds, warm=inst.warm)
        times.append(stopwatch() - t0)
        results.append(res)
    qp_programs: dict[int, QuadProgram] = {}
    qp_times = []
    for inst in picked:  # the decentralized QP of the same step (the own cost alone)
        own = [inst.terms[0]]
        qp = qp_programs.get(inst.key[0]) or qp_programs.setdefault(inst.key[0], QuadProgram(own, inst.bounds))
        t0 = stopwatch()
        qp.solve(own, inst.bounds, warm=inst.warm)
        qp_times.append(stopwatch() - t0)
    qp_ms = np.array(qp_times) * 1e3
    solved = [k for k, r in enumerate(results) if r.found]
    infeasible = sum(r.outcome is Outcome.INFEASIBLE for r in results)
    finished = sum(r.finished for r in results if r.found)
    sub = solved[:: max(1, len(solved) // max(1, slsqp_instances))][:slsqp_instances]
    progress and progress(f"solving {len(sub)} of them with SLSQP ...")
    sl_times, gr_times, gaps = [], [], []
    for k in sub:
        inst, res = picked[k], results[k]
        z_cold, t_cold = slsqp_solve(inst, np.zeros(res.z.size), gradients=False)
        sl_times.append(t_cold)
        best = nash_objective(inst.terms, inst.weights, inst.betas, z_cold)
        dec = QuadProgram([inst.terms[0]], inst.bounds).solve([inst.terms[0]], inst.bounds)
        if dec.found:
            z_warm, t_warm = slsqp_solve(inst, dec.z, gradients=True)
            gr_times.append(t_warm)
            best = max(best, nash_objective(inst.terms, inst.weights, inst.betas, z_warm))
        gaps.append(best - res.objective)
    ms = np.array(times) * 1e3
    sl = np.array(sl_times) * 1e3
    gr = np.array(gr_times) * 1e3
    conic_sub = ms[sub] if sub else ms
    p50 = lambda a: float(np.percentile(a, 50)) if a.size else None  # noqa: E731
    return {
        "scenario": scenario.name,
        "n_vehicles": scenario.n_vehicles,
        "Np": scenario.controller.Np,
        "Nu": scenario.controller.Nu,
        "instances": len(picked),
        "solved": len(solved),
        "certified_infeasible": infeasible,
        "failed": len(results) - len(solved) - infeasible,
        "max_kkt_residual": float(max(results[k].residual for k in solved)) if solved else None,
        "needed_exact_finish": finished / len(solved) if solved else None,
        "p50_ms": float(np.percentile(ms, 50)),
        "p99_ms": float(np.percentile(ms, 99)),
        "mean_ms": float(ms.mean()),
        "qp_p50_ms": float(np.percentile(qp_ms, 50)),
        "qp_p99_ms": float(np.percentile(qp_ms, 99)),
        "slsqp_instances": len(sub),
        "slsqp_p50_ms": p50(sl),
        "slsqp_p99_ms": float(np.percentile(sl, 99)) if sl.size else None,
        "speedup": p50(sl) / p50(conic_sub) if sl.size else None,
        "slsqp_grad_p50_ms": p50(gr),
        "speedup_vs_grad": p50(gr) / p50(conic_sub) if gr.size else None,
        "max_objective_gap": float(max(gaps)) if gaps else None,
        "machine": f"{platform.machine()}, {_cores()} cores, Python {platform.python_version()}",
    }


def _cores() -> int:
    import os

    return os.cpu_count() or 1


def format_bench(r: dict) -> str:
    return "\n".join(f"{k:<18} {v:.4g}" if isinstance(v, float) else f"{k:<18} {v}" for k, v in r.items())


def platoon_of(n: int, base: Scenario) -> Scenario:
    """An n-vehicle predecessor chain cycling through the paper's Table 1 vehicles (from a
    7-vehicle preset), for sizing benchmarks."""
    vs = [base.vehicles[k % len(base.vehicles)] for k in range(n)]
    data = base.model_dump(mode="json")
    data["vehicles"] = [v.model_dump(mode="json") for v in vs]
    data["graph"] = {"edges": [[k, k + 1] for k in range(n - 1)]}
    data["name"] = f"{base.name}-x{n}"
    return Scenario.model_validate(data)


def bench_emulate(scenario: Scenario, clock: str, progress=None) -> dict:
    """One emulation, reported as the figures of merit of its log; in lockstep also where a
    window's time goes (`window`: bus.engine.trace.window_split, medians in ms)."""
    from ..bus.engine import trace
    from .emulate import emulate
    from .metrics import compute_metrics
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "bench.mcap"
        stamps = Path(tmp) / "trace"
        stamps.mkdir()
        before = os.environ.get(trace.ENV)
        os.environ[trace.ENV] = str(stamps)  # the nodes' environment is the launcher's
        try:
            s = emulate(scenario, clock=clock, out=out, progress=progress, timeout=60)
        finally:
            if before is None:
                os.environ.pop(trace.ENV)
            else:
                os.environ[trace.ENV] = before
        m = compute_metrics(s.run_data())
        window = trace.window_split(stamps) if clock == "lockstep" else None
    run_s = s.run_s
    keys = ("deadline_misses", "tick_error_ms_p99", "tick_error_ms_max", "bus_latency_ms_p50", "bus_latency_ms_p99",
            "solve_ms_p50", "solve_ms_p99", "synchronized")
    return {
        "scenario": scenario.name, "n_vehicles": scenario.n_vehicles, "clock": clock,
        "duration_s": scenario.duration_s, "run_wall_s": run_s, "startup_s": s.startup_s,
        "launch_attempts": s.attempts,
        "shutdown_s": s.wall_s - s.startup_s - run_s,
        "real_time_factor": scenario.duration_s / run_s if run_s > 0 else None,
        **{k: m[k] for k in keys},
        **({"window": window} if window is not None else {}),
        "machine": f"{platform.machine()}, {_cores()} cores, Python {platform.python_version()}",
    }


def _timed_run(scenario: Scenario, out) -> tuple:
    """One run recorded to `out` as `coopcruise simulate` records it, its metrics computed:
    (wall s, seconds in decisions, solves and recording, read-and-metrics s, summary)."""
    from ..bus.log.recorder import McapRecorder
    from .metrics import compute_metrics
    from .runlog import written_run

    acc = {"decide": 0.0, "solve": 0.0, "record": 0.0}

    def timed(fn, key):
        def run(*args, **kwargs):
            t0 = stopwatch()
            try:
                return fn(*args, **kwargs)
            finally:
                acc[key] += stopwatch() - t0
        return run

    def hook(agent) -> None:
        c = agent.controller
        c.decide = timed(c.decide, "decide")
        for name in ("_solve_bargain", "_solve_qp"):  # (a plug-in may solve otherwise)
            if hasattr(c, name):
                setattr(c, name, timed(getattr(c, name), "solve"))

    with McapRecorder.to_path(out, keep=True) as rec:  # as a sweep's point and `coopcruise simulate` do
        summary = simulate(scenario, timed(rec.write, "record"), agent_hook=hook)
    t0 = stopwatch()
    compute_metrics(written_run(out, rec.kept))
    return summary.wall_s, acc, stopwatch() - t0, summary


def _network_share(scenario: Scenario, log) -> tuple[float, int]:
    """Seconds the network model takes to draw every delivery of the run in `log` again,
    and how many there are."""
    from ..bus.engine.delivery import node_id, topic_kind
    from ..bus.engine.network import NetworkModel
    from ..bus.log.recorder import read_log
    from ..bus.wire.messages import NetEvent

    events = [m.msg for m in read_log(log) if isinstance(m.msg, NetEvent)]
    net = NetworkModel.of(scenario)
    args = [(e.link, node_id(e.msg_sender), node_id(e.receiver), topic_kind(e.topic), e.msg_seq) for e in events]
    t0 = stopwatch()
    for a in args:
        net.deliver(*a)
    return stopwatch() - t0, len(args)


def bench_simulate(scenario: Scenario, repeat: int = 3, progress=None) -> dict:
    """`coopcruise bench simulate`: one scenario simulated `repeat` times, each run recorded
    to an MCAP file as `coopcruise simulate` and a sweep point do (the run kept as
    written), then its metrics. Figures are medians over the
    runs (the spread is in `run_wall_s_range`).

    Per control step (all vehicles of the platoon) the wall time splits into the
    controllers' decisions (`decide_ms`: the certified solves, `solve_ms`, and the costs,
    bounds and plans around them), the recording (`record_ms`: JSON and MCAP), the
    network model's draws (`network_ms`, timed again afterwards on the run's own
    deliveries, read from its network events) and the rest (`other_ms`: message objects,
    the in-memory bus and event queue, the plant, gathering each step's inputs)."""
    import tempfile
    from pathlib import Path

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "bench.mcap"
        for k in range(repeat):
            rows.append(_timed_run(scenario, out))
            if progress:
                progress(f"run {k + 1}/{repeat}: {rows[-1][0]:.2f} s")
        network_s, drawn = _network_share(scenario, out)  # the last run's deliveries drawn again
    summary = rows[-1][3]
    n = max(summary.steps, 1)
    walls = [r[0] for r in rows]
    med = lambda xs: float(np.median(xs))  # noqa: E731
    per_step = lambda key: 1e3 * med([r[1][key] for r in rows]) / n  # noqa: E731
    step_ms = 1e3 * med(walls) / n
    network_ms = 1e3 * network_s / n
    return {
        "scenario": scenario.name,
        "controller": scenario.controller.kind,
        "n_vehicles": scenario.n_vehicles,
        "duration_s": scenario.duration_s,
        "steps": summary.steps,
        "messages": summary.messages,
        "deliveries_drawn": drawn,
        "repeat": repeat,
        "run_wall_s": med(walls),
        "run_wall_s_range": [round(min(walls), 3), round(max(walls), 3)],
        "real_time_factor": scenario.duration_s / med(walls) if med(walls) > 0 else None,
        "step_ms": step_ms,
        "decide_ms": per_step("decide"),
        "solve_ms": per_step("solve"),
        "record_ms": per_step("record"),
        "network_ms": network_ms,
        "other_ms": step_ms - per_step("decide") - per_step("record") - network_ms,
        "read_and_metrics_s": med([r[2] for r in rows]),
        "machine": f"{platform.machine()}, {_cores()} cores, Python {platform.python_version()}",
    }
