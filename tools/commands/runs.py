"""The commands that run scenarios: simulate, emulate, sweep and bench."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from ...bus.engine.clock import stalls_count
from ...scenarios.load import load_scenario
from .common import Interrupted, Progress, UsageError, add_scenario_args, left_behind, print_summary


def cmd_simulate(args) -> int:
    from ... import api
    from ..runlog import default_log
    from ..simulate import new_run_id

    sc = load_scenario(args.scenario, args.overrides, args.seed)
    run_id = new_run_id()
    out = Path(args.out) if args.out else default_log(sc, run_id)
    try:
        run = api.simulate(sc, out=out, progress=Progress(sc.duration_s, sc.dt, args.quiet), run_id=run_id)
    except KeyboardInterrupt:
        raise Interrupted(left_behind(out)) from None
    summary = run.summary
    print_summary(sc, summary, run.metrics.model_dump(), out, args.json, {"messages": summary.messages})
    return run_status(summary.reason)


def run_status(reason: str) -> int:
    """The exit status of a run that ran to its end: 0 when it completed, 1 when it
    collided, lost a vehicle's controller (uncontrolled) or diverged (a result, but not one
    a script should take for success)."""
    return 0 if reason == "completed" else 1


def cmd_emulate(args) -> int:
    from .. import starter

    if starter.enabled():  # started already by the console command (tools.console), or here
        starter.shared(solvers=stalls_count(args.clock))  # its imports go on beside the launcher's own
    from ... import api
    from ...bus.run import new_run_id
    from ..emulate import EmulationError
    from ..runlog import default_log

    sc = load_scenario(args.scenario, args.overrides, args.seed)
    view_port = _view_port(args)
    progress = None if args.quiet else Progress(sc.duration_s, sc.dt, False)
    run_id = new_run_id()
    out = Path(args.out) if args.out else default_log(sc, run_id)
    try:
        run = api.emulate(sc, clock=args.clock, out=out, run_id=run_id, progress=progress, timeout=args.timeout,
                          view_port=view_port, keys=args.keys or not args.no_auth, restart=args.restart)
    except EmulationError as exn:
        print(f"coopcruise: emulate: {exn}" + (f" (logs in {exn.logs})" if exn.logs else ""), file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        raise Interrupted(left_behind(out, out.with_suffix(".logs"))) from None
    summary, m = run.summary, run.metrics.model_dump()
    extra = {"clock": args.clock, "startup_s": round(summary.startup_s, 3), "launch_attempts": summary.attempts,
             "restarts": summary.restarts,
             "real_time_factor": round(summary.steps * sc.dt / max(summary.run_s, 1e-9), 2)}
    from ...bus.log.recorder import segments

    files = segments(summary.out)
    if len(files) > 1:  # a restarted recorder continued the log: read them as one
        extra["log_segments"] = [str(p) for p in files]
    print_summary(sc, summary, m, summary.out, args.json, extra)
    return run_status(summary.reason)


def _view_port(args) -> int | None:
    """emulate --view: the live view's port, checked free before anything starts; its
    line goes to stderr (stdout may be --json)."""
    if not (args.view or args.view_port is not None):
        return None
    from ..view import DEFAULT_PORT, connect_line, port_free

    port = DEFAULT_PORT if args.view_port is None else args.view_port
    if not 0 < port < 65536:
        raise UsageError(f"emulate: --view-port {port}: a port number, 1..65535")
    if not port_free(port):
        raise UsageError(f"emulate: --view-port {port}: the port is in use")
    print(connect_line(port), file=sys.stderr, flush=True)
    return port


def cmd_sweep(args) -> int:
    """The grid of --set value lists, every point and seed a run; exit 1 when a run failed
    (it is recorded with its reason: a rerun of the same command redoes it)."""
    from ..sweep import SweepError, counted, plan_sweep, run_sweep

    try:
        plan = plan_sweep(args.scenario, args.axes, seeds=args.seeds, engine=args.engine, clock=args.clock,
                          force=args.force)
        res = run_sweep(plan, args.out, jobs=args.jobs, scheduler=args.scheduler, timeout=args.timeout,
                        quiet=args.quiet, force=args.force)
    except SweepError as exn:
        raise UsageError(f"sweep: {exn}") from None
    print(f"sweep: {counted(res.runs, 'run')}: {res.ran} ran ({res.failed} failed), {res.skipped} done before; "
          f"{res.wall_s:.1f} s; report: {res.report}")
    return 1 if res.failed else 0


def cmd_bench(args) -> int:
    from ..bench import bench_emulate, bench_simulate, bench_solver, format_bench, platoon_of

    if args.what == "simulate":
        if args.repeat < 1:
            raise UsageError(f"bench: --repeat {args.repeat}: at least 1")
        sc = load_scenario(args.scenario or "paper-emu-nonsymmetric", args.overrides, None)
        res = bench_simulate(sc, repeat=args.repeat, progress=None if args.quiet else lambda s: print(s, file=sys.stderr))
        print(json.dumps(res, indent=2) if args.json else format_bench(res))
        return 0
    if args.what == "soak":
        from ..soak import NETWORK, bench_soak

        if args.duration <= 0:
            raise UsageError(f"bench soak: --duration {args.duration:g}: more than 0 s")
        sc = load_scenario(args.scenario or "paper-emu-nonsymmetric",
                           [*NETWORK, f"duration_s={args.duration:g}", *args.overrides], None)
        from ..emulate import EmulationError

        try:
            res = bench_soak(sc, keep=Path(args.log) if args.log else None,
                             progress=None if args.quiet else Progress(sc.duration_s, sc.dt, False))
        except EmulationError as exn:  # the soak's finding: one line, and the nodes' output kept
            print(f"coopcruise: bench soak: {exn}", file=sys.stderr)
            return 1
        print(json.dumps(res, indent=2) if args.json else format_bench(res))
        return 0 if res["lost_in_log"] == 0 and res["lost_at_receivers"] == 0 else 1
    if args.what == "emulate":
        sc = load_scenario(args.scenario or "paper-emu-nonsymmetric", args.overrides, None)
        if args.vehicles:
            sc = platoon_of(args.vehicles, load_scenario("paper-sim-nonsymmetric", args.overrides, None))
        res = bench_emulate(sc, args.clock, progress=None if args.quiet else Progress(sc.duration_s, sc.dt, False))
        print(json.dumps(res, indent=2) if args.json else format_bench(res))
        return 0
    # the figure is for Np = 20; a --set of its own still wins
    sc = load_scenario(args.scenario or "paper-sim-nonsymmetric", ["controller.Np=20", *args.overrides], None)
    res = bench_solver(sc, max_instances=args.instances, slsqp_instances=args.slsqp_instances,
                       progress=None if args.quiet else lambda s: print(s, file=sys.stderr))
    print(json.dumps(res, indent=2) if args.json else format_bench(res))
    return 0


def add_simulate(sub) -> None:
    p = sub.add_parser("simulate", help="run a scenario in one process, in virtual time")
    add_scenario_args(p)
    p.add_argument("--out", help="MCAP log to write (default runs/<scenario>-<controller>-<run id>.mcap)")
    p.add_argument("--quiet", action="store_true", help="no progress")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(fn=cmd_simulate)


def add_emulate(sub) -> None:
    p = sub.add_parser("emulate", help="every node its own process on Zenoh, in real time or lockstep")
    add_scenario_args(p)
    p.add_argument("--clock", choices=["realtime", "lockstep"], default="realtime",
                   help="realtime: the plant ticks every dt of wall time (default); lockstep: a barrier per "
                        "period in virtual time, deterministic, equal to simulate")
    p.add_argument("--out", help="MCAP log to write (default runs/<scenario>-<controller>-<run id>.mcap)")
    p.add_argument("--timeout", type=float, default=60.0, help="seconds any node may wait for a peer")
    p.add_argument("--quiet", action="store_true", help="no progress")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--view", action="store_true", help="serve the run live to Foxglove (a `view --run-id` beside the nodes)")
    p.add_argument("--view-port", type=int, help="the live view's WebSocket port (default 8765; implies --view)")
    p.add_argument("--keys", metavar="DIR", help="the nodes' credentials and access rules (coopcruise keys; "
                   "default: fresh ones for this run)")
    p.add_argument("--no-auth", action="store_true", help="no credentials, no access rules: any process on the "
                   "bus may join and publish")
    p.add_argument("--restart", type=int, default=0, metavar="N", help="start a node that dies again, at most N "
                   "times each: an agent rejoins the running run (in lockstep at the next window; one whose restarts are "
                   "spent is left behind), the recorder continues the log in a new segment (default 0: a dead node "
                   "fails the run)")
    p.set_defaults(fn=cmd_emulate)


def add_bench(sub) -> None:
    p = sub.add_parser("bench", help="benchmarks that print figures")
    p.add_argument("what", choices=["solver", "emulate", "simulate", "soak"])
    p.add_argument("--scenario", default=None,
                   help="solver: paper-sim-nonsymmetric; emulate, simulate and soak: paper-emu-nonsymmetric")
    p.add_argument("--clock", choices=["realtime", "lockstep"], default="realtime", help="emulate: the clock")
    p.add_argument("--vehicles", type=int, help="emulate: an N-vehicle chain of Table 1's vehicles instead")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="PATH=VALUE")
    p.add_argument("--instances", type=int, default=2000, help="bargaining instances to time")
    p.add_argument("--slsqp-instances", type=int, default=200, help="of which also solved by SLSQP")
    p.add_argument("--repeat", type=int, default=3, help="simulate: runs to take the median of")
    p.add_argument("--duration", type=float, default=3600.0, help="soak: seconds of real time (default 3600)")
    p.add_argument("--log", metavar="PATH", help="soak: keep the run's log here (default: removed)")
    p.add_argument("--json", action="store_true", help="print the figures as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress")
    p.set_defaults(fn=cmd_bench)


def add_sweep(sub) -> None:
    p = sub.add_parser("sweep", help="run a grid of overrides (delay x jitter, loss, ...) and gather metrics, "
                                     "heatmaps and a report")
    p.add_argument("scenario", help="preset name or path to a scenario TOML file")
    p.add_argument("--set", dest="axes", action="append", default=[], metavar="PATH=V1,V2,...",
                   help="an axis of the grid (repeatable): a value list, or a range START:STOP:STEP with the stop "
                        "included (network.v2v.delay_ms=0:200:50 is 0,50,100,150,200); one value is a fixed override")
    p.add_argument("--seeds", type=int, default=1,
                   help="network seeds per point: the point's scenario seed + 0..N-1 (default 1)")
    p.add_argument("--engine", choices=["simulate", "emulate"], default="simulate",
                   help="simulate: one process per run, virtual time (default); emulate: every node its own process")
    p.add_argument("--clock", choices=["realtime", "lockstep"], default=None,
                   help="with --engine emulate: realtime (default) or lockstep")
    p.add_argument("--jobs", type=int, default=None,
                   help="runs at once on this machine (default: every core for simulate; a quarter of them for "
                        "emulate, whose runs are each n_vehicles + 3 processes that must keep up with real time)")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="run on the Dask cluster at ADDRESS (tcp://HOST:8786) instead of the local pool; the logs "
                        "come back to --out")
    p.add_argument("--timeout", type=float, default=None,
                   help="wall-time limit of one run in seconds (default 600 + its duration); past it the run fails")
    p.add_argument("--out", required=True, metavar="DIR",
                   help="folder for the logs, metrics.csv, summary.csv, the figures and report.md")
    p.add_argument("--force", action="store_true",
                   help="run a grid of over 10,000 runs; replace another sweep in DIR")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(fn=cmd_sweep)


def cmd_string_stability(args) -> int:
    """The sine manoeuvre over a band of frequencies; exit 1 when a run failed, 0 otherwise
    (string stable or not: the verdict is the result, in report.md)."""
    from ..string_stability import run_string_stability, verdict_text
    from ..sweep import SweepError

    try:
        res = run_string_stability(args.scenario, args.freqs, args.out, amplitude=args.amplitude, sets=args.overrides,
                                   engine=args.engine, clock=args.clock, jobs=args.jobs, scheduler=args.scheduler,
                                   transient_s=args.transient, cycles=args.cycles, ramp_cycles=args.ramp_cycles,
                                   timeout=args.timeout, quiet=args.quiet)
    except SweepError as exn:
        raise UsageError(f"string-stability: {exn}") from None
    print(f"string-stability: {verdict_text(res.stable, res.peaks)}; report: {res.report}")
    return 1 if res.failed else 0


def add_string_stability(sub) -> None:
    p = sub.add_parser("string-stability", help="the leader's sine over a band of frequencies: |Gamma(jw)| vehicle "
                                                "to vehicle, the peaks and the verdict")
    p.add_argument("scenario", help="preset name or path to a scenario TOML file")
    p.add_argument("--freqs", required=True, metavar="START:STOP:STEP",
                   help="the frequencies (Hz): a range with the stop included, or f1,f2,...")
    p.add_argument("--amplitude", type=float, default=1.0, help="the leader's speed amplitude (m/s, default 1)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="PATH=VALUE",
                   help="an override of the scenario (repeatable)")
    p.add_argument("--engine", choices=["simulate", "emulate"], default="simulate")
    p.add_argument("--clock", choices=["realtime", "lockstep"], default=None, help="with --engine emulate")
    p.add_argument("--jobs", type=int, default=None, help="runs at once on this machine (as sweep)")
    p.add_argument("--scheduler", metavar="ADDRESS", help="run on the Dask cluster at ADDRESS")
    p.add_argument("--transient", type=float, default=20.0, help="seconds left out of the fit (default 20)")
    p.add_argument("--cycles", type=float, default=4.0,
                   help="periods of the lowest frequency after the transient (default 4): the run's length")
    p.add_argument("--ramp-cycles", type=float, default=0.0, help="periods over which the sine ramps in")
    p.add_argument("--timeout", type=float, default=None, help="wall-time limit of one run (s)")
    p.add_argument("--out", required=True, metavar="DIR", help="folder for the runs, gains.csv, peaks.csv, "
                   "magnitude.png and report.md")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(fn=cmd_string_stability)
