"""The commands of one node and its bench: node, router, keys and compose."""

from __future__ import annotations

import re
import sys
from pathlib import Path

from ...scenarios.load import ScenarioError, load_scenario
from ...settings import SettingsError, settings
from .common import UsageError, add_scenario_args, add_zenoh_args, endpoints


def cmd_node(args) -> int:
    """One node of an emulation. With COOPCRUISE_PROFILE=DIR set, the node writes its
    cProfile statistics to DIR/<role>[-<vehicle>].prof when it ends."""
    profile_dir = settings("profile").profile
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

    from ...bus.zenoh.runtime import NodeRuntime, NodeTimeout, RunAborted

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
    from ...bus.zenoh import denials

    ep = endpoints(args)

    # a peer applies the rules to what reaches it (an intruder reaches only the peer it
    # dials), a client may be denied: every node with keys counts what they deny
    denials.start_log(count=bool(ep.keys))
    run_id = args.run_id or settings("run_id").run_id
    if not run_id:
        raise UsageError(f"node {args.role}: --run-id (or COOPCRUISE_RUN_ID) is required")
    if args.role == "coordinator":
        return _run_coordinator(args, run_id, ep)
    if args.scenario or args.overrides or args.seed is not None or args.clock:
        raise UsageError(f"node {args.role}: takes no scenario or clock: it runs the one the coordinator sends")
    if args.role == "plant":
        from ...plant.main import main as plant_main
        return plant_main(run_id, ep, args.timeout)
    if args.role == "agent":
        if args.vehicle is None:
            raise UsageError("node agent: --vehicle is required")
        from ...agents.main import NoSuchVehicle, main as agent_main
        try:
            return agent_main(run_id, args.vehicle, ep, args.timeout, rejoin=args.rejoin)
        except NoSuchVehicle as exn:
            raise UsageError(str(exn)) from None
    from ...bus.log.node import main as recorder_main
    if args.out and args.out_dir:
        raise UsageError("node recorder: --out or --out-dir, not both")
    # --out-dir: one file per run, named by its start time and run id (bus.log.node)
    out = None if args.out_dir else Path(args.out or f"runs/{run_id}.mcap")
    (Path(args.out_dir) if args.out_dir else out.parent).mkdir(parents=True, exist_ok=True)
    return recorder_main(run_id, out, ep, args.timeout, args.out_dir)


def _run_coordinator(args, run_id: str, ep) -> int:
    """The coordinator: the scenario from the command line or COOPCRUISE_SCENARIO,
    COOPCRUISE_SET (whitespace-separated PATH=VALUE), COOPCRUISE_SEED, COOPCRUISE_CLOCK.
    A bad scenario is one line, exit 2, after telling the waiting nodes to give up."""
    from ...bus.coordinator import abort, main as coordinator_main

    try:
        env = settings("scenario", "set", "seed", "clock")
        scenario = args.scenario or env.scenario
        overrides = list(args.overrides) or env.set.split()
        seed = args.seed if args.seed is not None else env.seed
        clock = args.clock or env.clock
        sc = load_scenario(scenario, overrides, seed)
    except (ScenarioError, SettingsError) as exn:
        abort(run_id, ep, f"failed: {exn}")
        raise
    return coordinator_main(sc, run_id, clock, ep, args.timeout, log=lambda m: print(m, flush=True))


def cmd_router(args) -> int:
    from ...bus.zenoh.router import main as router_main

    env = settings("run_id", "zenoh_keys")
    run_id = args.run_id or (env.run_id if args.exit_after_run else None)
    if args.exit_after_run and not run_id:
        raise UsageError("router: --exit-after-run needs --run-id or COOPCRUISE_RUN_ID")
    keys = args.zenoh_keys or env.zenoh_keys
    listen = args.listen or ["tcp/0.0.0.0:7447"]
    if any(e.startswith("tls/") for e in listen):
        from ...bus.zenoh.access import ROUTER_CERT, ROUTER_KEY

        missing = [f for f in (ROUTER_CERT, ROUTER_KEY) if not keys or not (Path(keys) / f).is_file()]
        if missing:
            raise UsageError(f"router: --listen {listen[0]}: {Path(keys or '.') / missing[0]}: no such file "
                             "(a tls/ endpoint needs the keys folder of coopcruise keys, --zenoh-keys)")
    from ...bus.zenoh import denials

    denials.start_log(count=bool(keys))  # with keys the router applies the rules: it counts what they deny
    return router_main(listen, run_id, log=lambda m: print(m, flush=True), keys=keys)


def cmd_keys(args) -> int:
    from ...bus.zenoh.access import roles, write_keys

    if args.vehicles is not None and args.scenario:
        raise UsageError("keys: a scenario or --vehicles, not both")
    n = args.vehicles if args.vehicles is not None else load_scenario(args.scenario or "paper-emu-nonsymmetric").n_vehicles
    if n < 1:
        raise UsageError(f"keys: --vehicles {n}: at least 1")
    out = Path(args.out)
    if out.exists() and any(out.iterdir()) and not args.force:
        raise UsageError(f"keys: {out}: not empty (--force replaces its keys)")
    for host in args.router_host:
        if not re.fullmatch(r"[A-Za-z0-9.:-]+", host):
            raise UsageError(f"keys: --router-host {host!r}: a host name or an IP address")
    write_keys(out, roles(n), hosts=tuple(args.router_host), mtls=args.mtls)
    what = "a certificate per node (mutual TLS)" if args.mtls else "credentials"
    print(f"{out}: {what}, access rules and the router's TLS certificate for {', '.join(roles(n))} "
          "(keep this folder private)")
    return 0


def cmd_compose(args) -> int:
    from ..compose import compose_file

    sc = load_scenario(args.scenario, args.overrides, args.seed)
    sys.stdout.write(compose_file(sc, args.scenario, args.overrides, args.seed))
    return 0


def add_node(sub) -> None:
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
    add_zenoh_args(p, keys="a keys folder (coopcruise keys): authenticate as this node and, holding the "
                    "dictionary, check the others and apply the access rules")
    p.add_argument("--out", help="recorder: the MCAP file (default runs/<run id>.mcap)")
    p.add_argument("--out-dir", help="recorder: a folder for <start time>-<run id>.mcap")
    p.add_argument("--timeout", type=float, default=60.0)
    p.set_defaults(fn=cmd_node)


def add_router(sub) -> None:
    p = sub.add_parser("router", help="a Zenoh router for nodes in client mode (containers, several hosts)")
    p.add_argument("--listen", action="append", help="endpoint to listen on (default tcp/0.0.0.0:7447)")
    p.add_argument("--run-id", help="end with this run (env COOPCRUISE_RUN_ID when --exit-after-run)")
    p.add_argument("--exit-after-run", action="store_true", help="end with the run of COOPCRUISE_RUN_ID")
    p.add_argument("--zenoh-keys", metavar="DIR", help="a keys folder (coopcruise keys): check every client's "
                   "password and apply the access rules (env COOPCRUISE_ZENOH_KEYS)")
    p.set_defaults(fn=cmd_router)


def add_keys(sub) -> None:
    p = sub.add_parser("keys", help="per-node credentials and access rules for a run's roles (compose, several hosts)")
    p.add_argument("scenario", nargs="?", help="preset or scenario file, for its number of vehicles "
                   "(default paper-emu-nonsymmetric)")
    p.add_argument("--vehicles", type=int, help="the number of vehicles instead of a scenario")
    p.add_argument("--out", required=True, help="folder to write (private; never commit it)")
    p.add_argument("--force", action="store_true", help="replace the keys in a folder that has some")
    p.add_argument("--router-host", action="append", default=[], metavar="NAME",
                   help="a host name or address the nodes dial the router by (several hosts: tls/NAME:7447); "
                        "the router's certificate is valid for it (repeatable)")
    p.add_argument("--mtls", action="store_true", help="no passwords: a certificate per node, signed by the "
                   "folder's authority; the rules name nodes by their certificates' common names (tls/ links)")
    p.set_defaults(fn=cmd_keys)


def add_compose(sub) -> None:
    p = sub.add_parser("compose", help="print a docker-compose file for a scenario (one agent service per vehicle)")
    add_scenario_args(p)
    p.set_defaults(fn=cmd_compose)
