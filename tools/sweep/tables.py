"""The tables of a sweep: a row per run (metrics.csv) and per point (summary.csv), pure."""

from __future__ import annotations

import csv
import io
import json
import math
from typing import Any, Iterable

from .grid import Grid
from .journal import RunRecord
from .plan import RunSpec

# the figures drawn as heatmaps (two axes) or line plots (one axis): key, title, unit
FIGURES: tuple[tuple[str, str, str], ...] = (
    ("sync_error_rms", "synchronization error (RMS over the run)", "m, m/s"),
    ("agreement_time_s", "agreement time", "s"),
    ("string_gain_peak_max", "worst peak spacing-error ratio", ""),
    ("string_gain_l2_max", "worst L2 spacing-error ratio", ""),
    ("disagreement_steps", "disagreement steps", "vehicle-steps"),
    ("min_gap_m", "minimum gap", "m"),
)


# figures that measure the machine rather than the run: left out where engines are compared
TIMING_COLUMNS = ("wall_s", "solve_ms_p50", "solve_ms_p99")


def metric_columns(records: Iterable["RunRecord"]) -> list[str]:
    """Every figure the records have, in the order `compute_metrics` gives them."""
    cols: dict[str, None] = {}
    for r in records:
        for k in r.figures:
            cols.setdefault(k, None)
    return list(cols)


def metrics_rows(grid: Grid, runs: list["RunSpec"], records: dict[str, "RunRecord"]) -> tuple[list[str], list[dict]]:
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
        m = rec.figures
        for k, col in fig_cols.items():
            v = m.get(k)
            row[col] = json.dumps(v) if isinstance(v, (list, dict)) else v  # per-vehicle lists as JSON
        row.update(wall_s=rec.wall_s, status=rec.status, reason=rec.reason, log=rec.log)
        rows.append(row)
    return header, rows


def _numeric(v: Any) -> bool:
    return isinstance(v, (int, float)) and not (isinstance(v, float) and math.isnan(v))


def summarize(grid: Grid, runs: list["RunSpec"], records: dict[str, "RunRecord"]) -> tuple[list[str], list[dict]]:
    """summary.csv: per point, `runs` (with a record), `failed`, and `<figure>_mean`,
    `<figure>_std` (population std over the seeds, 0 for one seed) of every numeric figure
    over its runs with status ok (booleans count 0/1; a null is left out)."""
    by_point: dict[int, list[RunRecord]] = {}
    for run in runs:
        if run.key in records:
            by_point.setdefault(run.point, []).append(records[run.key])
    every = [r for recs in by_point.values() for r in recs]
    drawn = {k for k, _, _ in FIGURES}

    def numeric_figure(k: str) -> bool:  # numbers where not null; a drawn figure also when always null
        vals = [r.figures.get(k) for r in every]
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
        ok = [r for r in recs if r.status == "ok"]
        row: dict[str, Any] = dict(zip(axis_cols, values))
        row.update(runs=len(recs), failed=len(recs) - len(ok))
        for k in [*numeric, "wall_s"]:
            xs = [float(r.figures.get(k) if k != "wall_s" else r.wall_s) for r in ok
                  if _numeric(r.figures.get(k) if k != "wall_s" else r.wall_s)]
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


def collided(row: dict) -> bool:
    """A point of which a run collided (`collided_mean`: the share of its runs)."""
    c = row.get("collided_mean")
    return c is not None and c > 0


def not_synchronized(row: dict) -> bool:
    """A point of which a run that completed did not synchronize."""
    s = row.get("synchronized_mean")
    return row["runs"] > row["failed"] and (s is None or s < 1.0)
