"""`coopcruise plot`: the paper's figures as PNG, from logs alone.

One run: `sync.png` (position deviation and speed of every vehicle, the paper's output
synchronization), `gaps.png` (each vehicle's distance to the one ahead, `PlantState.gap`,
its minimum marked), `cost.png` (psi_i), `control.png` (u_i), `disagreement.png` (beta_i,
for controllers that have one), `network.png` (per link, the delay each delivered message
got and the drops, from the `NetEvent`s; for a run whose network is not ideal).
`--compare` with several runs: the same quantities side by side, one column per run
(bargaining, centralized, decentralized as in the paper), the y axis shared along each row
so the runs read on one scale.

Costs and disagreement points go on log axes, where a cost that has reached zero shows as
round-off (1e-47) and would take most of the picture: values below `LOG_FLOOR` are drawn at
it, and the axis label says so.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .rundata import NetEvents, RunData  # noqa: E402

LOG_FLOOR = 1e-12  # log axes start here: below it a cost or beta is round-off of zero


def floored(Y: np.ndarray) -> np.ndarray:
    """`Y` as drawn on a log axis: every value below `LOG_FLOOR` (zero, round-off, a
    negative) at `LOG_FLOOR`; nan (no value) stays nan."""
    Y = np.asarray(Y, dtype=float)
    return np.where(np.isnan(Y), np.nan, np.maximum(Y, LOG_FLOOR))


def _vehicles(ax, t, Y, ylabel, log=False):
    """One line per vehicle (colour C<i>, the same in every figure); a vehicle with no
    value at all (vehicle 0's gap) gets none."""
    for i in range(Y.shape[1]):
        y = Y[:, i]
        if not np.isfinite(y).any():
            continue
        ax.plot(t, floored(y) if log else y, lw=1.2, color=f"C{i}", label=f"vehicle {i}")
    if log:
        ax.set_yscale("log")
        ax.axhline(LOG_FLOOR, color="0.5", lw=0.8, ls=":")
        if ylabel:
            ylabel = f"{ylabel} (floored at {LOG_FLOOR:.0e})"
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _panels(run: RunData):
    """(file stem, title, y label, time, values, log scale) of every figure of a run."""
    out = [
        ("cost", "Cost function psi_i", "psi_i", run.plan_t, run.psi, True),
        ("control", "Control action u_i", "u_i (m/s^2)", run.plan_t, run.u, False),
    ]
    if np.isfinite(run.beta).any():
        out.append(("disagreement", "Disagreement point beta_i", "beta_i", run.plan_t, run.beta, True))
    return out


@dataclass(frozen=True)
class GapMinimum:
    """The smallest distance to the vehicle ahead over a run (metrics' `min_gap_m`)."""

    t: float  # s
    vehicle: int  # the vehicle behind
    gap_m: float


def gap_minimum(run: RunData) -> GapMinimum | None:
    """Where and when the gap is smallest; None for a run of one vehicle."""
    finite = np.isfinite(run.gap)
    if not finite.any():
        return None
    k, i = np.unravel_index(np.argmin(np.where(finite, run.gap, np.inf)), run.gap.shape)
    return GapMinimum(t=float(run.t[k]), vehicle=int(i), gap_m=float(run.gap[k, i]))


def gaps_figure(run: RunData):
    """`gaps.png`: gap_i(t) = s_(i-1) - s_i + spacing for every vehicle behind the leader,
    the scenario's spacing dashed, the minimum marked; None for a run of one vehicle."""
    low = gap_minimum(run)
    if low is None:
        return None
    fig, ax = plt.subplots(figsize=(8, 3.6))
    _vehicles(ax, run.t, run.gap, "gap to the vehicle ahead (m)")
    ax.axhline(run.scenario.spacing_m, color="0.4", lw=0.9, ls="--", label=f"spacing {run.scenario.spacing_m:g} m")
    ax.plot([low.t], [low.gap_m], "v", color="k", ms=8,
            label=f"min {low.gap_m:.2f} m (vehicle {low.vehicle}, t = {low.t:.1f} s)")
    ax.set_xlabel("time (s)")
    ax.set_title(f"Gaps: {run.label}")
    ax.legend(ncol=4, fontsize=8)
    return fig


@dataclass(frozen=True)
class LinkSeries:
    """What the network did on one link (one sender to one receiver, one link class)."""

    sender: str
    receiver: str
    link: str
    t: np.ndarray  # (D,) when each delivered message reached the receiver (s)
    delay_ms: np.ndarray  # (D,) the delay it was given
    t_dropped: np.ndarray  # (L,) when each dropped message reached the receiver and was lost

    @property
    def delivered(self) -> int:
        return len(self.t)

    @property
    def dropped(self) -> int:
        return len(self.t_dropped)

    @property
    def label(self) -> str:
        return f"{self.sender} -> {self.receiver} ({self.link}): {self.delivered} delivered, {self.dropped} dropped"


def link_series(net: NetEvents) -> list[LinkSeries]:
    """One series per link with an event, in `NetEvents.links()` order."""
    out = []
    for sender, receiver, link in net.links():
        on = net.on(sender, receiver, link)
        ok, lost = on & ~net.dropped, on & net.dropped
        out.append(LinkSeries(sender, receiver, link, net.t[ok], net.delay_ms[ok], net.t[lost]))
    return out


def network_figure(run: RunData):
    """`network.png`: above, the delay of every delivered message over time, a line per
    link; below, a lane per link with an x at each drop. None on an ideal network."""
    series = link_series(run.net)
    if not series:
        return None
    n = len(series)
    fig, (top, lane) = plt.subplots(2, 1, figsize=(11, 5 + 0.12 * n), sharex=True,
                                    gridspec_kw={"height_ratios": [3, 1 + 0.08 * n]})
    colours = plt.cm.tab20(np.arange(n) % 20)
    for j, ls in enumerate(series):
        # thin lines, solid dots: with jitter a long run's lines cross at every message
        top.plot(ls.t, ls.delay_ms, lw=0.4, alpha=0.6, marker=".", ms=3, mew=0, color=colours[j], label=ls.label)
        lane.plot(ls.t_dropped, np.full(ls.dropped, j), "x", ms=4, color=colours[j])
    top.set_ylabel("delay (ms)")
    top.set_title(f"Network: {run.label}")
    top.grid(alpha=0.3)
    top.legend(loc="upper left", bbox_to_anchor=(1.01, 1), fontsize=7, frameon=False)
    lane.set_yticks(range(n), [f"{ls.sender} -> {ls.receiver}" for ls in series], fontsize=6)
    lane.set_ylim(n - 0.5, -0.5)
    lane.set_ylabel("drops")
    lane.grid(alpha=0.3, axis="x")
    lane.set_xlabel("time (s)")
    return fig


def run_figures(run: RunData) -> dict:
    """Every figure of one run by file stem (sync, gaps, cost, control, disagreement,
    network), those that have something to show."""
    figs = {}
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    _vehicles(a1, run.t, run.x[:, :, 0], "position deviation s_i (m)")
    _vehicles(a2, run.t, run.speed, "speed (m/s)")
    a2.set_xlabel("time (s)")
    a1.set_title(f"Output synchronization: {run.label}")
    a1.legend(ncol=4, fontsize=8)
    figs["sync"] = fig
    figs["gaps"] = gaps_figure(run)
    for stem, title, ylabel, t, Y, log in _panels(run):
        fig, ax = plt.subplots(figsize=(8, 3.6))
        _vehicles(ax, t, Y, ylabel, log)
        ax.set_xlabel("time (s)")
        ax.set_title(f"{title}: {run.label}")
        ax.legend(ncol=4, fontsize=8)
        figs[stem] = fig
    figs["network"] = network_figure(run)
    return {stem: fig for stem, fig in figs.items() if fig is not None}


def plot_run(run: RunData, out_dir: str | Path) -> list[Path]:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    return [_save(fig, out / f"{stem}.png") for stem, fig in run_figures(run).items()]


def _flat(value, prefix: str = "") -> dict:
    """A scenario's fields by dotted path (list items by index)."""
    if isinstance(value, dict):
        return {k: v for key, item in value.items() for k, v in _flat(item, f"{prefix}{key}.").items()}
    if isinstance(value, (list, tuple)):
        return {k: v for i, item in enumerate(value) for k, v in _flat(item, f"{prefix}{i}.").items()}
    return {prefix[:-1]: value}


def run_labels(runs: list[RunData]) -> list[str]:
    """What tells the runs apart: the fields whose values differ between their scenarios
    (`path=value`, one per line), or the log's name where none does."""
    flats = [_flat(r.scenario.model_dump(mode="json")) for r in runs]
    keys = sorted({k for f in flats for k in f})
    differ = [k for k in keys if len({json.dumps(f.get(k), sort_keys=True) for f in flats}) > 1]
    if not differ:
        return [Path(r.path).stem for r in runs]
    return ["\n".join(f"{k}={f.get(k)}" for k in differ) for f in flats]


def compare_figure(runs: list[RunData], labels: list[str] | None = None):
    """The runs side by side: a column per run, titled by `labels` (default: what differs
    between them, `run_labels`), a row per quantity, the y axis shared along each row (a
    cost at 1e-46 and one stuck at 1e-6 must not look alike)."""
    n = len(runs)
    labels = labels or run_labels(runs)
    rows = [
        ("position deviation s_i (m)", lambda r: (r.t, r.x[:, :, 0], False)),
        ("speed (m/s)", lambda r: (r.t, r.speed, False)),
        ("psi_i", lambda r: (r.plan_t, r.psi, True)),
        ("u_i (m/s^2)", lambda r: (r.plan_t, r.u, False)),
    ]
    fig, axes = plt.subplots(len(rows), n, figsize=(4.2 * n, 2.6 * len(rows)), sharex="col",
                             sharey="row", squeeze=False)
    for c, run in enumerate(runs):
        for r, (ylabel, get) in enumerate(rows):
            t, Y, log = get(run)
            _vehicles(axes[r, c], t, Y, ylabel if c == 0 else "", log)
        axes[0, c].set_title(labels[c], fontsize=9)
        axes[-1, c].set_xlabel("time (s)")
    axes[0, 0].legend(ncol=2, fontsize=7)
    names = sorted({r.scenario.name for r in runs})
    fig.suptitle(" | ".join(names))
    return fig


def plot_compare(runs: list[RunData], out_dir: str | Path, labels: list[str] | None = None) -> list[Path]:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    return [_save(compare_figure(runs, labels), out / "compare.png")]
