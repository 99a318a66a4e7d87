"""The commands that read a run's log: view, replay, metrics, plot and export."""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

from ...scenarios.schema import CONTROLLER_KINDS
from ..progress import ProgressLine
from ...settings import settings
from .common import UsageError, add_zenoh_args, endpoints


def cmd_view(args) -> int:
    """A log played to Foxglove, or a live run forwarded from Zenoh (tools/view.py)."""
    import signal
    import threading

    import zenoh

    from ..view import FoxgloveView, ViewError, connect_line, layout_json, log_topics, run_channels, serve_live, serve_log

    if args.layout is not None:
        if args.log or args.run_id:
            raise UsageError("view: --layout N prints the layout for N vehicles; it takes no log or run")
        if args.layout < 1:
            raise UsageError(f"view: --layout {args.layout}: a number of vehicles, at least 1")
        sys.stdout.write(layout_json(args.layout))
        return 0
    run_id = args.run_id or (None if args.log else settings("run_id").run_id)
    if bool(args.log) == bool(run_id):
        raise UsageError("view: give a log (RUN.mcap) or --run-id ID (env COOPCRUISE_RUN_ID), one of them")
    if not args.speed > 0:
        raise UsageError(f"view: --speed {args.speed}: must be positive")
    if args.log:
        from ..runlog import read_run

        msgs, meta, _sc = read_run(args.log)
        name, then, channels = f"coopcruise {meta.header.run_id}", "; playback starts when a client subscribes", \
            log_topics(msgs)
    else:
        ep = endpoints(args)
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


def cmd_replay(args) -> int:
    from ..replay import check, format_report, plot_counterfactual
    from ..runlog import read_run

    if args.check == args.bus:
        raise UsageError("replay: say what to do: --check (re-execute every decision against its recorded inputs) "
                         "or --bus (publish the run again on Zenoh)")
    msgs, meta, sc = read_run(args.log)
    if args.bus:
        return _replay_bus(args, msgs, meta)
    if args.vehicle is not None and not 0 <= args.vehicle < sc.n_vehicles:
        raise UsageError(f"replay: --vehicle {args.vehicle}: the run has vehicles 0..{sc.n_vehicles - 1}")
    from ...scenarios.plugins import PluginError

    try:
        rep = check(sc, meta.header.run_id, msgs, vehicle=args.vehicle, from_step=args.from_step,
                    controller=args.controller)
    except PluginError as exn:  # the plug-in that replays (--controller, or the log's own) is not here
        which = f"--controller {args.controller!r}" if args.controller else f"the run's controller {sc.controller.kind!r}"
        raise UsageError(f"replay: {which}: {exn}") from None
    counterfactual = rep.controller != rep.recorded_controller
    out = {**rep.summary()}
    if counterfactual:
        folder = Path(args.out or Path(args.log).with_suffix(""))
        folder.mkdir(parents=True, exist_ok=True)
        png = folder / f"replay-{re.sub(r'[^A-Za-z0-9_.-]+', '_', rep.controller).strip('_')}.png"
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

    from ...bus.run import new_run_id
    from ..republish import ReplayTimeout, main as republish_main

    try:
        speed = math.inf if args.speed == "max" else float(args.speed)
    except ValueError:
        raise UsageError(f"replay: --speed {args.speed}: a factor (2 = twice the recorded pace) or max") from None
    if not speed > 0:
        raise UsageError(f"replay: --speed {args.speed}: must be positive")
    run_id = args.run_id or new_run_id()
    ep = endpoints(args)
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
    from ..metrics import compute_metrics, format_metrics
    from ..runlog import load_run

    m = compute_metrics(load_run(args.log))
    print(json.dumps(m, indent=2) if args.json else format_metrics(m))
    return 0


def cmd_plot(args) -> int:
    from ..plots import plot_compare, plot_run
    from ..runlog import load_run

    if args.label and (not args.compare or len(args.label) != len(args.logs)):
        raise UsageError(f"plot: --label: one per log with --compare ({len(args.logs)} logs, "
                         f"{len(args.label)} labels)")
    runs = [load_run(p) for p in args.logs]
    if args.compare:
        written = plot_compare(runs, args.out, args.label or None)
    else:
        if len(runs) > 1:
            raise UsageError("plot: several logs need --compare (or plot them one at a time)")
        written = plot_run(runs[0], args.out)
    for p in written:
        print(p)
    return 0


def cmd_export(args) -> int:
    from ..export import default_out_dir, tables, write_tables
    from ..runlog import read_run

    msgs, _meta, _sc = read_run(args.log)
    for p in write_tables(tables(msgs), args.out or default_out_dir(args.log), args.format):
        print(p)
    return 0


def cmd_merge(args) -> int:
    """A run's segments (a restarted recorder's) joined into one complete file."""
    from ...bus.log.recorder import merge, segments
    from ..runlog import read_run

    out = Path(args.out) if args.out else Path(args.log).with_name(Path(args.log).stem + "-merged.mcap")
    files = segments(args.log)
    if any(out.resolve() == f.resolve() for f in files):
        raise UsageError(f"merge: --out {out}: is a segment of the log itself")
    msgs, _meta, _sc = read_run(args.log)
    n = merge(msgs, out)
    print(f"{args.log}: {n} messages from {len(files)} file(s) -> {out}")
    return 0


def add_view(sub) -> None:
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
    add_zenoh_args(p, "live: ", keys="a keys folder (coopcruise keys): connect as the view")
    p.set_defaults(fn=cmd_view)


def add_replay(sub) -> None:
    p = sub.add_parser("replay", help="re-execute a recorded run's decisions against their recorded inputs")
    p.add_argument("log")
    p.add_argument("--check", action="store_true", help="re-execute each decision and compare it with the recorded one")
    p.add_argument("--vehicle", type=int, help="only this vehicle's decisions")
    p.add_argument("--from-step", type=int, default=0, help="from this step on (a decision needs only its own inputs)")
    p.add_argument("--controller", metavar="KIND",
                   help="another controller on the same inputs (a counterfactual): " + ", ".join(CONTROLLER_KINDS)
                        + ", or a plug-in (module:Class, file.py:Class, an entry point's name)")
    p.add_argument("--out", help="counterfactual: folder for the comparison plot (default: beside the log)")
    p.add_argument("--bus", action="store_true", help="publish the recorded messages again on Zenoh, in log order, "
                   "under a new run id whose run/meta names the original")
    p.add_argument("--speed", default="1", help="bus: X times the recorded pace, or max (default 1)")
    p.add_argument("--run-id", help="bus: the replay's run id (default: a new one)")
    p.add_argument("--wait-for", action="append", default=[], metavar="NODE",
                   help="bus: wait for this node's hello under the new run id first, and its bye at the end "
                        "(e.g. recorder), repeatable")
    add_zenoh_args(p, "bus: ")
    p.add_argument("--timeout", type=float, default=60.0, help="bus: seconds to wait for the --wait-for nodes")
    p.add_argument("--quiet", action="store_true", help="bus: no progress")
    p.add_argument("--json", action="store_true")
    p.set_defaults(fn=cmd_replay)


def add_metrics(sub) -> None:
    p = sub.add_parser("metrics", help="figures of merit of a recorded run")
    p.add_argument("log")
    p.add_argument("--json", action="store_true")
    p.set_defaults(fn=cmd_metrics)


def add_plot(sub) -> None:
    p = sub.add_parser("plot", help="the paper's figures of one or several runs, as PNG")
    p.add_argument("logs", nargs="+")
    p.add_argument("--out", required=True, help="folder for the PNG files")
    p.add_argument("--compare", action="store_true", help="several runs side by side, each titled by what "
                   "differs between their scenarios")
    p.add_argument("--label", action="append", default=[], help="--compare: a column's title instead, one per log "
                   "in their order (repeatable)")
    p.set_defaults(fn=cmd_plot)


def add_export(sub) -> None:
    p = sub.add_parser("export", help="a run's log as tables: states, commands, plans, network (CSV or Parquet)")
    p.add_argument("log", help="the run's MCAP log")
    p.add_argument("--format", choices=["csv", "parquet"], default="csv", help="file format (default csv)")
    p.add_argument("--out", metavar="DIR", help="folder for states, commands, plans and network.<format> "
                   "(default: beside the log, RUN-export/ for RUN.mcap)")
    p.set_defaults(fn=cmd_export)


def add_merge(sub) -> None:
    p = sub.add_parser("merge", help="a run's log and the segments a restarted recorder continued it into, "
                                     "as one complete MCAP file")
    p.add_argument("log", help="the run's MCAP log (its first file, RUN.mcap)")
    p.add_argument("--out", metavar="FILE", help="the file to write (default: RUN-merged.mcap beside the log)")
    p.set_defaults(fn=cmd_merge)
