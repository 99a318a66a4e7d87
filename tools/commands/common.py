"""What the commands share: the usage error (one line, exit 2), progress, the scenario and
Zenoh options, and a run's summary."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from ...bus.engine.clock import stopwatch
from ...scenarios.schema import BARGAINING_KINDS
from ..progress import ProgressLine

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


def add_scenario_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", help="preset name or path to a scenario TOML file")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="PATH=VALUE",
                   help="override a field (repeatable), e.g. --set controller.kind=centralized; controller kinds: "
                        "bargaining, centralized-bargaining, centralized, decentralized, linear-consensus")
    p.add_argument("--seed", type=int, default=None, help="seed of the network model (default: the scenario's)")


def add_zenoh_args(p: argparse.ArgumentParser, who: str = "", keys: str | None = None) -> None:
    """The Zenoh endpoint options (`who`: the help's prefix, e.g. "live: "); `keys`: the
    help of --zenoh-keys, for commands that take a keys folder."""
    p.add_argument("--mode", choices=["peer", "client"], help=f"{who}Zenoh mode (env COOPCRUISE_ZENOH_MODE, default peer)")
    p.add_argument("--connect", action="append", help=f"{who}Zenoh endpoint to connect to (env COOPCRUISE_ZENOH_CONNECT)")
    p.add_argument("--listen", action="append", help=f"{who}Zenoh endpoint to listen on (env COOPCRUISE_ZENOH_LISTEN)")
    p.add_argument("--zenoh-config", help=f"{who}Zenoh JSON5 config file (env COOPCRUISE_ZENOH_CONFIG)")
    if keys is not None:
        p.add_argument("--zenoh-keys", metavar="DIR", help=f"{who}{keys} (env COOPCRUISE_ZENOH_KEYS)")


def endpoints(args):
    """The Zenoh endpoints of the options `add_zenoh_args` gave, over the environment."""
    from ...bus.zenoh.bus import endpoints_from_env

    return endpoints_from_env(args.mode, args.connect, args.listen, args.zenoh_config, getattr(args, "zenoh_keys", None))


class Interrupted(KeyboardInterrupt):
    """Ctrl-C, with where the run's partial output is (the message)."""


def left_behind(log: Path, logs: Path | None = None) -> str:
    """What an interrupted run leaves, as it is: its log (none when it was stopped before
    the run began), and the nodes' output."""
    said = [f"the log so far: {log}" if log.exists() else "stopped before the run began: no log"]
    if logs is not None and logs.exists():
        said.append(f"the nodes' output: {logs}")
    return "; ".join(said)


def print_summary(sc, summary, m, out, as_json: bool, extra: dict | None = None) -> None:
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
        what = "bargains" if sc.controller.kind in BARGAINING_KINDS else "QPs"
        print(f"  certified vehicle-steps: {m['certified_optimal_steps']} optimal, {m['certified_infeasible_steps']} "
              f"infeasible {what}; max KKT residual {m['max_kkt_residual']:.1e}")
    if m["first_fallback"]:
        print(f"  fallback vehicle-steps {m['fallback_steps']}; the first: {m['first_fallback']}")
    line = f"  solve p50 {m['solve_ms_p50']:.3f} ms, p99 {m['solve_ms_p99']:.3f} ms; deadline misses {m['deadline_misses']}"
    if m["min_gap_m"] is not None:
        line += f"; min gap {m['min_gap_m']:.2f} m; max speed {m['speed_max']:.2f} m/s"
    print(line)
    if m.get("collided"):
        first = m["collisions"][0]
        print(f"  COLLISION: {len(m['collisions'])} vehicle(s) reached a gap of zero or less; the first, vehicle "
              f"{first['vehicle']} at t={first['t']:g} s (gap {first['gap_m']:.3g} m)")
    for u in m.get("uncontrolled") or []:
        print(f"  UNCONTROLLED: vehicle {u['vehicle']} on the plant's fallback for longer than "
              f"faults.uncontrolled_s = {sc.faults.uncontrolled_s:g} s, at t={u['t']:g} s")
    for k, v in (extra or {}).items():
        print(f"  {k}: {v}")
    print(f"  log: {out}")
