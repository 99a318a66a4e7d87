"""`coopcruise sweep`: the Cartesian grid of scenario overrides (v2v delay x jitter, loss,
links, controller kind, ...), every point run with `simulate` or `emulate` on a local
process pool or a Dask cluster, gathered into one folder with metrics, heatmaps and a
report.

A value list is `v1,v2,...` (JSON items where they parse, as `--set`; commas inside
brackets belong to the item) or a range `start:stop:step`, the stop included when it lies
on the grid (`0:200:50` is 0, 50, 100, 150, 200). `--seeds N` runs every point with the
network seeds `s, s+1, ..., s+N-1`, `s` the point's scenario seed.

The folder (DIR) holds:

* `sweep.json`: the manifest (the scenario and a digest of it resolved, the grid, the
  seeds, engine and clock, the command). A rerun of the same grid resumes; another grid
  is refused unless `--force`.
* `runs.jsonl`: one line per finished run, appended as runs finish; what a rerun reads
  to skip the runs done (status `ok` and its log present) and redo the failed ones.
* `<path>=<value>_..._seed=<s>.mcap`: the log of every point and seed (only the axes with
  more than one value name it).
* `metrics.csv` (one row per run: the override values, the seed, every figure of
  `coopcruise metrics`, wall time, status, reason, log), `summary.csv` (per point: runs,
  failed, and mean and std over the seeds of every numeric figure of the runs that
  completed; booleans as 0/1, so `synchronized_mean` is the share synchronized),
  the figures (`<figure>.png`: heatmaps over the two leading axes, a line plot for one
  axis) and `report.md`.

A run fails (status `failed`, with its reason) when it crashes, exceeds its time limit,
or does not complete (diverged); a failed run does not stop the sweep.

The first part of this module is pure (the grid, names, labels, rows and the summary);
the rest is the shell that runs the points, writes the folder and draws the figures.
"""

from __future__ import annotations

import csv
import hashlib
import io
import itertools
import json
import math
import os
import re
import shlex
import signal
import sys
from collections import Counter, deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Iterator

from ..bus.engine.clock import stopwatch
from .progress import ProgressLine
from ..scenarios.load import ScenarioError, load_scenario, parse_value, validate

MAX_RUNS = 10_000  # a bigger grid needs --force
MAX_NAME = 200  # a log's name longer than this (file systems allow 255 bytes) is the point's index
MANIFEST = "sweep.json"
JOURNAL = "runs.jsonl"
MANIFEST_VERSION = 1
# What a run of a given scenario computes, as of this code: raised by every change that
# alters it, so that a rerun redoes the runs an earlier revision made instead of mixing
# them with new ones (each record says which revision made it; none: 1). 2: instants in
# whole nanoseconds (bus.engine.events.instant), so a delay that reaches a step is in time for it.
# 3: a bargain whose reduced rows are square is finished by one solve instead of Newton's
# iterations (agents.exact._newton_free): the same optimum, different in its last bits.
ENGINE_REVISION = 3
# the figures drawn as heatmaps (two axes) or line plots (one axis): key, title, unit
FIGURES: tuple[tuple[str, str, str], ...] = (
    ("sync_error_rms", "synchronization error (RMS over the run)", "m, m/s"),
    ("agreement_time_s", "agreement time", "s"),
    ("string_stability_gain", "string-stability gain", ""),
    ("string_gain_peak_max", "worst peak spacing-error ratio", ""),
    ("string_gain_l2_max", "worst L2 spacing-error ratio", ""),
    ("disagreement_steps", "disagreement steps", "vehicle-steps"),
    ("min_gap_m", "minimum gap", "m"),
)
# units of fields whose name does not end in one
_UNITS = {"cruise_speed": "m/s", "speed_max": "m/s", "speed_min": "m/s", "loss": "drop probability", "dt": "s"}
_SUFFIX_UNITS = (("_ms", "ms"), ("_mps", "m/s"), ("_s", "s"), ("_m", "m"))
# figures that measure the machine rather than the run: left out where engines are compared
TIMING_COLUMNS = ("wall_s", "solve_ms_p50", "solve_ms_p99")


class SweepError(ValueError):
    """A sweep that cannot run as asked; the message is one line."""


# --------------------------------------------------------------------------- the grid (pure)

@dataclass(frozen=True)
class Axis:
    path: str
    values: tuple[Any, ...]


@dataclass(frozen=True)
class Grid:
    """The Cartesian product of `axes` (the first varies slowest), each point run with
    `seeds` network seeds."""

    axes: tuple[Axis, ...]
    seeds: int = 1

    @property
    def n_points(self) -> int:
        return math.prod(len(a.values) for a in self.axes)

    @property
    def n_runs(self) -> int:
        return self.n_points * self.seeds

    @property
    def varying(self) -> tuple[int, ...]:
        """Indices of the axes with more than one value (what names runs and draws)."""
        return tuple(k for k, a in enumerate(self.axes) if len(a.values) > 1)

    def points(self) -> list[tuple[Any, ...]]:
        return list(itertools.product(*(a.values for a in self.axes)))

    def assignments(self, values: tuple[Any, ...]) -> list[str]:
        return [assignment(a.path, v) for a, v in zip(self.axes, values)]

    def run_name(self, values: tuple[Any, ...], seed: int) -> str:
        """The log's file name without `.mcap`: the varying axes' `path=value`, then the seed."""
        parts = [f"{self.axes[k].path}={_file_value(values[k])}" for k in self.varying]
        return "_".join([*parts, f"seed={seed}"])

    def to_json(self) -> dict:
        return {"axes": [[a.path, list(a.values)] for a in self.axes], "seeds": self.seeds}


def format_value(v: Any) -> str:
    """The `--set` text of a value, so that `parse_value(format_value(v)) == v`."""
    if isinstance(v, str):
        return v if parse_value(v) == v else json.dumps(v)
    return json.dumps(v, separators=(",", ":"))


def assignment(path: str, v: Any) -> str:
    return f"{path}={format_value(v)}"


def _file_value(v: Any) -> str:
    """A value as a file name shows it: its `--set` text, a list without its brackets
    (`[-1,0.5]` is `-1,0.5`), any other character a shell or a file system treats
    specially as `-`."""
    text = format_value(v)
    if isinstance(v, list) and text.startswith("[") and text.endswith("]"):
        text = text[1:-1]
    return re.sub(r"[^A-Za-z0-9._+,-]", "-", text)


def split_items(raw: str) -> list[str]:
    """Split a value list at the commas outside brackets and quotes."""
    items, depth, quoted, cur = [], 0, False, []
    for ch in raw:
        if ch == '"':
            quoted = not quoted
        elif not quoted and ch in "[{":
            depth += 1
        elif not quoted and ch in "]}":
            depth -= 1
        if ch == "," and depth == 0 and not quoted:
            items.append("".join(cur))
            cur = []
        else:
            cur.append(ch)
    items.append("".join(cur))
    return [s.strip() for s in items]


_NUM = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_RANGE = re.compile(rf"^({_NUM}):({_NUM}):({_NUM})$")


def expand_range(text: str, limit: int | None = MAX_RUNS) -> list[int | float] | None:
    """`start:stop:step` as its values, the stop included when it lies on the grid
    (within 1e-9 of a step); None when `text` is not a range. Integers stay integers."""
    m = _RANGE.match(text)
    if not m:
        if re.fullmatch(rf"{_NUM}:{_NUM}", text):
            raise SweepError(f"{text!r}: a range is start:stop:step")
        return None
    raw = m.groups()
    ints = all(re.fullmatch(r"[-+]?\d+", s) for s in raw)
    start, stop, step = (int(s) if ints else float(s) for s in raw)
    if step == 0:
        raise SweepError(f"{text!r}: the step of a range must not be zero")
    span = (stop - start) / step
    if span < -1e-9:
        return []
    n = int(math.floor(span + 1e-9)) + 1
    if limit is not None and n > limit:
        raise SweepError(f"{text!r}: {n:,} values, over {limit:,} (pass --force to run it)")
    if ints:
        return [start + k * step for k in range(n)]
    digits = max(_decimals(s) for s in raw)
    vals = [round(start + k * step, digits + 6) for k in range(n)]
    return [float(f"{v:.12g}") for v in vals]


def _decimals(s: str) -> int:
    mant, _, exp = s.lower().partition("e")
    frac = mant.partition(".")[2]
    return max(0, len(frac) - (int(exp) if exp else 0))


def parse_axis(text: str, limit: int | None = MAX_RUNS) -> Axis:
    """`path=v1,v2,...` or `path=start:stop:step` as an Axis."""
    if "=" not in text:
        raise SweepError(f"--set {text!r}: expected PATH=V1,V2,... or PATH=START:STOP:STEP")
    path, _, raw = text.partition("=")
    path = path.strip()
    if not path:
        raise SweepError(f"--set {text!r}: no field path before '='")
    values: list[Any] = []
    for item in split_items(raw):
        if not item:
            raise SweepError(f"--set {path}: empty value list" if not raw.strip() else
                             f"--set {path}={raw}: an empty item in the value list")
        try:
            rng = expand_range(item, limit)
        except SweepError as exn:
            raise SweepError(f"--set {path}: {exn}") from None
        if rng is None:
            values.append(parse_value(item))
        elif not rng:
            raise SweepError(f"--set {path}={raw}: the range {item!r} is empty")
        else:
            values.extend(rng)
    dupes = [v for v, c in Counter(json.dumps(v, sort_keys=True) for v in values).items() if c > 1]
    if dupes:
        raise SweepError(f"--set {path}: value {dupes[0]} given twice")
    return Axis(path, tuple(values))


def parse_grid(sets: Iterable[str], seeds: int = 1, force: bool = False) -> Grid:
    """The grid of `--set` value lists; SweepError (one line) for a bad list, a path given
    twice, or a grid of more than MAX_RUNS runs without `force`."""
    if seeds < 1:
        raise SweepError(f"--seeds {seeds}: need at least one seed")
    limit = None if force else MAX_RUNS
    axes = tuple(parse_axis(s, limit) for s in sets)
    seen = Counter(a.path for a in axes)
    twice = [p for p, c in seen.items() if c > 1]
    if twice:
        raise SweepError(f"--set {twice[0]}: given twice (one --set per field, with its value list)")
    grid = Grid(axes, seeds)
    if not force and grid.n_runs > MAX_RUNS:
        raise SweepError(f"the grid has {grid.n_runs:,} runs ({grid.n_points:,} points x {seeds} seed"
                         f"{'s' if seeds > 1 else ''}), "
                         f"over {MAX_RUNS:,}: pass --force to run it")
    return grid


def axis_label(path: str) -> str:
    """An axis's name and unit: `network.v2v.delay_ms` -> "v2v delay (ms)", `controller.mu`
    -> "mu", `vehicles.2.a1` -> "vehicle 2 a1", `duration_s` -> "duration (s)"."""
    keys = path.split(".")
    field = keys[-1]
    unit = _UNITS.get(field, "")
    for suffix, u in _SUFFIX_UNITS:
        if field.endswith(suffix) and field not in _UNITS:
            field, unit = field[: -len(suffix)], u
            break
    words = field.replace("_", " ")
    head = keys[:-1]
    if head[:1] == ["network"]:
        head = head[1:]
    elif head[:1] == ["controller"]:
        head = ["controller"] if words == "kind" else []
    elif head[:1] == ["vehicles"] and len(head) > 1:
        head = ["vehicle", *head[1:]]
    name = " ".join([*head, words])
    return f"{name} ({unit})" if unit else name


def run_key(engine: str, clock: str, run_scenario: dict) -> str:
    """What identifies a run across sweeps: its engine, clock and the scenario it runs,
    resolved (its seed included), so that two spellings of one value (10, 10.0) are one run."""
    text = json.dumps([engine, clock, scenario_digest(run_scenario)])
    return hashlib.sha1(text.encode()).hexdigest()


def scenario_digest(scenario_json: dict) -> str:
    return hashlib.sha1(json.dumps(scenario_json, sort_keys=True).encode()).hexdigest()[:16]


def metric_columns(records: Iterable[dict]) -> list[str]:
    """Every figure the records have, in the order `compute_metrics` gives them."""
    cols: dict[str, None] = {}
    for r in records:
        for k in r.get("metrics") or {}:
            cols.setdefault(k, None)
    return list(cols)


def metrics_rows(grid: Grid, runs: list["RunSpec"], records: dict[str, dict]) -> tuple[list[str], list[dict]]:
    """metrics.csv: one row per run that has a record, in grid order. A figure whose name is
    an axis's path (or `seed`) is prefixed `metrics.`."""
    done = [(r, records[r.key]) for r in runs if r.key in records]
    axis_cols = [a.path for a in grid.axes]
    figs = metric_columns(rec for _, rec in done)
    taken = {*axis_cols, "seed", "wall_s", "status", "reason", "log"}
    fig_cols = {k: (f"metrics.{k}" if k in taken else k) for k in figs}
    header = [*axis_cols, "seed", *fig_cols.values(), "wall_s", "status", "reason", "log"]
    rows = []
    for run, rec in done:
        row: dict[str, Any] = dict(zip(axis_cols, run.values))
        row["seed"] = run.seed
        m = rec.get("metrics") or {}
        for k, col in fig_cols.items():
            v = m.get(k)
            row[col] = json.dumps(v) if isinstance(v, (list, dict)) else v  # per-vehicle lists as JSON
        row.update(wall_s=rec.get("wall_s"), status=rec["status"], reason=rec.get("reason", ""), log=rec.get("log", ""))
        rows.append(row)
    return header, rows


def _numeric(v: Any) -> bool:
    return isinstance(v, (int, float)) and not (isinstance(v, float) and math.isnan(v))


def summarize(grid: Grid, runs: list["RunSpec"], records: dict[str, dict]) -> tuple[list[str], list[dict]]:
    """summary.csv: per point, `runs` (with a record), `failed`, and `<figure>_mean`,
    `<figure>_std` (population std over the seeds, 0 for one seed) of every numeric figure
    over its runs with status ok (booleans count 0/1; a null is left out)."""
    by_point: dict[int, list[dict]] = {}
    for run in runs:
        if run.key in records:
            by_point.setdefault(run.point, []).append(records[run.key])
    every = [r for recs in by_point.values() for r in recs]
    drawn = {k for k, _, _ in FIGURES}

    def numeric_figure(k: str) -> bool:  # numbers where not null; a drawn figure also when always null
        vals = [(r.get("metrics") or {}).get(k) for r in every]
        given = [v for v in vals if v is not None]
        return all(_numeric(v) for v in given) and (bool(given) or k in drawn)

    numeric = [k for k in metric_columns(every) if numeric_figure(k)]
    axis_cols = [a.path for a in grid.axes]
    header = [*axis_cols, "runs", "failed"]
    for k in [*numeric, "wall_s"]:
        header += [f"{k}_mean", f"{k}_std"]
    rows = []
    for p, values in enumerate(grid.points()):
        recs = by_point.get(p, [])
        ok = [r for r in recs if r["status"] == "ok"]
        row: dict[str, Any] = dict(zip(axis_cols, values))
        row.update(runs=len(recs), failed=len(recs) - len(ok))
        for k in [*numeric, "wall_s"]:
            xs = [float((r.get("metrics") or {}).get(k) if k != "wall_s" else r.get("wall_s")) for r in ok
                  if _numeric((r.get("metrics") or {}).get(k) if k != "wall_s" else r.get("wall_s"))]
            mean = sum(xs) / len(xs) if xs else None
            row[f"{k}_mean"] = mean
            row[f"{k}_std"] = math.sqrt(sum((x - mean) ** 2 for x in xs) / len(xs)) if xs else None
        rows.append(row)
    return header, rows


def csv_text(header: list[str], rows: list[dict]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, header, lineterminator="\n")
    w.writeheader()
    for row in rows:
        w.writerow({k: ("" if row.get(k) is None else row.get(k)) for k in header})
    return buf.getvalue()


def cell_text(v: float) -> str:
    """A heatmap cell's value: 3 significant digits, without an exponent from 100 up to a
    million (1008 disagreement steps read 1008, not 1.01e+03)."""
    return f"{v:.0f}" if 100 <= abs(v) < 1e6 else f"{v:.3g}"


def _fmt(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def _duration(s: float) -> str:
    s = max(0, int(round(s)))
    if s >= 3600:
        return f"{s // 3600}h{(s % 3600) // 60:02d}m"
    if s >= 60:
        return f"{s // 60}m{s % 60:02d}s"
    return f"{s}s"


# --------------------------------------------------------------------------- planning (shell)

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


# --------------------------------------------------------------------------- one run (worker)

class RunTimeout(Exception):
    pass


class _Deadline:
    """A progress callback that stops a run past its wall-time limit (works in any thread:
    no signal)."""

    def __init__(self, seconds: float):
        self.seconds = seconds
        self.end = stopwatch() + seconds

    def __call__(self, k: int, n: int) -> None:
        self.check(f" (step {k} of {n})")

    def check(self, where: str = "") -> None:
        """The same without the step (an emulation: its ticks are not read for this)."""
        if stopwatch() > self.end:
            raise RunTimeout(f"timeout: not finished after {self.seconds:g} s{where}")


NODE_TIMEOUT_S = 60.0  # an emulated point's nodes give up after this long without a message


def default_timeout(duration_s: float) -> float:
    """Per-run wall-time limit: 600 s plus the run's own length (real time needs it)."""
    return 600.0 + duration_s


def run_point(task: dict) -> dict:
    """Run one point and seed; the function every worker (process pool or Dask) runs.

    `task`: `name`, `scenario` (resolved, JSON), `engine`, `clock`, `timeout_s`, `out_dir`
    (write `<name>.mcap` there; None: in a temporary folder, and return its bytes, for a
    worker on another host). Returns `status` (`ok` or `failed`), `reason`, `wall_s`,
    `metrics` (those of `coopcruise metrics`, or None when no log could be read), `log`
    (whether a log was kept), `mcap` (the bytes, or None) and `revision` (the
    ENGINE_REVISION of the code that ran it: a worker's own)."""
    import tempfile
    import warnings

    with tempfile.TemporaryDirectory(prefix="coopcruise-sweep-") as tmp:
        folder = Path(task["out_dir"] or tmp)
        path = folder / f"{task['name']}.mcap"
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # a solver's warning in every run would bury the progress bar
            res = _run(task, path)
        res["log"] = path.exists()
        res["mcap"] = path.read_bytes() if res["log"] and not task["out_dir"] else None
    res["revision"] = ENGINE_REVISION
    return res


def _run(task: dict, path: Path) -> dict:
    from .metrics import compute_metrics
    from .runlog import written_run

    t0 = stopwatch()
    status, reason = "ok", ""
    run = kept = None  # the run as its log holds it, when it need not be read back
    try:
        sc = validate(task["scenario"], f"sweep:{task['name']}")
        deadline = _Deadline(task["timeout_s"])
        if task["engine"] == "simulate":
            from ..bus.log.recorder import McapRecorder
            from .heap import settle_heap
            from .simulate import simulate

            settle_heap()
            with McapRecorder.to_path(path, keep=True) as rec:
                summary = simulate(sc, rec.write, progress=deadline)
            # the run's messages go with this frame: the run's objects refer to the
            # recorder in cycles, and the collector would have to walk them all to free them
            kept, rec.kept = rec.kept, None
        else:
            from .emulate import EmulationError, emulate

            try:
                # the point's limit is the deadline, checked without the ticks (reading 10 a
                # second cost the run 6%); the nodes keep their own patience
                summary = emulate(sc, clock=task["clock"], out=path, deadline=deadline.check, timeout=NODE_TIMEOUT_S)
                run = summary.run  # the recorder's hand-over, if it wrote the whole log
            except EmulationError as exn:
                raise _Failed(f"emulate: {exn}") from exn
        if summary.reason != "completed":
            status, reason = "failed", f"{summary.reason}: {summary.detail}".rstrip(": ")
    except (RunTimeout, _Failed) as exn:
        status, reason = "failed", str(exn)
    except Exception as exn:  # noqa: BLE001 - a crash is the point's result, not the sweep's end
        status, reason = "failed", f"crash: {type(exn).__name__}: {_first_line(exn)}"
    metrics = None
    if path.exists():
        try:
            if run is None:
                run = written_run(path, kept, warn=lambda line: None)
            metrics = compute_metrics(run)
        except Exception as exn:  # noqa: BLE001 - an unreadable log is the run's failure too
            if status == "ok":
                status, reason = "failed", f"metrics: {type(exn).__name__}: {_first_line(exn)}"
    return {"status": status, "reason": reason, "wall_s": stopwatch() - t0, "metrics": metrics}


class _Failed(Exception):
    pass


def _first_line(exn: BaseException) -> str:
    return (str(exn).strip().splitlines() or [""])[0]


def _failed(reason: str) -> dict:
    return {"status": "failed", "reason": reason, "wall_s": None, "metrics": None, "log": False, "mcap": None}


# --------------------------------------------------------------------------- executors (shell)

def run_local(tasks: list[dict], jobs: int) -> Iterator[tuple[dict, dict]]:
    """Run the tasks on a process pool of `jobs` workers (see `pool_context`), yielding
    (task, result) as they finish. At most `jobs` are in flight, so a worker that dies
    (the pool breaks) is pinned on the runs it held: they are redone in a new pool, and a
    run that breaks the pool twice is recorded failed."""
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    queue = deque(tasks)
    strikes: Counter = Counter()
    engines = {t["engine"] for t in tasks}
    while queue:
        pool = ProcessPoolExecutor(max_workers=max(1, min(jobs, len(queue))), mp_context=pool_context(engines),
                                   initializer=_interrupts_off)
        inflight: dict = {}
        broken: list[dict] = []
        try:
            while (queue or inflight) and not broken:
                while queue and len(inflight) < jobs:
                    t = queue.popleft()
                    inflight[pool.submit(_run_point_here, t)] = t
                done, _ = wait(inflight, return_when=FIRST_COMPLETED)
                for f in done:
                    t = inflight.pop(f)
                    try:
                        res = f.result()
                    except BrokenProcessPool:
                        broken.append(t)
                        continue
                    except Exception as exn:  # noqa: BLE001
                        res = _failed(f"crash: {type(exn).__name__}: {exn}")
                    yield t, res
        finally:
            pool.shutdown(wait=True, cancel_futures=True)
        for t in [*broken, *inflight.values()]:
            strikes[t["name"]] += 1
            if strikes[t["name"]] >= 2:
                yield t, _failed("crash: its worker process died (twice)")
            else:
                queue.appendleft(t)


def _interrupts_off() -> None:
    """A pool worker between runs lets Ctrl-C pass (the sweep stops the pool): taken while
    idle, it printed a traceback of the worker's wait for work."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _run_point_here(task: dict) -> dict:
    """`run_point` in a local pool's worker: Ctrl-C interrupts the run (which ends its log
    as interrupted), and is let pass again once it is over."""
    signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        return run_point(task)
    finally:
        signal.signal(signal.SIGINT, signal.SIG_IGN)


def pool_context(engines: set[str]):
    """How the pool starts its workers: forked from this process where that is safe
    (Linux, and this process runs no other thread, Python's or native, whose locks a fork
    could copy held: OpenBLAS has one unless it runs one thread, as the CLI has it), after
    importing what the runs of `engines` need, so that a worker starts with it all (and
    shares its pages): its first run then starts about 0.9 s sooner than in a fresh
    interpreter (spawn), which imports it all again. Spawn elsewhere."""
    import multiprocessing

    if not _single_threaded():
        return multiprocessing.get_context("spawn")
    from . import metrics, runlog  # noqa: F401 - every run's
    from ..bus.log import recorder  # noqa: F401
    if "simulate" in engines:
        from . import simulate  # noqa: F401
    if "emulate" in engines:
        from . import emulate  # noqa: F401
    sys.stdout.flush()  # a fork copies what is buffered, and each worker would write it again
    sys.stderr.flush()
    return multiprocessing.get_context("fork")


def _single_threaded() -> bool:
    try:
        return sys.platform == "linux" and len(os.listdir("/proc/self/task")) == 1
    except OSError:
        return False


DASK_CONNECT_S = 10.0  # to reach the scheduler
DASK_WORKER_S = 60.0  # for a first worker to join it


def _check_address(address: str) -> None:
    """A scheduler's address is [PROTOCOL://]HOST:PORT, as Dask parses it (SweepError
    otherwise, before any wait)."""
    from distributed.comm.addressing import get_address_host_port

    try:
        get_address_host_port(address if "://" in address else f"tcp://{address}")
    except ValueError:
        raise SweepError(f"--scheduler {address}: not an address: give tcp://HOST:PORT") from None


def connect_dask(address: str):
    """A `distributed.Client` of the cluster at `address`, once it has a worker; SweepError
    (one line) when there is no scheduler there or no worker joins in time."""
    from distributed import Client

    wait_s = DASK_WORKER_S
    try:
        client = Client(address, timeout=DASK_CONNECT_S, set_as_default=False)
    except (OSError, TimeoutError) as exn:
        raise SweepError(f"--scheduler {address}: cannot connect: {_first_line(exn)}") from None
    try:
        client.wait_for_workers(1, timeout=wait_s)
    except TimeoutError:
        client.close()
        raise SweepError(f"--scheduler {address}: no worker joined the cluster within {wait_s:g} s") from None
    return client


def run_dask(tasks: list[dict], client) -> Iterator[tuple[dict, dict]]:
    """Run the tasks on the Dask cluster of `client`, yielding (task, result) as they
    finish; each result carries its log's bytes (the workers may be on other hosts). Dask
    reruns a task whose worker died on another one; a task it gives up on is failed."""
    from distributed import as_completed

    futures = {client.submit(run_point, t, pure=False, key=f"coopcruise-sweep-{t['name']}-{os.urandom(4).hex()}"): t
               for t in tasks}
    try:
        for f in as_completed(list(futures), loop=client.loop):
            t = futures.pop(f)
            try:
                res = f.result()
            except Exception as exn:  # noqa: BLE001 - the cluster lost the task (KilledWorker, ...)
                res = _failed(f"crash: {type(exn).__name__}: {_first_line(exn)}")
            f.release()
            yield t, res
    finally:
        if futures:
            client.cancel(list(futures))


# --------------------------------------------------------------------------- the sweep (shell)

class SweepProgress:
    """`sweep [#####-----] 12/50 runs  2 failed  5 skipped  ETA 1m23s` on stderr, redrawn in
    place on a terminal, a line per tenth otherwise; silent with --quiet."""

    def __init__(self, total: int, skipped: int, quiet: bool, stream=None):
        self.total, self.skipped, self.quiet = total, skipped, quiet
        self._line = ProgressLine(stream)
        self.done = self.failed = 0
        self.t0 = stopwatch()

    def update(self, status: str | None = None) -> None:
        if status is not None:
            self.done += 1
            self.failed += status != "ok"
        if self.quiet:
            return
        n = self.total - self.skipped
        wall = stopwatch() - self.t0
        eta = _duration(wall / self.done * (n - self.done)) if self.done else "?"
        width = 24
        fill = int(round(width * (self.skipped + self.done) / max(self.total, 1)))
        line = (f"sweep [{'#' * fill}{'-' * (width - fill)}] {self.skipped + self.done}/{self.total} runs"
                f"  {self.failed} failed" + (f"  {self.skipped} skipped (done before)" if self.skipped else "")
                + (f"  ETA {eta}" if self.done < n else f"  in {_duration(wall)}"))
        self._line.show(self.done, n, line)


@dataclass(frozen=True)
class SweepResult:
    out: Path
    runs: int
    ran: int
    skipped: int
    failed: int
    wall_s: float
    report: Path


def default_jobs(engine: str) -> int:
    """Every core for simulate; a quarter of them for emulate, whose runs are each
    n_vehicles + 3 processes (and real-time ones must keep their deadlines)."""
    cpus = os.cpu_count() or 1
    return cpus if engine == "simulate" else max(1, cpus // 4)


def run_sweep(plan: Plan, out: str | Path, *, jobs: int | None = None, scheduler: str | None = None,
              timeout: float | None = None, quiet: bool = False, force: bool = False,
              stream=None) -> SweepResult:
    """Run every run of `plan` not done yet in `out`, then write metrics.csv, summary.csv,
    the figures and report.md (also when interrupted, for the runs done)."""
    t0 = stopwatch()
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise SweepError(f"--out {out}: not a folder")
    if jobs is not None and scheduler:
        raise SweepError("--jobs is for the local pool: with --scheduler the cluster's workers run the points")
    if jobs is not None and jobs < 1:
        raise SweepError(f"--jobs {jobs}: need at least one")
    if timeout is not None and timeout <= 0:
        raise SweepError(f"--timeout {timeout:g}: must be positive")
    if scheduler:
        _check_address(scheduler)
    created = not out.exists()
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exn:
        raise SweepError(f"--out {out}: cannot make the folder: {exn.strerror or exn}") from None
    records = _open_folder(plan, out, force)
    todo = [r for r in plan.runs if not _done(records.get(r.key), out)]
    skipped = len(plan.runs) - len(todo)
    stale = [rec for rec in (records.get(r.key) for r in todo)
             if rec and rec["status"] == "ok" and _revision(rec) != ENGINE_REVISION]
    if stale and not quiet:
        made_by = ", ".join(map(str, sorted({_revision(rec) for rec in stale})))
        print(f"sweep: {counted(len(stale), 'run')} made by another revision of the engines "
              f"({made_by}; this one is {ENGINE_REVISION}) run again", file=stream or sys.stderr)
    by_name = {r.name: r for r in todo}
    tasks = [{"name": r.name, "scenario": r.scenario, "engine": plan.engine, "clock": plan.clock,
              "timeout_s": timeout or default_timeout(r.scenario["duration_s"]),
              "out_dir": None if scheduler else str(out.resolve())} for r in todo]
    try:
        client = connect_dask(scheduler) if scheduler and tasks else None
    except SweepError:
        if created and not any(out.iterdir()):  # nothing ran: leave no empty folder behind
            out.rmdir()
        raise
    manifest = {"version": MANIFEST_VERSION, "scenario": plan.ref, **plan.identity(),
                "command": command_line(plan, out, timeout), "runs": plan.grid.n_runs,
                "figures": _read_manifest(out).get("figures", [])}
    progress = SweepProgress(len(plan.runs), skipped, quiet, stream)
    ran = 0
    workers = jobs or default_jobs(plan.engine)
    helper = FigureHelper() if plan.engine == "simulate" and plan.grid.varying else None  # an emulated run wants every core

    def core_idle(left: int) -> bool:  # no run needs one of the cores from now on
        return (os.cpu_count() or 1) > (0 if client else min(workers, left))

    try:
        if helper and core_idle(len(tasks)):
            helper.warm()
        _write_atomic(out / MANIFEST, json.dumps(manifest, indent=2) + "\n")
        if todo:
            progress.update()
        results = run_dask(tasks, client) if client else run_local(tasks, workers)
        with (out / JOURNAL).open("a") as journal:
            for task, res in results:
                run = by_name[task["name"]]
                log = f"{run.name}.mcap"
                if res.get("mcap") is not None:
                    _write_atomic(out / log, res["mcap"])
                rec = {"key": run.key, "name": run.name, "overrides": plan.grid.assignments(run.values),
                       "seed": run.seed, "status": res["status"], "reason": res["reason"], "wall_s": res["wall_s"],
                       "log": log if res.get("log") else "", "metrics": res["metrics"],
                       "revision": _revision(res)}
                journal.write(json.dumps(rec) + "\n")
                journal.flush()
                records[run.key] = rec
                ran += 1
                progress.update(res["status"])
                if helper and core_idle(len(tasks) - ran):
                    helper.warm()
    finally:
        if client is not None:
            client.close()
        where = (f"the Dask cluster at {scheduler}" if scheduler else
                 f"a local pool of {counted(min(workers, len(tasks)), 'worker process', 'worker processes')}")
        try:
            report = write_outputs(plan, out, records, manifest, where if tasks else None, stopwatch() - t0, helper)
        finally:
            if helper:
                helper.close()
    failed = sum(1 for r in plan.runs if r.key in records and records[r.key]["status"] != "ok")
    return SweepResult(out, len(plan.runs), ran, skipped, failed, stopwatch() - t0, report)


def _done(rec: dict | None, out: Path) -> bool:
    """A run is done when its last record is ok, of this code's revision, and its log is
    still there."""
    return bool(rec and rec["status"] == "ok" and _revision(rec) == ENGINE_REVISION
                and rec.get("log") and (out / rec["log"]).is_file())


def _revision(rec: dict) -> int:
    """The ENGINE_REVISION that made a run's record or result (1: one from before revisions)."""
    return rec.get("revision", 1)


def _read_manifest(out: Path) -> dict:
    try:
        return json.loads((out / MANIFEST).read_text())
    except (OSError, json.JSONDecodeError):
        return {}


def read_journal(out: Path) -> dict[str, dict]:
    """The runs recorded in `out`, the last record of each run winning; a torn last line
    (the sweep was killed while writing it) is skipped."""
    records: dict[str, dict] = {}
    try:
        lines = (out / JOURNAL).read_text().splitlines()
    except OSError:
        return records
    for line in lines:
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(rec, dict) and "key" in rec and "status" in rec:
            records[rec["key"]] = rec
    return records


def _open_folder(plan: Plan, out: Path, force: bool) -> dict[str, dict]:
    """The records of `out` this plan can use: all of them for the same grid; refuse
    another grid unless `force`, which keeps only the runs of the new grid (it deletes
    the other runs' logs: they belong to the sweep being replaced)."""
    old = _read_manifest(out)
    records = read_journal(out)
    if not old:
        return records
    mine = plan.identity()
    theirs = {k: old.get(k) for k in mine}
    if theirs == mine:
        return records
    if not force:
        what = next(k for k in mine if theirs[k] != mine[k])
        what = {"scenario_digest": "the scenario", "axes": "the grid"}.get(what, f"--{what}")
        raise SweepError(f"--out {out}: holds another sweep ({what} differs: {old.get('command', '?')}); "
                         f"use another folder, or --force to replace it")
    keep = {r.key for r in plan.runs}
    for key, rec in list(records.items()):
        if key not in keep:
            if rec.get("log"):
                (out / rec["log"]).unlink(missing_ok=True)
            del records[key]
    _write_atomic(out / JOURNAL, "".join(json.dumps(r) + "\n" for r in records.values()))
    return records


def _write_atomic(path: Path, data: str | bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    if isinstance(data, bytes):
        tmp.write_bytes(data)
    else:
        tmp.write_text(data)
    os.replace(tmp, path)


def write_outputs(plan: Plan, out: Path, records: dict[str, dict], manifest: dict, where: str | None,
                  wall_s: float, helper: FigureHelper | None = None) -> Path:
    """metrics.csv, summary.csv, the figures and report.md. `where` None: nothing ran
    (a rerun of a finished sweep), so what the folder holds is kept where it is already
    what these records give: the figures are not drawn again, and report.md still says
    how the runs were made."""
    header, rows = metrics_rows(plan.grid, plan.runs, records)
    sheader, srows = summarize(plan.grid, plan.runs, records)
    tables = {"metrics.csv": csv_text(header, rows), "summary.csv": csv_text(sheader, srows)}
    report = out / "report.md"
    if where is None and _current(out, tables, manifest, expected_figures(plan.grid, srows)):
        return report
    for name, text in tables.items():
        _write_atomic(out / name, text)
    for old in manifest.get("figures", []):
        (out / old).unlink(missing_ok=True)
    figures = plot_sweep(plan.grid, srows, out, helper, figure_context(plan))
    manifest["figures"] = [p.name for p in figures]
    _write_atomic(out / MANIFEST, json.dumps(manifest, indent=2) + "\n")
    _write_atomic(report, report_text(plan, manifest["command"], records, srows, figures,
                                      where or "nothing left to run", wall_s))
    return report


def _current(out: Path, tables: dict[str, str], manifest: dict, figures: list[str]) -> bool:
    """Does `out` hold these tables, the figures they give (listed in its manifest, which
    is written once they are all drawn) and a report?"""
    def same(name: str) -> bool:
        try:
            return (out / name).read_text() == tables[name]
        except OSError:
            return False

    return (all(same(name) for name in tables) and manifest.get("figures") == figures
            and all((out / f).is_file() for f in [*figures, "report.md"]))


def counted(n: int, one: str, many: str | None = None) -> str:
    return f"{n:,} {one if n == 1 else many or one + 's'}"


def report_text(plan: Plan, command: str, records: dict[str, dict], srows: list[dict], figures: list[Path],
                where: str, wall_s: float) -> str:
    g = plan.grid
    recs = [records[r.key] for r in plan.runs if r.key in records]
    failed = [(r, records[r.key]) for r in plan.runs if r.key in records and records[r.key]["status"] != "ok"]
    lines = [f"# Sweep of {plan.ref}", "", "Reproduce it (a rerun skips the runs done and redoes the failed ones):", "",
             "```sh", command, "```", ""]
    axes = ", ".join(f"`{a.path}` ({len(a.values)}: {', '.join(format_value(v) for v in a.values[:12])}"
                     f"{', ...' if len(a.values) > 12 else ''})" for a in g.axes) or "none"
    engine = plan.engine + (f", clock {plan.clock}" if plan.engine == "emulate" else "")
    seeds = "1 seed (the scenario's)" if g.seeds == 1 else f"{g.seeds} seeds (the scenario's seed + 0..{g.seeds - 1})"
    lines += [f"* grid: {axes}; {counted(g.n_points, 'point')} x {seeds} = {counted(g.n_runs, 'run')}",
              f"* engine: {engine}; the last invocation: {where}, {_duration(wall_s)}",
              f"* runs recorded: {len(recs)} of {g.n_runs}: {len(recs) - len(failed)} ok, {len(failed)} failed", ""]
    unsynced = [", ".join(assignment(g.axes[k].path, row[g.axes[k].path]) for k in g.varying) or "the point"
                for row in srows if _unsynced(row)]
    if unsynced:
        lines += ["Not synchronized (in a seed or more): " + "; ".join(f"`{u}`" for u in unsynced[:50])
                  + (f" and {len(unsynced) - 50} more" if len(unsynced) > 50 else ""), ""]
    if failed:
        lines += ["Failed runs:", ""]
        lines += [f"* `{r.name}`: {rec['reason']}" for r, rec in failed[:30]]
        if len(failed) > 30:
            lines.append(f"* ... and {len(failed) - 30} more (metrics.csv has them all)")
        lines.append("")
    if figures:
        if len(g.varying) >= 2:
            key = ("Heatmaps over the two leading axes; x: not synchronized (in at least one seed); grey: no value "
                   "(no run completed, or a figure the point has none of, such as an agreement never reached).")
        else:
            key = ("Against the one axis; x: not synchronized (in at least one seed); a dotted line: every run of "
                   "the point failed.")
        lines += ["## Figures", "", key, ""]
        lines += [f"![{p.stem}]({p.name})" for p in figures]
        lines.append("")
    lines += ["## Per point", "", "Mean over the seeds of the runs that completed (all of them in `summary.csv`, "
              "every run in `metrics.csv`).", ""]
    cols = [a.path for a in g.axes if len(a.values) > 1] or [a.path for a in g.axes]
    figs = [("synchronized_mean", "synchronized (share)"), ("bargain_reached_mean", "bargain reached (share)"),
            ("string_stable_mean", "string stable (share)"),
            *[(f"{k}_mean", f"{title} ({unit})" if unit else title) for k, title, unit in FIGURES]]
    figs = [(c, t) for c, t in figs if srows and c in srows[0]]
    head = [*[axis_label(c) for c in cols], "runs", "failed", *[t for _, t in figs]]
    lines += ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    for row in srows[:500]:
        cells = [format_value(row[c]) for c in cols] + [str(row["runs"]), str(row["failed"])]
        cells += [_fmt(row.get(c)) for c, _ in figs]
        lines.append("| " + " | ".join(cells) + " |")
    if len(srows) > 500:
        lines += ["", f"({len(srows) - 500} more points in summary.csv)"]
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------- figures (shell)

MAX_FACETS = 16
_MARKS = "\nx: not synchronized (a seed or more); grey: no value"


def figure_context(plan: Plan) -> str:
    """What every figure of a sweep holds fixed, in its title: the scenario, the engine,
    the overrides of one value and the seeds, e.g. `paper-emu-nonsymmetric, simulate; v2v
    jitter (ms) = 20; 3 seeds`."""
    name = plan.runs[0].scenario["name"]  # the scenario's own (a file's stem unless it names itself)
    engine = plan.engine if plan.engine == "simulate" else f"{plan.engine} ({plan.clock})"
    fixed = ", ".join(_setting(a.path, a.values[0]) for a in plan.grid.axes if len(a.values) == 1)
    return "; ".join(x for x in (f"{name}, {engine}", fixed, counted(plan.grid.seeds, "seed")) if x)


def _setting(path: str, v: Any) -> str:
    """An override as a figure's title gives it: `v2v jitter (ms) = 20`."""
    return f"{axis_label(path)} = {format_value(v)}"


def _figure_specs(grid: Grid, srows: list[dict]) -> list[tuple[str, str, str]]:
    if not grid.varying or not srows:
        return []
    return [(key, title, unit) for key, title, unit in FIGURES if f"{key}_mean" in srows[0]]


def expected_figures(grid: Grid, srows: list[dict]) -> list[str]:
    """The files `plot_sweep` writes for these rows, in its order."""
    return [f"{key}.png" for key, _, _ in _figure_specs(grid, srows)]


def plot_sweep(grid: Grid, srows: list[dict], out: Path, helper: "FigureHelper | None" = None,
               context: str = "") -> list[Path]:
    """One PNG per figure of FIGURES that the runs have: a heatmap over the two leading
    varying axes (one panel per combination of the further ones, up to MAX_FACETS), or a
    line (mean, std over the seeds as error bars) when one axis varies; none for a single
    point. An x marks a point where a run did not synchronize; `context` (what the sweep
    holds fixed: `figure_context`) is in each figure's title. With a started `helper`, it
    draws every other figure meanwhile, the first among them (the same file as drawn
    here)."""
    keys = _figure_specs(grid, srows)
    if not keys:
        return []
    # the larger half goes to the helper: this process has the tables too
    away = helper.draw(grid, srows, out, keys[0::2], context) if helper else []
    written = [draw_figure(grid, srows, out, *spec, context) for spec in (keys[1::2] if away else keys)]
    for spec, future in zip(keys[0::2], away):
        try:
            written.append(future.result())
            helper.drawn += 1
        except Exception:  # noqa: BLE001 - the helper died: the figure is drawn here
            written.append(draw_figure(grid, srows, out, *spec, context))
    order = {k[0]: i for i, k in enumerate(keys)}
    return sorted(written, key=lambda p: order[p.stem])


def draw_figure(grid: Grid, srows: list[dict], out: Path, key: str, title: str, unit: str, context: str = "") -> Path:
    """One figure of `plot_sweep`, as `out/<key>.png`."""
    plt, _ = _pyplot()
    fig = figure(grid, srows, key, title, unit, context)
    path = out / f"{key}.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def figure(grid: Grid, srows: list[dict], key: str, title: str, unit: str, context: str = ""):
    """The matplotlib figure `draw_figure` saves: a line plot for one varying axis,
    heatmaps for more."""
    plt, np = _pyplot()
    vary = grid.varying
    label = f"{title} ({unit})" if unit else title
    if len(vary) == 1:
        return _line_plot(plt, np, grid, vary[0], srows, key, label, context)
    return _heatmaps(plt, np, grid, vary, srows, key, label, context)


def _quiet_pyplot():
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
    return _pyplot()


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    return plt, np


class FigureHelper:
    """A second process for the report's figures, started (`warm`) once the sweep's last
    runs leave a core idle: its start and matplotlib's import (about 0.5 s each side) then
    cost no run anything, and the figures are drawn two at a time. This process imports
    matplotlib meanwhile too."""

    def __init__(self):
        self._pool = None
        self.drawn = 0  # figures it drew

    def warm(self) -> None:
        if self._pool is not None:
            return
        import multiprocessing
        import threading
        from concurrent.futures import ProcessPoolExecutor

        self._pool = ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"), initializer=_quiet_pyplot)
        # the process starts now, not at the first figure, with Ctrl-C blocked until it
        # ignores it (the sweep stops it): it printed a traceback of its imports otherwise
        old = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
        try:
            self._pool.submit(int)
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, old)
        threading.Thread(target=_pyplot, name="matplotlib-import", daemon=True).start()

    def draw(self, grid: Grid, srows: list[dict], out: Path, specs: list[tuple[str, str, str]],
             context: str = "") -> list:
        """Futures of `draw_figure` for `specs`; none if the helper was never started."""
        if self._pool is None:
            return []
        try:
            return [self._pool.submit(draw_figure, grid, srows, out, *spec, context) for spec in specs]
        except RuntimeError:  # a broken pool: everything is drawn here
            return []

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None


def _numeric_axis(values) -> bool:
    return all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values)


def _wrap(text: str, width: int) -> str:
    """A figure's context on lines of at most `width` characters, broken after its parts."""
    lines: list[str] = []
    for part in re.split(r"(?<=[;,]) ", text):
        if lines and len(lines[-1]) + 1 + len(part) <= width:
            lines[-1] += " " + part
        else:
            lines.append(part)
    return "\n".join(lines)


def _unsynced(row: dict) -> bool:
    s = row.get("synchronized_mean")
    return row["runs"] > row["failed"] and (s is None or s < 1.0)


def _line_plot(plt, np, grid, k, srows, key, label, context=""):
    ax_def = grid.axes[k]
    xs = list(ax_def.values) if _numeric_axis(ax_def.values) else list(range(len(ax_def.values)))
    y = np.array([np.nan if r.get(f"{key}_mean") is None else r[f"{key}_mean"] for r in srows], float)
    e = np.array([0.0 if r.get(f"{key}_std") is None else r[f"{key}_std"] for r in srows], float)
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    ax.errorbar(xs, y, yerr=e, marker="o", lw=1.4, capsize=3, color="C0", label="mean, std over the seeds")
    bad = [i for i, r in enumerate(srows) if _unsynced(r)]
    if bad:
        floor = float(np.nanmin(y)) if np.isfinite(y).any() else 0.0
        ax.plot([xs[i] for i in bad], [y[i] if np.isfinite(y[i]) else floor for i in bad], "x", color="C3",
                ms=11, mew=2.5, label="not synchronized (a seed or more)")
    ax.legend(fontsize=8)
    failed = [i for i, r in enumerate(srows) if r["runs"] and r["runs"] == r["failed"]]
    for i in failed:
        ax.axvline(xs[i], color="0.6", ls=":", lw=1)
    if not _numeric_axis(ax_def.values):
        ax.set_xticks(xs, [format_value(v) for v in ax_def.values])
    ax.set_xlabel(axis_label(ax_def.path))
    ax.set_ylabel(label)
    note = "dotted: every run of the point failed" if failed else ""
    if context or note:
        ax.set_title("\n".join(x for x in (_wrap(context, 72), note) if x), fontsize=9)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def _heatmaps(plt, np, grid, vary, srows, key, label, context=""):
    kx, ky, rest = vary[0], vary[1], vary[2:]
    points = grid.points()
    facets = list(itertools.product(*(grid.axes[k].values for k in rest))) or [()]
    shown = facets[:MAX_FACETS]
    ncol = min(len(shown), 4)
    nrow = math.ceil(len(shown) / ncol)
    fig, axs = plt.subplots(nrow, ncol, figsize=(5.6 * ncol, 4.4 * nrow), squeeze=False)
    xv, yv = grid.axes[kx].values, grid.axes[ky].values
    cells = []
    for facet in shown:
        Z = np.full((len(yv), len(xv)), np.nan)
        mark = np.zeros_like(Z, bool)
        dead = np.zeros_like(Z, bool)
        for values, row in zip(points, srows):
            if tuple(values[k] for k in rest) != facet:
                continue
            ix, iy = xv.index(values[kx]), yv.index(values[ky])
            v = row.get(f"{key}_mean")
            Z[iy, ix] = np.nan if v is None else v
            mark[iy, ix] = _unsynced(row)
            dead[iy, ix] = row["runs"] > 0 and row["runs"] == row["failed"]
        cells.append((facet, Z, mark, dead))
    finite = np.concatenate([Z[np.isfinite(Z)] for _, Z, _, _ in cells])
    vmin, vmax = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
    cmap = plt.get_cmap("viridis").with_extremes(bad="0.85")
    for n, (facet, Z, mark, dead) in enumerate(cells):
        ax = axs[n // ncol][n % ncol]
        im = ax.imshow(Z, origin="lower", aspect="auto", cmap=cmap, vmin=vmin, vmax=vmax if vmax > vmin else vmin + 1)
        if Z.size <= 144:
            for iy in range(Z.shape[0]):
                for ix in range(Z.shape[1]):
                    text = "failed" if dead[iy, ix] else ("never" if key == "agreement_time_s" else "")
                    if np.isfinite(Z[iy, ix]):
                        text = cell_text(float(Z[iy, ix]))
                    light = np.isfinite(Z[iy, ix]) and (Z[iy, ix] - vmin) <= 0.6 * (vmax - vmin)
                    ax.text(ix, iy + 0.28, text, ha="center", va="center", fontsize=8,
                            color="white" if light else "black")
        ys, xs_ = np.nonzero(mark)
        if ys.size:
            ax.plot(xs_, ys - 0.1, "x", color="C3", ms=12, mew=2.5)
        ax.set_xticks(range(len(xv)), [format_value(v) for v in xv])
        ax.set_yticks(range(len(yv)), [format_value(v) for v in yv])
        ax.set_xlabel(axis_label(grid.axes[kx].path))
        ax.set_ylabel(axis_label(grid.axes[ky].path))
        sub = ", ".join(_setting(grid.axes[k].path, v) for k, v in zip(rest, facet))
        ax.set_title(sub if rest else "\n".join(x for x in (label, _wrap(context, 64)) if x) + _MARKS, fontsize=10)
        if finite.size:  # (no cell has a value, e.g. agreement never reached: a scale would mean nothing)
            fig.colorbar(im, ax=ax, label=label)
    for n in range(len(cells), nrow * ncol):
        axs[n // ncol][n % ncol].axis("off")
    if rest:
        more = f" (first {MAX_FACETS} of {len(facets)} panels)" if len(facets) > MAX_FACETS else ""
        fig.suptitle(label + more + (f"\n{_wrap(context, 40 + 30 * ncol)}" if context else "") + _MARKS)
    fig.tight_layout()
    return fig

