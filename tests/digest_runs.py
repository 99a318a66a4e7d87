"""Digests of the numbers of varied runs, to show that a change of shape changed none.

    python tests/digest_runs.py --write before.json     # on the code before the change
    python tests/digest_runs.py --check before.json     # after it: every digest equal, or exit 1
    python tests/digest_runs.py --check before.json --set controller.plan_tail=hold   # an old rule kept

Each run is simulated (and a few emulated in lockstep) into a real MCAP log, read back
through the log reader, and digested per kind of message: the plant's states, the
commands, the plans (inputs, predicted states, betas, psi, statuses, certificates, what
each decision used), the ticks (deadline misses), the network events (every delay and
drop the model drew) and the run's end. Left out are only what is not a number of the run:
the run id, decision wall times (`solve_ms`) and real-time lateness. A float is digested as
the shortest text that reads back to it, so equal digests are equal bits.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import tempfile
from pathlib import Path

from coopcruise.bus.wire.messages import Command, NetEvent, Plan, PlantState, RunEnd, Tick
from coopcruise.bus.log.recorder import McapRecorder, read_segments
from coopcruise.scenarios.load import load_scenario
from coopcruise.tools.simulate import simulate

from runs import EVERY_MODEL

V2V = ["network.v2v.delay_ms=100", "network.v2v.jitter_ms=20"]
SHORT = ["duration_s=20"]
RUNS: dict[str, tuple[str, str, list[str]]] = {  # name: (engine, preset, overrides)
    "bargaining-v2v": ("simulate", "paper-emu-nonsymmetric", V2V),
    "bargaining-sim7": ("simulate", "paper-sim-nonsymmetric", SHORT),
    "symmetric": ("simulate", "paper-sim-symmetric", SHORT),
    "centralized": ("simulate", "paper-emu-nonsymmetric", ["controller.kind=centralized", *V2V]),
    "centralized-bargaining": ("simulate", "paper-emu-nonsymmetric", ["controller.kind=centralized-bargaining"]),
    "decentralized": ("simulate", "paper-emu-nonsymmetric", ["controller.kind=decentralized", *V2V]),
    "linear-consensus": ("simulate", "paper-emu-nonsymmetric", ["controller.kind=linear-consensus", *V2V]),
    "leader-brake": ("simulate", "leader-brake", []),
    "nonbargaining": ("simulate", "nonbargaining", []),
    "jitter-uniform": ("simulate", "paper-emu-nonsymmetric", [*V2V, "network.v2v.distribution=uniform"]),
    "jitter-normal": ("simulate", "paper-emu-nonsymmetric", [*V2V, "network.v2v.distribution=normal", "seed=4"]),
    "jitter-pareto": ("simulate", "paper-emu-nonsymmetric", [*V2V, "network.v2v.distribution=pareto", "seed=5"]),
    "jitter-constant": ("simulate", "paper-emu-nonsymmetric", [*V2V, "network.v2v.distribution=constant"]),
    "loss-every-link": ("simulate", "paper-emu-nonsymmetric", [
        *V2V, "network.v2v.loss=0.1", "network.sensor.delay_ms=20", "network.sensor.jitter_ms=10",
        "network.sensor.loss=0.05", "network.actuation.delay_ms=10", "network.actuation.jitter_ms=5",
        "network.actuation.loss=0.05", "seed=7"]),
    "lockstep-v2v": ("lockstep", "paper-emu-nonsymmetric", [*V2V, *SHORT]),
    "lockstep-loss": ("lockstep", "paper-emu-nonsymmetric", [
        "duration_s=10", "network.v2v.delay_ms=130", "network.v2v.jitter_ms=60", "network.v2v.loss=0.1",
        "network.sensor.loss=0.05", "seed=5"]),
}
LITERATURE = ["duration_s=8", *EVERY_MODEL]  # every network model and manoeuvre at once
RUNS["literature"] = ("simulate", "leader-brake", LITERATURE)
RUNS["lockstep-literature"] = ("lockstep", "leader-brake", LITERATURE)
KINDS = {PlantState: "states", Command: "commands", Plan: "plans", Tick: "ticks", NetEvent: "network",
         RunEnd: "end"}
NOT_NUMBERS = {"solve_ms", "tick_error_ms", "late_ms"}  # wall times: not a number of the run


def _numbers(msg, seq: bool = True) -> str:
    """The message without its wall times, its run id replaced wherever it occurs (the
    topics that `used` and the network events name)."""
    d = msg.model_dump(mode="json", exclude=NOT_NUMBERS)
    run_id = d["header"].pop("run_id")
    if not seq:
        d["header"].pop("seq")
    return json.dumps(d, sort_keys=True).replace(f"/{run_id}/", "/RUN/")


def digest(log: Path) -> dict[str, str]:
    """One sha256 per kind of message, over its messages ordered by topic and sequence
    number, network events by receiver and the message they are about (orders every
    engine gives alike)."""
    by_kind: dict[str, list] = {k: [] for k in KINDS.values()}
    for m in read_segments(log):
        kind = KINDS.get(type(m.msg))
        if kind == "network":  # a receiver numbers its events in the order the bus brought
            # the messages of one instant (lockstep: not always alike): named by what they are about
            by_kind[kind].append((m.msg.receiver, f"{m.msg.topic.split('/', 2)[-1]}#{m.msg.msg_seq}",
                                  _numbers(m.msg, seq=False)))
        elif kind is not None:
            by_kind[kind].append((m.topic.split("/", 2)[-1], m.msg.header.seq, _numbers(m.msg)))
    out = {}
    for kind, rows in by_kind.items():
        rows.sort(key=lambda r: (r[0], r[1]))
        h = hashlib.sha256()
        for row in rows:
            h.update(f"{row[0]} {row[1]} {row[2]}\n".encode())
        out[kind] = f"{len(rows)}:{h.hexdigest()[:16]}"
    return out


def run(name: str, folder: Path, extra: list[str] = ()) -> Path:
    engine, preset, overrides = RUNS[name]
    sc = load_scenario(preset, [*overrides, *extra])
    log = folder / f"{name}.mcap"
    if engine == "simulate":
        with McapRecorder.to_path(log) as rec:
            simulate(sc, rec.write)
    else:
        from coopcruise.tools.emulate import emulate

        summary = emulate(sc, clock="lockstep", out=log)
        if summary.reason != "completed":
            raise SystemExit(f"{name}: the run ended {summary.reason}")
    return log


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    mode = p.add_mutually_exclusive_group(required=True)
    mode.add_argument("--write", type=Path, help="write the digests here")
    mode.add_argument("--check", type=Path, help="compare with the digests written here")
    p.add_argument("--only", nargs="*", default=None, help="these runs only")
    p.add_argument("--set", action="append", default=[], metavar="PATH=VALUE",
                   help="an override for every run (e.g. an option that must reproduce the runs of before)")
    args = p.parse_args(argv)
    names = args.only or list(RUNS)
    got = {}
    with tempfile.TemporaryDirectory(prefix="coopcruise-digests-") as tmp:
        for name in names:
            got[name] = digest(run(name, Path(tmp), args.set))
            print(f"{name:24s} " + " ".join(f"{k}={v}" for k, v in got[name].items()), flush=True)
    if args.write:
        args.write.write_text(json.dumps(got, indent=1, sort_keys=True) + "\n")
        return 0
    want = json.loads(args.check.read_text())
    bad = [n for n in names if want.get(n) != got[n]]
    for n in bad:
        diff = {k: (want.get(n, {}).get(k), v) for k, v in got[n].items() if want.get(n, {}).get(k) != v}
        print(f"DIFFERS {n}: {diff}")
    print(f"{len(names) - len(bad)} of {len(names)} runs bit for bit equal")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
