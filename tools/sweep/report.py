"""A sweep's report (report.md) and the prose of its figures."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from .tables import FIGURES, not_synchronized
from .grid import assignment, axis_label, format_value
from .journal import RunRecord
from .plan import Plan


def cell_text(v: float, span: float = 0.0) -> str:
    """A heatmap cell's value: 3 significant digits, without an exponent from 100 up to a
    million (1008 disagreement steps read 1008, not 1.01e+03), and as many more as it
    takes for the cells of a map whose values span only `span` to read apart (17.897 and
    17.914, not 17.9 twice)."""
    digits = 3
    if span > 0 and v != 0:
        digits = max(3, min(12, math.ceil(math.log10(abs(v) / span)) + 1))
    if digits == 3 and 100 <= abs(v) < 1e6:
        return f"{v:.0f}"
    return f"{v:.{digits}g}"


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


def counted(n: int, one: str, many: str | None = None) -> str:
    return f"{n:,} {one if n == 1 else many or one + 's'}"


def report_text(plan: Plan, command: str, records: dict[str, RunRecord], srows: list[dict], figures: list[Path],
                where: str, wall_s: float) -> str:
    g = plan.grid
    recs = [records[r.key] for r in plan.runs if r.key in records]
    failed = [(r, records[r.key]) for r in plan.runs if r.key in records and records[r.key].status != "ok"]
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
                for row in srows if not_synchronized(row)]
    if unsynced:
        lines += ["Not synchronized (in a seed or more): " + "; ".join(f"`{u}`" for u in unsynced[:50])
                  + (f" and {len(unsynced) - 50} more" if len(unsynced) > 50 else ""), ""]
    if failed:
        lines += ["Failed runs:", ""]
        lines += [f"* `{r.name}`: {rec.reason}" for r, rec in failed[:30]]
        if len(failed) > 30:
            lines.append(f"* ... and {len(failed) - 30} more (metrics.csv has them all)")
        lines.append("")
    hits = [(r, records[r.key]) for r in plan.runs if r.key in records
            and records[r.key].figures.get("collided")]
    if hits:
        lines += ["Runs with a collision (a result, not a failure):", ""]
        for r, rec in hits[:30]:
            first = rec.metrics["collisions"][0]
            lines.append(f"* `{r.name}`: vehicle {first['vehicle']} at t={first['t']:g} s (gap {first['gap_m']:.3g} m)"
                         + (f", and {len(rec.metrics['collisions']) - 1} more" if len(rec.metrics["collisions"]) > 1
                            else ""))
        if len(hits) > 30:
            lines.append(f"* ... and {len(hits) - 30} more (metrics.csv has them all)")
        lines.append("")
    astray = [(r, records[r.key].metrics["uncontrolled"]) for r in plan.runs if r.key in records
              and records[r.key].figures.get("uncontrolled")]
    if astray:
        lines += ["Runs in which a vehicle lost its controller for longer than faults.uncontrolled_s:", ""]
        lines += [f"* `{r.name}`: " + ", ".join(f"vehicle {u['vehicle']} at t={u['t']:g} s" for u in us)
                  for r, us in astray[:30]]
        if len(astray) > 30:
            lines.append(f"* ... and {len(astray) - 30} more (metrics.csv has them all)")
        lines.append("")
    if figures:
        if len(g.varying) >= 2:
            key = ("Heatmaps over the two leading axes; x: not synchronized (in at least one seed); !: a collision (in "
                   "at least one seed); grey: no value (no run completed, or a figure the point has none of, such as "
                   "an agreement never reached).")
        else:
            key = ("Against the one axis; x: not synchronized (in at least one seed); a triangle: a collision (in at "
                   "least one seed); a dotted line: every run of the point failed.")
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
