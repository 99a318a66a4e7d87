"""The `coopcruise` command line. Argument parsing only: each command calls a typed
function. Bad input (a scenario, a log, an option) is one line on stderr and exit 2."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

# One OpenBLAS thread in every coopcruise process, set before numpy loads (a value the
# user set stands): the solves' products are of a few dozen rows, and OpenBLAS's threads
# only take the cores from the other processes of a sweep or an emulation (a 5 x 5 sweep
# on 2 cores, 2 workers: 29.0-29.6 s with them, 27.8-27.9 s without). Every process the
# command starts inherits it: sweep workers, emulated nodes, containers' commands.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from ..bus.engine.clock import stalls_count, stopwatch  # noqa: E402
from .progress import ProgressLine  # noqa: E402
from ..scenarios.load import ScenarioError, load_scenario, preset_names  # noqa: E402
from ..scenarios.schema import CONTROLLER_KINDS  # noqa: E402

EXIT_USAGE = 2


class UsageError(ValueError):
    pass


class Progress:
    """Step / total and the real-time factor on stderr; silent with --quiet."""

    def __init__(self, total_s: float, dt: float, quiet: bool):
        self.quiet = quiet
        self.dt = dt
        self.total_s = total_s
        self.t0 = stopwatch()
        self._line = ProgressLine()
        self._started = False
        self._k0 = 0

    def __call__(self, k: int, n: int, final: bool = False) -> None:
        """Step k of n done (`final`: the run ended there)."""
        if self.quiet:
            return
        if not self._started:
            self._started = True
            self.t0 = stopwatch()  # the rate counts from the first step, not from start-up
            self._k0 = k
        wall = stopwatch() - self.t0
        rtf = ((k - self._k0) * self.dt) / wall if wall > 0 else float("inf")
        self._line.show(k, n, f"step {k}/{n}  t={k * self.dt:.1f}s  {rtf:.1f}x real time", final)


def _add_scenario_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", help="preset name or path to a scenario TOML file")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="PATH=VALUE",
                   help="override a field (repeatable), e.g. --set controller.kind=centralized; controller kinds: "
                        "bargaining, centralized-bargaining, centralized, decentralized, linear-consensus")
    p.add_argument("--seed", type=int, default=None, help="seed of the network model (default: the scenario's)")


def _add_zenoh_args(p: argparse.ArgumentParser, who: str = "", keys: str | None = None) -> None:
    """The Zenoh endpoint options (`who`: the help's prefix, e.g. "live: "); `keys`: the
    help of --zenoh-keys, for commands that take a keys folder."""
    p.add_argument("--mode", choices=["peer", "client"], help=f"{who}Zenoh mode (env COOPCRUISE_ZENOH_MODE, default peer)")
    p.add_argument("--connect", action="append", help=f"{who}Zenoh endpoint to connect to (env COOPCRUISE_ZENOH_CONNECT)")
    p.add_argument("--listen", action="append", help=f"{who}Zenoh endpoint to listen on (env COOPCRUISE_ZENOH_LISTEN)")
    p.add_argument("--zenoh-config", help=f"{who}Zenoh JSON5 config file (env COOPCRUISE_ZENOH_CONFIG)")
    if keys is not None:
        p.add_argument("--zenoh-keys", metavar="DIR", help=f"{who}{keys} (env COOPCRUISE_ZENOH_KEYS)")


def _endpoints(args):
    """The Zenoh endpoints of the options `_add_zenoh_args` gave, over the environment."""
    from ..bus.zenoh.bus import endpoints_from_env

    return endpoints_from_env(args.mode, args.connect, args.listen, args.zenoh_config, getattr(args, "zenoh_keys", None))


class Interrupted(KeyboardInterrupt):
    """Ctrl-C, with where the run's partial output is (the message)."""


def _left_behind(log: Path, logs: Path | None = None) -> str:
    """What an interrupted run leaves, as it is: its log (none when it was stopped before
    the run began), and the nodes' output."""
    said = [f"the log so far: {log}" if log.exists() else "stopped before the run began: no log"]
    if logs is not None and logs.exists():
        said.append(f"the nodes' output: {logs}")
    return "; ".join(said)


def cmd_simulate(args) -> int:
    from ..bus.log.recorder import McapRecorder
    from .metrics import compute_metrics
    from .runlog import default_log, written_run
    from .heap import settle_heap
    from .simulate import new_run_id, simulate

    sc = load_scenario(args.scenario, args.overrides, args.seed)
    settle_heap()
    run_id = new_run_id()
    out = Path(args.out) if args.out else default_log(sc, run_id)
    progress = Progress(sc.duration_s, sc.dt, args.quiet)
    try:
        with McapRecorder.to_path(out, keep=True) as rec:  # the run as written: not read back
            summary = simulate(sc, rec.write, run_id=run_id, progress=progress)
    except KeyboardInterrupt:
        raise Interrupted(_left_behind(out)) from None
    m = compute_metrics(written_run(out, rec.kept))
    _print_summary(sc, summary, m, out, args.json, {"messages": summary.messages})
    return 0


def _print_summary(sc, summary, m, out, as_json: bool, extra: dict | None = None) -> None:
    if as_json:
        print(json.dumps({"log": str(out), "wall_s": summary.wall_s, **(extra or {}), **m}, indent=2))
        return
    print(f"{sc.name}: {sc.controller.kind}, {sc.n_vehicles} vehicles, {summary.steps} steps "
          f"({summary.reason}{': ' + summary.detail if summary.detail else ''}) in {summary.wall_s:.2f} s wall")
    sync = {True: "synchronized", False: "NOT synchronized", None: "no verdict (the run did not finish)"}[m["synchronized"]]
    agree = m["agreement_time_s"]
    print(f"  {sync}: final sync error {m['sync_error_final']:.3g} (initial {m['sync_error_initial']:.3g}), "
          f"agreement {f'at {agree:.1f} s' if agree is not None else 'never reached'}")
    if m["bargain_reached"] is not None:
        verdict = {True: "reached", False: "NOT reached", None: "no verdict"}[m["bargain_reached"]]
        print(f"  bargain {verdict}; vehicle-steps agreed "
              f"{m['agreed_steps']}, disagreement {m['disagreement_steps']}, fallback {m['fallback_steps']}")
    if m["max_kkt_residual"] is not None:
        what = "bargains" if sc.controller.kind in ("bargaining", "centralized-bargaining") else "QPs"
        print(f"  certified vehicle-steps: {m['certified_optimal_steps']} optimal, {m['certified_infeasible_steps']} "
              f"infeasible {what}; max KKT residual {m['max_kkt_residual']:.1e}")
    line = f"  solve p50 {m['solve_ms_p50']:.3f} ms, p99 {m['solve_ms_p99']:.3f} ms; deadline misses {m['deadline_misses']}"
    if m["min_gap_m"] is not None:
        line += f"; min gap {m['min_gap_m']:.2f} m; max speed {m['speed_max']:.2f} m/s"
    print(line)
    for k, v in (extra or {}).items():
        print(f"  {k}: {v}")
    print(f"  log: {out}")


def cmd_emulate(args) -> int:
    from . import starter

    if starter.enabled():  # started already by the console command (tools.console), or here
        starter.shared(solvers=stalls_count(args.clock))  # its imports go on beside the launcher's own
    from ..bus.run import new_run_id
    from .emulate import EmulationError, emulate
    from .metrics import compute_metrics
    from .runlog import default_log

    sc = load_scenario(args.scenario, args.overrides, args.seed)
    view_port = _view_port(args)
    progress = None if args.quiet else Progress(sc.duration_s, sc.dt, False)
    run_id = new_run_id()
    out = Path(args.out) if args.out else default_log(sc, run_id)
    try:
        summary = emulate(sc, clock=args.clock, out=out, run_id=run_id, progress=progress, timeout=args.timeout,
                          view_port=view_port, keys=args.keys or not args.no_auth, restart=args.restart)
    except EmulationError as exn:
        print(f"coopcruise: emulate: {exn}" + (f" (logs in {exn.logs})" if exn.logs else ""), file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        raise Interrupted(_left_behind(out, out.with_suffix(".logs"))) from None
    m = compute_metrics(summary.run_data())
    extra = {"clock": args.clock, "startup_s": round(summary.startup_s, 3), "launch_attempts": summary.attempts,
             "restarts": summary.restarts,
             "real_time_factor": round(summary.steps * sc.dt / max(summary.run_s, 1e-9), 2)}
    from ..bus.log.recorder import segments

    files = segments(summary.out)
    if len(files) > 1:  # a restarted recorder continued the log: read them as one
        extra["log_segments"] = [str(p) for p in files]
    _print_summary(sc, summary, m, summary.out, args.json, extra)
    return 0


def _view_port(args) -> int | None:
    """emulate --view: the live view's port, checked free before anything starts; its
    line goes to stderr (stdout may be --json)."""
    if not (args.view or args.view_port is not None):
        return None
    from .view import DEFAULT_PORT, connect_line, port_free

    port = DEFAULT_PORT if args.view_port is None else args.view_port
    if not 0 < port < 65536:
        raise UsageError(f"emulate: --view-port {port}: a port number, 1..65535")
    if not port_free(port):
        raise UsageError(f"emulate: --view-port {port}: the port is in use")
    print(connect_line(port), file=sys.stderr, flush=True)
    return port


def cmd_view(args) -> int:
    """A log played to Foxglove, or a live run forwarded from Zenoh (tools/view.py)."""
    import signal
    import threading

    import zenoh

    from .view import FoxgloveView, ViewError, connect_line, layout_json, log_topics, run_channels, serve_live, serve_log

    if args.layout is not None:
        if args.log or args.run_id:
            raise UsageError("view: --layout N prints the layout for N vehicles; it takes no log or run")
        if args.layout < 1:
            raise UsageError(f"view: --layout {args.layout}: a number of vehicles, at least 1")
        sys.stdout.write(layout_json(args.layout))
        return 0
    run_id = args.run_id or (None if args.log else os.environ.get("COOPCRUISE_RUN_ID"))
    if bool(args.log) == bool(run_id):
        raise UsageError("view: give a log (RUN.mcap) or --run-id ID (env COOPCRUISE_RUN_ID), one of them")
    if not args.speed > 0:
        raise UsageError(f"view: --speed {args.speed}: must be positive")
    if args.log:
        from .runlog import read_run

        msgs, meta, _sc = read_run(args.log)
        name, then, channels = f"coopcruise {meta.header.run_id}", "; playback starts when a client subscribes", \
            log_topics(msgs)
    else:
        ep = _endpoints(args)
        if not (ep.connect or ep.listen or ep.config_file):
            raise UsageError("view --run-id: say where the run is: --connect EP (a node or the router), "
                             "--listen EP or --zenoh-config FILE (or their COOPCRUISE_ZENOH_* variables)")
        if args.vehicles is not None and args.vehicles < 1:
            raise UsageError(f"view: --vehicles {args.vehicles}: a number of vehicles, at least 1")
        # channels made before the server starts are in a client's first advertise (one made
        # while a client connects may refuse its subscription)
        name, then = f"coopcruise {run_id} (live)", ""
        channels = run_channels(run_id, args.vehicles) if args.vehicles else []
    try:
        view = FoxgloveView(args.port, args.host, name=name, topics=channels)
    except ViewError as exn:
        raise UsageError(str(exn)) from None
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda signum, frame: stop.set())
    with view:
        print(connect_line(view.port, then), flush=True)
        try:
            if args.log:
                return serve_log(view, msgs, args.speed, args.exit_when_done, stop)
            return serve_live(view, run_id, ep, stop)
        except KeyboardInterrupt:  # Ctrl-C is how a view ends
            return 0
        except zenoh.ZError as exn:  # the router never came
            print(f"coopcruise: view: {str(exn).splitlines()[0]}", file=sys.stderr)
            return 1


def cmd_node(args) -> int:
    """One node of an emulation. With COOPCRUISE_PROFILE=DIR set, the node writes its
    cProfile statistics to DIR/<role>[-<vehicle>].prof when it ends."""
    profile_dir = os.environ.get("COOPCRUISE_PROFILE")
    if not profile_dir:
        return _run_node_reporting(args)
    import cProfile

    prof = cProfile.Profile()
    try:
        return prof.runcall(_run_node_reporting, args)
    finally:
        Path(profile_dir).mkdir(parents=True, exist_ok=True)
        suffix = f"-{args.vehicle}" if args.role == "agent" else ""
        prof.dump_stats(str(Path(profile_dir) / f"{args.role}{suffix}.prof"))


def _run_node_reporting(args) -> int:
    """The node, with a peer or router that never came, or a coordinator that gave up,
    as one line and exit 1."""
    import zenoh

    from ..bus.zenoh.runtime import NodeRuntime, NodeTimeout, RunAborted

    try:
        return _run_node(args)
    except NodeTimeout as exn:
        print(f"coopcruise: {exn}", file=sys.stderr, flush=True)
        if isinstance(exn, RunAborted):
            NodeRuntime.linger_aborted()
        return 1
    except zenoh.ZError as exn:  # the router never came
        print(f"coopcruise: node {args.role}: {str(exn).splitlines()[0]}", file=sys.stderr)
        return 1


def _run_node(args) -> int:
    from ..bus.zenoh import denials
    from .heap import settle_heap

    settle_heap()  # the node's loop runs from here (a forked node's imports are frozen already)
    ep = _endpoints(args)

    # a peer applies the rules to what reaches it (an intruder reaches only the peer it
    # dials), a client may be denied: every node with keys counts what they deny
    denials.start_log(count=bool(ep.keys))
    run_id = args.run_id or os.environ.get("COOPCRUISE_RUN_ID")
    if not run_id:
        raise UsageError(f"node {args.role}: --run-id (or COOPCRUISE_RUN_ID) is required")
    if args.role == "coordinator":
        return _run_coordinator(args, run_id, ep)
    if args.scenario or args.overrides or args.seed is not None or args.clock:
        raise UsageError(f"node {args.role}: takes no scenario or clock: it runs the one the coordinator sends")
    if args.role == "plant":
        from ..plant.main import main as plant_main
        return plant_main(run_id, ep, args.timeout)
    if args.role == "agent":
        if args.vehicle is None:
            raise UsageError("node agent: --vehicle is required")
        from ..agents.main import NoSuchVehicle, main as agent_main
        try:
            return agent_main(run_id, args.vehicle, ep, args.timeout, rejoin=args.rejoin)
        except NoSuchVehicle as exn:
            raise UsageError(str(exn)) from None
    from ..bus.log.node import main as recorder_main
    if args.out and args.out_dir:
        raise UsageError("node recorder: --out or --out-dir, not both")
    # --out-dir: one file per run, named by its start time and run id (bus.log.node)
    out = None if args.out_dir else Path(args.out or f"runs/{run_id}.mcap")
    (Path(args.out_dir) if args.out_dir else out.parent).mkdir(parents=True, exist_ok=True)
    hand_over = None
    if args.run_data:
        from .runlog import RunHandOver

        hand_over = RunHandOver(args.run_data)
    return recorder_main(run_id, out, ep, args.timeout, hand_over, args.out_dir)


def _run_coordinator(args, run_id: str, ep) -> int:
    """The coordinator: the scenario from the command line or COOPCRUISE_SCENARIO,
    COOPCRUISE_SET (whitespace-separated PATH=VALUE), COOPCRUISE_SEED, COOPCRUISE_CLOCK.
    A bad scenario is one line, exit 2, after telling the waiting nodes to give up."""
    from ..bus.coordinator import abort, main as coordinator_main

    env = os.environ
    scenario = args.scenario or env.get("COOPCRUISE_SCENARIO") or "paper-emu-nonsymmetric"
    overrides = list(args.overrides) or env.get("COOPCRUISE_SET", "").split()
    seed = args.seed if args.seed is not None else (int(env["COOPCRUISE_SEED"]) if env.get("COOPCRUISE_SEED") else None)
    clock = args.clock or env.get("COOPCRUISE_CLOCK") or "realtime"
    try:
        if clock not in ("realtime", "lockstep"):
            raise UsageError(f"COOPCRUISE_CLOCK: {clock!r}: must be realtime or lockstep")
        sc = load_scenario(scenario, overrides, seed)
    except (ScenarioError, UsageError) as exn:
        abort(run_id, ep, f"failed: {exn}")
        raise
    return coordinator_main(sc, run_id, clock, ep, args.timeout, log=lambda m: print(m, flush=True))


def cmd_router(args) -> int:
    from ..bus.zenoh.router import main as router_main

    run_id = args.run_id or (os.environ.get("COOPCRUISE_RUN_ID") if args.exit_after_run else None)
    if args.exit_after_run and not run_id:
        raise UsageError("router: --exit-after-run needs --run-id or COOPCRUISE_RUN_ID")
    keys = args.zenoh_keys or os.environ.get("COOPCRUISE_ZENOH_KEYS") or None
    listen = args.listen or ["tcp/0.0.0.0:7447"]
    if any(e.startswith("tls/") for e in listen):
        from ..bus.zenoh.access import ROUTER_CERT, ROUTER_KEY

        missing = [f for f in (ROUTER_CERT, ROUTER_KEY) if not keys or not (Path(keys) / f).is_file()]
        if missing:
            raise UsageError(f"router: --listen {listen[0]}: {Path(keys or '.') / missing[0]}: no such file "
                             "(a tls/ endpoint needs the keys folder of coopcruise keys, --zenoh-keys)")
    from ..bus.zenoh import denials

    denials.start_log(count=bool(keys))  # with keys the router applies the rules: it counts what they deny
    return router_main(listen, run_id, log=lambda m: print(m, flush=True), keys=keys)


def cmd_keys(args) -> int:
    from ..bus.zenoh.access import roles, write_keys

    if args.vehicles is not None and args.scenario:
        raise UsageError("keys: a scenario or --vehicles, not both")
    n = args.vehicles if args.vehicles is not None else load_scenario(args.scenario or "paper-emu-nonsymmetric").n_vehicles
    if n < 1:
        raise UsageError(f"keys: --vehicles {n}: at least 1")
    out = Path(args.out)
    if out.exists() and any(out.iterdir()) and not args.force:
        raise UsageError(f"keys: {out}: not empty (--force replaces its keys)")
    write_keys(out, roles(n))
    print(f"{out}: credentials, access rules and the router's TLS certificate for {', '.join(roles(n))} "
          "(keep this folder private)")
    return 0


def cmd_compose(args) -> int:
    from .compose import compose_file

    sc = load_scenario(args.scenario, args.overrides, args.seed)
    sys.stdout.write(compose_file(sc, args.scenario, args.overrides, args.seed))
    return 0


def cmd_replay(args) -> int:
    from .replay import check, format_report, plot_counterfactual
    from .runlog import read_run

    if args.check == args.bus:
        raise UsageError("replay: say what to do: --check (re-execute every decision against its recorded inputs) "
                         "or --bus (publish the run again on Zenoh)")
    msgs, meta, sc = read_run(args.log)
    if args.bus:
        return _replay_bus(args, msgs, meta)
    if args.vehicle is not None and not 0 <= args.vehicle < sc.n_vehicles:
        raise UsageError(f"replay: --vehicle {args.vehicle}: the run has vehicles 0..{sc.n_vehicles - 1}")
    rep = check(sc, meta.header.run_id, msgs, vehicle=args.vehicle, from_step=args.from_step, controller=args.controller)
    counterfactual = rep.controller != rep.recorded_controller
    out = {**rep.summary()}
    if counterfactual:
        folder = Path(args.out or Path(args.log).with_suffix(""))
        folder.mkdir(parents=True, exist_ok=True)
        png = folder / f"replay-{rep.controller}.png"
        plot_counterfactual(rep, sc.dt, png)
        out["plot"] = str(png)
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        print(format_report(rep))
        if counterfactual:
            print(f"  plot: {out['plot']}")
    return 0 if counterfactual or rep.reproduced else 1


def _replay_bus(args, msgs, meta) -> int:
    import math

    from ..bus.run import new_run_id
    from .republish import ReplayTimeout, main as republish_main

    try:
        speed = math.inf if args.speed == "max" else float(args.speed)
    except ValueError:
        raise UsageError(f"replay: --speed {args.speed}: a factor (2 = twice the recorded pace) or max") from None
    if not speed > 0:
        raise UsageError(f"replay: --speed {args.speed}: must be positive")
    run_id = args.run_id or new_run_id()
    ep = _endpoints(args)
    progress = None if args.quiet else _Count("replay")
    try:
        done = republish_main(msgs, meta, run_id, ep, speed, tuple(args.wait_for), args.timeout, progress,
                              log=lambda m: print(m, file=sys.stderr, flush=True))
    except ReplayTimeout as exn:
        print(f"coopcruise: {exn}", file=sys.stderr)
        return 1
    out = {"run_id": run_id, "replay_of": meta.header.run_id, "messages": done.messages,
           "wall_s": round(done.wall_s, 3), "received_s": None if done.received_s is None else round(done.received_s, 3),
           "messages_per_s": round(done.rate, 1), "max_late_s": round(done.late_s, 4)}
    took = done.wall_s if done.received_s is None else done.received_s
    print(json.dumps(out, indent=2) if args.json else
          f"replayed {done.messages} messages of run {meta.header.run_id} as run {run_id} in {took:.2f} s "
          f"({done.rate:.0f} messages/s{', all received by ' + ', '.join(args.wait_for) if args.wait_for else ''}; "
          f"at most {done.late_s * 1e3:.1f} ms behind pace)")
    return 0


class _Count:
    """n / total on stderr."""

    def __init__(self, what: str):
        self.what, self._line = what, ProgressLine()

    def __call__(self, n: int, total: int) -> None:
        self._line.show(n, total, f"{self.what}: {n}/{total}")


def cmd_metrics(args) -> int:
    from .metrics import compute_metrics, format_metrics
    from .runlog import load_run

    m = compute_metrics(load_run(args.log))
    print(json.dumps(m, indent=2) if args.json else format_metrics(m))
    return 0


def cmd_plot(args) -> int:
    from .plots import plot_compare, plot_run
    from .runlog import load_run

    runs = [load_run(p) for p in args.logs]
    if args.compare:
        written = plot_compare(runs, args.out)
    else:
        if len(runs) > 1:
            raise UsageError("plot: several logs need --compare (or plot them one at a time)")
        written = plot_run(runs[0], args.out)
    for p in written:
        print(p)
    return 0


def cmd_export(args) -> int:
    from .export import default_out_dir, tables, write_tables
    from .runlog import read_run

    msgs, _meta, _sc = read_run(args.log)
    for p in write_tables(tables(msgs), args.out or default_out_dir(args.log), args.format):
        print(p)
    return 0


def cmd_bench(args) -> int:
    from .bench import bench_emulate, bench_simulate, bench_solver, format_bench, platoon_of

    if args.what == "simulate":
        if args.repeat < 1:
            raise UsageError(f"bench: --repeat {args.repeat}: at least 1")
        sc = load_scenario(args.scenario or "paper-emu-nonsymmetric", args.overrides, None)
        res = bench_simulate(sc, repeat=args.repeat, progress=None if args.quiet else lambda s: print(s, file=sys.stderr))
        print(json.dumps(res, indent=2) if args.json else format_bench(res))
        return 0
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


def cmd_presets(args) -> int:
    for name in preset_names():
        print(name)
    return 0


def cmd_scenario(args) -> int:
    sc = load_scenario(args.scenario, args.overrides, args.seed)
    print(json.dumps(sc.model_dump(mode="json"), indent=2))
    return 0


def cmd_sweep(args) -> int:
    """The grid of --set value lists, every point and seed a run; exit 1 when a run failed
    (it is recorded with its reason: a rerun of the same command redoes it)."""
    from .sweep import SweepError, counted, plan_sweep, run_sweep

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


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="coopcruise", description="Cooperative cruise control by Nash-bargaining MPC")
    sub = ap.add_subparsers(dest="command", required=True)

    p = sub.add_parser("simulate", help="run a scenario in one process, in virtual time")
    _add_scenario_args(p)
    p.add_argument("--out", help="MCAP log to write (default runs/<scenario>-<controller>-<run id>.mcap)")
    p.add_argument("--quiet", action="store_true", help="no progress")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(fn=cmd_simulate)

    p = sub.add_parser("emulate", help="every node its own process on Zenoh, in real time or lockstep")
    _add_scenario_args(p)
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
                   "times each: an agent rejoins the running run (real time; in lockstep the run goes on without it), "
                   "the recorder continues the log in a new segment (default 0: a dead node fails the run)")
    p.set_defaults(fn=cmd_emulate)

    p = sub.add_parser("view", help="serve a run to Foxglove over its WebSocket protocol: a log, or live from Zenoh")
    p.add_argument("log", nargs="?", help="MCAP log to play (or --run-id for a live run)")
    p.add_argument("--run-id", help="live: the run to follow on Zenoh, coopcruise/<run id>/** (env COOPCRUISE_RUN_ID)")
    p.add_argument("--port", type=int, default=8765, help="WebSocket port (default 8765; 0 picks a free one)")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1; 0.0.0.0 for others)")
    p.add_argument("--speed", type=float, default=1.0, help="log: play this many times faster than recorded")
    p.add_argument("--exit-when-done", action="store_true", help="log: end once played instead of serving until Ctrl-C")
    p.add_argument("--layout", type=int, metavar="N", help="print the Foxglove layout for N vehicles and exit")
    p.add_argument("--vehicles", type=int, metavar="N", help="live: the run's number of vehicles, if known: their "
                   "channels are there from the start (otherwise from run/meta on)")
    _add_zenoh_args(p, "live: ", keys="a keys folder (coopcruise keys): connect as the view")
    p.set_defaults(fn=cmd_view)

    p = sub.add_parser("node", help="one node of an emulation (what containers and other hosts run)")
    p.add_argument("role", choices=["coordinator", "plant", "agent", "recorder"])
    p.add_argument("scenario", nargs="?", help="coordinator: preset name or scenario file (env COOPCRUISE_SCENARIO, "
                   "default paper-emu-nonsymmetric); the other roles run the scenario the coordinator sends")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="PATH=VALUE",
                   help="coordinator: override a field (env COOPCRUISE_SET, whitespace-separated)")
    p.add_argument("--seed", type=int, default=None, help="coordinator: network seed (env COOPCRUISE_SEED)")
    p.add_argument("--run-id", help="the run's id: its key expressions are coopcruise/<run id>/** (env COOPCRUISE_RUN_ID)")
    p.add_argument("--vehicle", type=int, help="agent: the vehicle it controls")
    p.add_argument("--rejoin", action="store_true", help="agent: join a run that is already going (after a restart): "
                   "the scenario and its own last plan come from the run's coordinator")
    p.add_argument("--clock", choices=["realtime", "lockstep"], help="coordinator: the clock (env COOPCRUISE_CLOCK, default realtime)")
    _add_zenoh_args(p, keys="a keys folder (coopcruise keys): authenticate as this node and, holding the "
                    "dictionary, check the others and apply the access rules")
    p.add_argument("--out", help="recorder: the MCAP file (default runs/<run id>.mcap)")
    p.add_argument("--out-dir", help="recorder: a folder for <start time>-<run id>.mcap")
    p.add_argument("--run-data", metavar="FILE", help="recorder: once the log is complete, also write the run "
                   "as read from it (tools.runlog.save_run), for a launcher that need not read it back")
    p.add_argument("--timeout", type=float, default=60.0)
    p.set_defaults(fn=cmd_node)

    p = sub.add_parser("router", help="a Zenoh router for nodes in client mode (containers, several hosts)")
    p.add_argument("--listen", action="append", help="endpoint to listen on (default tcp/0.0.0.0:7447)")
    p.add_argument("--run-id", help="end with this run (env COOPCRUISE_RUN_ID when --exit-after-run)")
    p.add_argument("--exit-after-run", action="store_true", help="end with the run of COOPCRUISE_RUN_ID")
    p.add_argument("--zenoh-keys", metavar="DIR", help="a keys folder (coopcruise keys): check every client's "
                   "password and apply the access rules (env COOPCRUISE_ZENOH_KEYS)")
    p.set_defaults(fn=cmd_router)

    p = sub.add_parser("keys", help="per-node credentials and access rules for a run's roles (compose, several hosts)")
    p.add_argument("scenario", nargs="?", help="preset or scenario file, for its number of vehicles "
                   "(default paper-emu-nonsymmetric)")
    p.add_argument("--vehicles", type=int, help="the number of vehicles instead of a scenario")
    p.add_argument("--out", required=True, help="folder to write (private; never commit it)")
    p.add_argument("--force", action="store_true", help="replace the keys in a folder that has some")
    p.set_defaults(fn=cmd_keys)

    p = sub.add_parser("compose", help="print a docker-compose file for a scenario (one agent service per vehicle)")
    _add_scenario_args(p)
    p.set_defaults(fn=cmd_compose)

    p = sub.add_parser("replay", help="re-execute a recorded run's decisions against their recorded inputs")
    p.add_argument("log")
    p.add_argument("--check", action="store_true", help="re-execute each decision and compare it with the recorded one")
    p.add_argument("--vehicle", type=int, help="only this vehicle's decisions")
    p.add_argument("--from-step", type=int, default=0, help="from this step on (a decision needs only its own inputs)")
    p.add_argument("--controller", choices=list(CONTROLLER_KINDS),
                   help="another controller on the same inputs (a counterfactual)")
    p.add_argument("--out", help="counterfactual: folder for the comparison plot (default: beside the log)")
    p.add_argument("--bus", action="store_true", help="publish the recorded messages again on Zenoh, in log order, "
                   "under a new run id whose run/meta names the original")
    p.add_argument("--speed", default="1", help="bus: X times the recorded pace, or max (default 1)")
    p.add_argument("--run-id", help="bus: the replay's run id (default: a new one)")
    p.add_argument("--wait-for", action="append", default=[], metavar="NODE",
                   help="bus: wait for this node's hello under the new run id first, and its bye at the end "
                        "(e.g. recorder), repeatable")
    _add_zenoh_args(p, "bus: ")
    p.add_argument("--timeout", type=float, default=60.0, help="bus: seconds to wait for the --wait-for nodes")
    p.add_argument("--quiet", action="store_true", help="bus: no progress")
    p.add_argument("--json", action="store_true")
    p.set_defaults(fn=cmd_replay)

    p = sub.add_parser("metrics", help="figures of merit of a recorded run")
    p.add_argument("log")
    p.add_argument("--json", action="store_true")
    p.set_defaults(fn=cmd_metrics)

    p = sub.add_parser("plot", help="the paper's figures of one or several runs, as PNG")
    p.add_argument("logs", nargs="+")
    p.add_argument("--out", required=True, help="folder for the PNG files")
    p.add_argument("--compare", action="store_true", help="several runs side by side")
    p.set_defaults(fn=cmd_plot)

    p = sub.add_parser("export", help="a run's log as tables: states, commands, plans, network (CSV or Parquet)")
    p.add_argument("log", help="the run's MCAP log")
    p.add_argument("--format", choices=["csv", "parquet"], default="csv", help="file format (default csv)")
    p.add_argument("--out", metavar="DIR", help="folder for states, commands, plans and network.<format> "
                   "(default: beside the log, RUN-export/ for RUN.mcap)")
    p.set_defaults(fn=cmd_export)

    p = sub.add_parser("bench", help="benchmarks that print figures")
    p.add_argument("what", choices=["solver", "emulate", "simulate"])
    p.add_argument("--scenario", default=None,
                   help="solver: paper-sim-nonsymmetric; emulate and simulate: paper-emu-nonsymmetric")
    p.add_argument("--clock", choices=["realtime", "lockstep"], default="realtime", help="emulate: the clock")
    p.add_argument("--vehicles", type=int, help="emulate: an N-vehicle chain of Table 1's vehicles instead")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="PATH=VALUE")
    p.add_argument("--instances", type=int, default=2000, help="bargaining instances to time")
    p.add_argument("--slsqp-instances", type=int, default=200, help="of which also solved by SLSQP")
    p.add_argument("--repeat", type=int, default=3, help="simulate: runs to take the median of")
    p.add_argument("--json", action="store_true", help="print the figures as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress")
    p.set_defaults(fn=cmd_bench)

    p = sub.add_parser("presets", help="list the built-in scenarios")
    p.set_defaults(fn=cmd_presets)

    p = sub.add_parser("scenario", help="print a scenario fully resolved (after --set)")
    _add_scenario_args(p)
    p.set_defaults(fn=cmd_scenario)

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
    return ap


def main(argv: list[str] | None = None) -> int:
    from ..bus.zenoh.access import KeysError
    from .runlog import LogError

    args = build_parser().parse_args(argv)
    try:
        return args.fn(args)
    except (ScenarioError, LogError, UsageError, KeysError) as exn:
        print(f"coopcruise: {exn}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt as exn:  # Interrupted says where what was done so far is
        print(f"coopcruise: interrupted{'; ' + str(exn) if isinstance(exn, Interrupted) else ''}", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `coopcruise ... | head`: the reader has what it wanted
        sys.stderr.close()
        return 0


if __name__ == "__main__":
    sys.exit(main())
