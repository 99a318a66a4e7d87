"""`coopcruise plot`: the paper's figures as PNG, from logs alone.

One run: `sync.png` (position deviation and speed of every vehicle, the paper's output
synchronization), `cost.png` (psi_i), `control.png` (u_i), `disagreement.png` (beta_i, for
controllers that have one). `--compare` with several runs: the same quantities side by
side, one column per run (bargaining, centralized, decentralized as in the paper).
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .rundata import RunData  # noqa: E402


def _vehicles(ax, t, Y, ylabel, log=False):
    for i in range(Y.shape[1]):
        y = Y[:, i]
        if log:
            y = np.where(y > 0, y, np.nan)
        ax.plot(t, y, lw=1.2, label=f"vehicle {i}")
    if log:
        ax.set_yscale("log")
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


def plot_run(run: RunData, out_dir: str | Path) -> list[Path]:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    _vehicles(a1, run.t, run.x[:, :, 0], "position deviation s_i (m)")
    _vehicles(a2, run.t, run.speed, "speed (m/s)")
    a2.set_xlabel("time (s)")
    a1.set_title(f"Output synchronization: {run.label}")
    a1.legend(ncol=4, fontsize=8)
    written.append(_save(fig, out / "sync.png"))
    for stem, title, ylabel, t, Y, log in _panels(run):
        fig, ax = plt.subplots(figsize=(8, 3.6))
        _vehicles(ax, t, Y, ylabel, log)
        ax.set_xlabel("time (s)")
        ax.set_title(f"{title}: {run.label}")
        ax.legend(ncol=4, fontsize=8)
        written.append(_save(fig, out / f"{stem}.png"))
    return written


def plot_compare(runs: list[RunData], out_dir: str | Path) -> list[Path]:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    n = len(runs)
    rows = [
        ("position deviation s_i (m)", lambda r: (r.t, r.x[:, :, 0], False)),
        ("speed (m/s)", lambda r: (r.t, r.speed, False)),
        ("psi_i", lambda r: (r.plan_t, r.psi, True)),
        ("u_i (m/s^2)", lambda r: (r.plan_t, r.u, False)),
    ]
    fig, axes = plt.subplots(len(rows), n, figsize=(4.2 * n, 2.6 * len(rows)), sharex="col", squeeze=False)
    for c, run in enumerate(runs):
        for r, (ylabel, get) in enumerate(rows):
            t, Y, log = get(run)
            _vehicles(axes[r, c], t, Y, ylabel if c == 0 else "", log)
        axes[0, c].set_title(run.kind)
        axes[-1, c].set_xlabel("time (s)")
    axes[0, 0].legend(ncol=2, fontsize=7)
    fig.suptitle(runs[0].scenario.name)
    return [_save(fig, out / "compare.png")]
