"""A sweep's figures: heatmaps over two axes, a line plot over one, drawn by matplotlib."""

from __future__ import annotations

import itertools
import math
import re
from pathlib import Path
from typing import Any

from .grid import Grid, axis_label, format_value
from .plan import Plan
from .report import cell_text, counted
from .tables import FIGURES, collided, not_synchronized


MAX_FACETS = 16


_MARKS = "\nx: not synchronized (a seed or more); !: a collision; grey: no value"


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


def plot_sweep(grid: Grid, srows: list[dict], out: Path, context: str = "") -> list[Path]:
    """One PNG per figure of FIGURES that the runs have: a heatmap over the two leading
    varying axes (one panel per combination of the further ones, up to MAX_FACETS), or a
    line (mean, std over the seeds as error bars) when one axis varies; none for a single
    point. An x marks a point where a run did not synchronize; `context` (what the sweep
    holds fixed: `figure_context`) is in each figure's title."""
    return [draw_figure(grid, srows, out, *spec, context) for spec in _figure_specs(grid, srows)]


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


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    return plt, np


def _numeric_axis(values) -> bool:
    return all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values)


def _tick(v: Any) -> str:
    """An axis value as a tick: a plug-in (`path/file.py:Class`) by its class's name."""
    text = format_value(v)
    return text.rpartition(":")[2] if isinstance(v, str) and ":" in v else text


def _wrap(text: str, width: int) -> str:
    """A figure's context on lines of at most `width` characters, broken after its parts."""
    lines: list[str] = []
    for part in re.split(r"(?<=[;,]) ", text):
        if lines and len(lines[-1]) + 1 + len(part) <= width:
            lines[-1] += " " + part
        else:
            lines.append(part)
    return "\n".join(lines)


def _line_plot(plt, np, grid, k, srows, key, label, context=""):
    ax_def = grid.axes[k]
    xs = list(ax_def.values) if _numeric_axis(ax_def.values) else list(range(len(ax_def.values)))
    y = np.array([np.nan if r.get(f"{key}_mean") is None else r[f"{key}_mean"] for r in srows], float)
    e = np.array([0.0 if r.get(f"{key}_std") is None else r[f"{key}_std"] for r in srows], float)
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    ax.errorbar(xs, y, yerr=e, marker="o", lw=1.4, capsize=3, color="C0", label="mean, std over the seeds")
    bad = [i for i, r in enumerate(srows) if not_synchronized(r)]
    if bad:
        floor = float(np.nanmin(y)) if np.isfinite(y).any() else 0.0
        ax.plot([xs[i] for i in bad], [y[i] if np.isfinite(y[i]) else floor for i in bad], "x", color="C3",
                ms=11, mew=2.5, label="not synchronized (a seed or more)")
    hits = [i for i, r in enumerate(srows) if collided(r)]
    if hits:
        floor = float(np.nanmin(y)) if np.isfinite(y).any() else 0.0
        ax.plot([xs[i] for i in hits], [y[i] if np.isfinite(y[i]) else floor for i in hits], "^", color="C1",
                ms=10, mfc="none", mew=2, label="a collision (a seed or more)")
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
        hit = np.zeros_like(Z, bool)
        for values, row in zip(points, srows):
            if tuple(values[k] for k in rest) != facet:
                continue
            ix, iy = xv.index(values[kx]), yv.index(values[ky])
            v = row.get(f"{key}_mean")
            Z[iy, ix] = np.nan if v is None else v
            mark[iy, ix] = not_synchronized(row)
            dead[iy, ix] = row["runs"] > 0 and row["runs"] == row["failed"]
            hit[iy, ix] = collided(row)
        cells.append((facet, Z, mark, dead, hit))
    finite = np.concatenate([Z[np.isfinite(Z)] for _, Z, _, _, _ in cells])
    vmin, vmax = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
    flat = finite.size > 1 and vmax - vmin <= 1e-12 * max(abs(vmax), abs(vmin), 1e-300)
    cmap = plt.get_cmap("viridis").with_extremes(bad="0.85")
    for n, (facet, Z, mark, dead, hit) in enumerate(cells):
        ax = axs[n // ncol][n % ncol]
        im = ax.imshow(Z, origin="lower", aspect="auto", cmap=cmap, vmin=vmin, vmax=vmax if vmax > vmin else vmin + 1)
        if Z.size <= 144:
            for iy in range(Z.shape[0]):
                for ix in range(Z.shape[1]):
                    text = "failed" if dead[iy, ix] else ("never" if key == "agreement_time_s" else "")
                    if np.isfinite(Z[iy, ix]):
                        text = cell_text(float(Z[iy, ix]), 0.0 if flat else vmax - vmin)
                    light = np.isfinite(Z[iy, ix]) and (Z[iy, ix] - vmin) <= 0.6 * (vmax - vmin)
                    ax.text(ix, iy + 0.28, text, ha="center", va="center", fontsize=8,
                            color="white" if light else "black")
        ys, xs_ = np.nonzero(mark)
        if ys.size:
            ax.plot(xs_, ys - 0.1, "x", color="C3", ms=12, mew=2.5)
        for iy, ix in zip(*np.nonzero(hit)):
            ax.text(ix + 0.32, iy - 0.3, "!", ha="center", va="center", fontsize=14, fontweight="bold", color="C1")
        xt = [_tick(v) for v in xv]
        ax.set_xticks(range(len(xv)), xt, rotation=20 if max(map(len, xt)) > 10 else 0,
                      ha="right" if max(map(len, xt)) > 10 else "center")
        ax.set_yticks(range(len(yv)), [_tick(v) for v in yv])
        ax.set_xlabel(axis_label(grid.axes[kx].path))
        ax.set_ylabel(axis_label(grid.axes[ky].path))
        sub = ", ".join(_setting(grid.axes[k].path, v) for k, v in zip(rest, facet))
        ax.set_title(sub if rest else "\n".join(x for x in (label, _wrap(context, 64)) if x) + _MARKS, fontsize=10)
        if finite.size:  # (no cell has a value, e.g. agreement never reached: a scale would mean nothing)
            # a flat map (two cells or more, all equal) says so, rather than draw a scale of nothing
            fig.colorbar(im, ax=ax, label=f"{label}: every cell {cell_text(vmin)}" if flat else label)
    for n in range(len(cells), nrow * ncol):
        axs[n // ncol][n % ncol].axis("off")
    if rest:
        more = f" (first {MAX_FACETS} of {len(facets)} panels)" if len(facets) > MAX_FACETS else ""
        fig.suptitle(label + more + (f"\n{_wrap(context, 40 + 30 * ncol)}" if context else "") + _MARKS)
    fig.tight_layout()
    return fig
