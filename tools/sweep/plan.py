"""What a sweep will run: every point and seed as a run, and the command that repeats it."""

from __future__ import annotations

import hashlib
import json
import shlex
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ...bus.run import ENGINE_REVISION  # noqa: F401 - a run's record names it (runner, journal)
from ...scenarios.load import ScenarioError, load_scenario
from .grid import Grid, MAX_NAME, SweepError, format_value, parse_grid




def run_key(engine: str, clock: str, run_scenario: dict) -> str:
    """What identifies a run across sweeps: its engine, clock and the scenario it runs,
    resolved (its seed included), so that two spellings of one value (10, 10.0) are one run."""
    text = json.dumps([engine, clock, scenario_digest(run_scenario)])
    return hashlib.sha1(text.encode()).hexdigest()


def scenario_digest(scenario_json: dict) -> str:
    return hashlib.sha1(json.dumps(scenario_json, sort_keys=True).encode()).hexdigest()[:16]


@dataclass(frozen=True)
class RunSpec:
    """One run of the grid: point index, its values, seed, name, identity, and the
    resolved scenario that a worker (anywhere) runs."""

    point: int
    values: tuple[Any, ...]
    seed: int
    name: str
    key: str
    scenario: dict


@dataclass(frozen=True)
class Plan:
    ref: str
    grid: Grid
    engine: str
    clock: str
    digest: str
    runs: list[RunSpec]
    sets: tuple[str, ...] = ()  # the --set texts as given (the command shows them so)

    def identity(self) -> dict:
        """What must match for a rerun to resume the sweep in a folder."""
        return json.loads(json.dumps({"scenario_digest": self.digest, **self.grid.to_json(),
                                      "engine": self.engine, "clock": self.clock}))


def plan_sweep(ref: str, sets: list[str], seeds: int = 1, engine: str = "simulate", clock: str | None = None,
               force: bool = False) -> Plan:
    """Parse the grid and resolve (validate) every point's scenario before anything runs:
    a bad value is one line naming the point."""
    if engine not in ("simulate", "emulate"):
        raise SweepError(f"--engine {engine!r}: simulate or emulate")
    if engine == "simulate" and clock not in (None, "virtual"):
        raise SweepError("--clock is for --engine emulate (simulate runs in virtual time)")
    clock = "virtual" if engine == "simulate" else (clock or "realtime")
    if clock not in ("virtual", "realtime", "lockstep"):
        raise SweepError(f"--clock {clock!r}: realtime or lockstep")
    grid = parse_grid(sets, seeds, force)
    base = load_scenario(ref)
    digest = scenario_digest(base.model_dump(mode="json"))
    runs: list[RunSpec] = []
    names: dict[str, int] = {}
    by_key: dict[str, tuple[str, int]] = {}  # run key: its point (the assignments) and seed
    for p, values in enumerate(grid.points()):
        assigns = grid.assignments(values)
        point = " ".join(assigns)
        try:
            sc = load_scenario(ref, assigns)
        except ScenarioError as exn:
            raise ScenarioError(f"sweep point {point}: {exn}") from None
        for j in range(seeds):
            seed = sc.seed + j
            data = sc.model_dump(mode="json") | {"seed": seed}
            name = grid.run_name(values, seed)
            if len(name) > MAX_NAME:  # many axes, or long values: the point's index instead
                name = f"point-{p}_seed={seed}"
            if name in names:  # two values that read the same in a file name
                name = f"{name}_{p}"
            names[name] = p
            key = run_key(engine, clock, data)
            if key in by_key:  # e.g. `--set seed=1,2 --seeds 2`, or one value written twice
                where, seed0 = by_key[key]
                hint = ("; --set seed=... and --seeds overlap: give the seeds one way"
                        if seeds > 1 and any(a.startswith("seed=") for a in assigns) else "")
                raise SweepError(f"the point {where} with seed {seed0} and the point {point} with seed "
                                 f"{seed} are one run (the same resolved scenario){hint}")
            by_key[key] = (point, seed)
            runs.append(RunSpec(p, values, seed, name, key, data))
    return Plan(ref, grid, engine, clock, digest, runs, tuple(s.strip() for s in sets))


def command_line(plan: Plan, out: str | Path, timeout: float | None = None) -> str:
    """The command that reproduces the sweep (any --jobs or --scheduler gives the same
    results)."""
    argv = ["coopcruise", "sweep", plan.ref]
    sets = plan.sets or [f"{a.path}={','.join(format_value(v) for v in a.values)}" for a in plan.grid.axes]
    for text in sets:
        argv += ["--set", text]
    if plan.grid.seeds != 1:
        argv += ["--seeds", str(plan.grid.seeds)]
    if plan.engine != "simulate":
        argv += ["--engine", plan.engine, "--clock", plan.clock]
    if timeout is not None:
        argv += ["--timeout", f"{timeout:g}"]
    argv += ["--out", str(out)]
    return shlex.join(argv)
