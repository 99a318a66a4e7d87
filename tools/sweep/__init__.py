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
or does not complete (diverged); a failed run does not stop the sweep. A run that ends in a
collision is a result, not a failure: status `ok`, `collided` true in metrics.csv, its
cell marked in the heatmaps and its run listed in the report.

The package: `grid` (axes, ranges, names: pure), `plan` (the runs of a grid), `tables`
(metrics.csv and summary.csv: pure), `runner` (one run, where it is taken), `pool` (this
machine's processes), `cluster` (Dask), `journal` (the folder: manifest, journal, atomic
writes), `report` (report.md) and `figures` (matplotlib); `run_sweep` here ties them.
What is named below is its public surface."""

from __future__ import annotations

import json
import os
import sys
from dataclasses import dataclass
from pathlib import Path

from ...bus.engine.clock import stopwatch
from ..progress import ProgressLine
from .cluster import _check_address, connect_dask, run_dask
from .figures import expected_figures, figure, figure_context, plot_sweep  # noqa: F401 - figure: the surface
from .grid import Axis, Grid, SweepError, axis_label, expand_range, parse_axis, parse_grid  # noqa: F401 - the surface
from .journal import JOURNAL, MANIFEST, MANIFEST_VERSION, RunRecord, _done, _open_folder, _read_manifest, _write_atomic
from .plan import ENGINE_REVISION, Plan, RunSpec, command_line, plan_sweep  # noqa: F401 - the surface
from .pool import pool_context, run_local  # noqa: F401 - the surface
from .report import _duration, cell_text, counted, report_text  # noqa: F401 - the surface
from .runner import RunResult, RunTask, default_timeout  # noqa: F401 - RunResult: the surface
from .tables import TIMING_COLUMNS, csv_text, metrics_rows, summarize  # noqa: F401 - the surface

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
    _check_options(out, jobs, scheduler, timeout)
    created = not out.exists()
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exn:
        raise SweepError(f"--out {out}: cannot make the folder: {exn.strerror or exn}") from None
    records = _open_folder(plan, out, force)
    todo = [r for r in plan.runs if not _done(records.get(r.key), out)]
    skipped = len(plan.runs) - len(todo)
    stale = [rec for rec in (records.get(r.key) for r in todo)
             if rec and rec.status == "ok" and rec.revision != ENGINE_REVISION]
    if stale and not quiet:
        made_by = ", ".join(map(str, sorted({rec.revision for rec in stale})))
        print(f"sweep: {counted(len(stale), 'run')} made by another revision of the engines "
              f"({made_by}; this one is {ENGINE_REVISION}) run again", file=stream or sys.stderr)
    by_name = {r.name: r for r in todo}
    tasks = [RunTask(r.name, r.scenario, plan.engine, plan.clock, timeout or default_timeout(r.scenario["duration_s"]),
                     None if scheduler else str(out.resolve())) for r in todo]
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
    try:
        _write_atomic(out / MANIFEST, json.dumps(manifest, indent=2) + "\n")
        if todo:
            progress.update()
        results = run_dask(tasks, client) if client else run_local(tasks, workers)
        with (out / JOURNAL).open("a") as journal:
            for task, res in results:
                run = by_name[task.name]
                log = f"{run.name}.mcap"
                if res.mcap is not None:
                    _write_atomic(out / log, res.mcap)
                rec = _record(plan, run, res, log)
                journal.write(rec.to_json() + "\n")
                journal.flush()
                records[run.key] = rec
                ran += 1
                progress.update(res.status)
    finally:
        if client is not None:
            client.close()
        where = (f"the Dask cluster at {scheduler}" if scheduler else
                 f"a local pool of {counted(min(workers, len(tasks)), 'worker process', 'worker processes')}")
        report = write_outputs(plan, out, records, manifest, where if tasks else None, stopwatch() - t0)
    failed = sum(1 for r in plan.runs if r.key in records and records[r.key].status != "ok")
    return SweepResult(out, len(plan.runs), ran, skipped, failed, stopwatch() - t0, report)


def _check_options(out: Path, jobs: int | None, scheduler: str | None, timeout: float | None) -> None:
    """SweepError (one line) for options that cannot run."""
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


def _record(plan: Plan, run: RunSpec, res: RunResult, log: str) -> RunRecord:
    """A finished run's line of runs.jsonl."""
    return RunRecord(run.key, run.name, plan.grid.assignments(run.values), run.seed, res.status, res.reason,
                     res.wall_s, log if res.log else "", res.metrics, res.revision)


def write_outputs(plan: Plan, out: Path, records: dict[str, RunRecord], manifest: dict, where: str | None,
                  wall_s: float) -> Path:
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
    figures = plot_sweep(plan.grid, srows, out, figure_context(plan))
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

