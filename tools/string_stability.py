"""`coopcruise string-stability`: the leader's sine manoeuvre at each frequency of a range,
run as a sweep (the local pool or Dask), every vehicle's response fitted at the excitation
frequency (`tools.freqresp`), and `|Gamma_i(jw)|` vehicle to vehicle for the spacing error
and the acceleration written out with a figure, the peaks and the verdict.

The folder (DIR) holds `runs/` (the sweep: its logs, metrics.csv and report), `gains.csv`
(one row per frequency, signal and vehicle pair: the gain and its phase), `peaks.csv` (per
signal and pair: the peak over the band and where), `magnitude.png` (one panel per vehicle
pair) and `report.md`. Every run lasts `transient_s` plus `cycles` periods of the lowest
frequency; the fit takes the last whole periods after the transient.
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .freqresp import SIGNALS, Response, response
from .sweep import SweepError, command_line, plan_sweep, run_sweep
from .sweep.grid import format_value, parse_axis
from .sweep.journal import _write_atomic, read_journal
from .sweep.report import counted


@dataclass(frozen=True)
class StabilityResult:
    out: Path
    responses: list[Response]
    failed: list[str]  # the frequencies whose run did not complete, with why
    peaks: list[dict]  # per signal and pair: peak gain, at which frequency
    stable: bool | None  # every peak <= 1 (None: a run failed, or no pair)
    report: Path


def frequencies(text: str) -> list[float]:
    """`START:STOP:STEP` (the stop included when on the grid) or `f1,f2,...` (Hz), every one
    positive."""
    values = parse_axis(f"leader.frequency_hz={text}").values
    if not values or any(not isinstance(v, (int, float)) or isinstance(v, bool) or v <= 0 for v in values):
        raise SweepError(f"--freqs {text}: positive frequencies (Hz), START:STOP:STEP or f1,f2,...")
    return sorted(float(v) for v in values)


def stability_sets(freqs: list[float], amplitude: float, dt: float, transient_s: float, cycles: float,
                   ramp_cycles: float, sets: list[str]) -> list[str]:
    """The sweep's --set list: the user's, then the sine manoeuvre and the run's length."""
    if amplitude <= 0 or transient_s < 0 or cycles < 1 or ramp_cycles < 0:
        raise SweepError("--amplitude must be positive, --transient non-negative, --cycles at least 1")
    duration = math.ceil((transient_s + cycles / freqs[0]) / dt - 1e-9) * dt
    return [*sets, "leader.kind=sine", "leader.profile=[]", f"leader.amplitude_mps={amplitude:g}",
            f"leader.ramp_cycles={ramp_cycles:g}", f"duration_s={round(duration, 9):g}",
            "leader.frequency_hz=" + ",".join(format_value(f) for f in freqs)]


def run_string_stability(ref: str, freqs_text: str, out: str | Path, *, amplitude: float = 1.0,
                         sets: list[str] = (), engine: str = "simulate", clock: str | None = None,
                         jobs: int | None = None, scheduler: str | None = None, transient_s: float = 20.0,
                         cycles: float = 4.0, ramp_cycles: float = 0.0, timeout: float | None = None,
                         quiet: bool = False) -> StabilityResult:
    from ..scenarios.load import load_scenario
    from .runlog import load_run

    out = Path(out)
    freqs = frequencies(freqs_text)
    base = load_scenario(ref, list(sets))
    plan = plan_sweep(ref, stability_sets(freqs, amplitude, base.dt, transient_s, cycles, ramp_cycles, list(sets)),
                      engine=engine, clock=clock)
    res = run_sweep(plan, out / "runs", jobs=jobs, scheduler=scheduler, timeout=timeout, quiet=quiet)
    records = read_journal(out / "runs")
    axis = [a.path for a in plan.grid.axes].index("leader.frequency_hz")
    responses, failed = [], []
    for run in plan.runs:
        f = float(run.values[axis])
        rec = records.get(run.key)
        if rec is None or rec.status != "ok":
            failed.append(f"{f:g} Hz: {(rec.reason if rec else '') or 'did not run'}")
            continue
        rd = load_run(out / "runs" / rec.log, warn=lambda line: None)
        responses.append(response(rd.t, rd.x, f, transient_s))
    responses.sort(key=lambda r: r.freq_hz)
    peaks = peak_table(responses)
    stable = None if failed or not peaks else all(p["peak"] is not None and p["peak"] <= 1 for p in peaks)
    _write_atomic(out / "gains.csv", gains_csv(responses))
    _write_atomic(out / "peaks.csv", _csv(["signal", "pair", "peak", "at_hz"], peaks))
    figure = magnitude_figure(responses, out / "magnitude.png", f"{base.name} / {base.controller.kind}")
    command = stability_command(ref, freqs_text, out, amplitude, list(sets), engine, plan.clock, transient_s,
                                cycles, ramp_cycles)
    report = out / "report.md"
    _write_atomic(report, report_text(base, command, responses, failed, peaks, stable, figure, res.wall_s,
                                      command_line(plan, out / "runs")))
    return StabilityResult(out, responses, failed, peaks, stable, report)


def pair_name(i: int) -> str:
    return f"{i - 1}->{i}"


def peak_table(responses: list[Response]) -> list[dict]:
    """Per signal and vehicle pair, the largest gain over the frequencies and where."""
    rows = []
    for signal in SIGNALS:
        best: dict[int, tuple[float, float]] = {}
        for r in responses:
            for i, g in r.gains(signal):
                if g is not None and (i not in best or g > best[i][0]):
                    best[i] = (g, r.freq_hz)
        rows += [{"signal": signal, "pair": pair_name(i), "peak": g, "at_hz": f} for i, (g, f) in sorted(best.items())]
    return rows


def gains_csv(responses: list[Response]) -> str:
    rows = []
    for r in responses:
        for signal in SIGNALS:
            amp = r.amplitudes[signal]
            for i, g in r.gains(signal):
                phase = None if g is None else math.degrees(np.angle(amp[i] / amp[i - 1]))
                rows.append({"freq_hz": r.freq_hz, "signal": signal, "pair": pair_name(i), "gain": g,
                             "phase_deg": phase, "fit_r2": r.pair_fit(signal, i)})
    return _csv(["freq_hz", "signal", "pair", "gain", "phase_deg", "fit_r2"], rows)


NOT_A_SINE = 0.95  # a fit's R^2 below this: the response is not a sine (report.md says where)


def poor_fits(responses: list[Response]) -> list[str]:
    """Where a pair's response is not a sine of the leader's frequency."""
    out = []
    for r in responses:
        for signal in SIGNALS:
            for i, _ in r.gains(signal):
                f = r.pair_fit(signal, i)
                if f is not None and f < NOT_A_SINE:
                    out.append(f"{r.freq_hz:g} Hz, {signal} {pair_name(i)} (R² {f:.2f})")
    return out


def _csv(columns: list[str], rows: list[dict]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=columns, lineterminator="\n")
    w.writeheader()
    for row in rows:
        w.writerow({k: "" if row[k] is None else f"{row[k]:.6g}" if isinstance(row[k], float) else row[k]
                    for k in columns})
    return buf.getvalue()


def magnitude_figure(responses: list[Response], path: Path, title: str) -> Path | None:
    """`|Gamma_i(jw)|` over frequency, one panel per vehicle pair, both signals in each, the
    line of gain 1 drawn."""
    if not responses:
        return None
    from .sweep.figures import _pyplot

    plt, _ = _pyplot()
    n = len(responses[0].amplitudes["acceleration"])
    pairs = list(range(1, n))
    cols = min(3, len(pairs))
    rows = math.ceil(len(pairs) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.0 * rows), squeeze=False, sharex=True)
    freqs = [r.freq_hz for r in responses]
    for k, i in enumerate(pairs):
        ax = axes[k // cols][k % cols]
        for signal, style, color in (("spacing", "o-", "tab:blue"), ("acceleration", "s--", "tab:orange")):
            g = [dict(r.gains(signal)).get(i) for r in responses]
            if any(v is not None for v in g):
                ax.plot(freqs, [np.nan if v is None else v for v in g], style, ms=3, color=color, label=signal)
        ax.axhline(1.0, color="grey", lw=0.8)
        ax.set_title(f"vehicle {i - 1} -> {i}", fontsize=9)
        ax.set_ylabel("|Γ|")
        ax.grid(alpha=0.3)
        if k == len(pairs) - 1:
            ax.legend(fontsize=8, loc="best", framealpha=0.8)
    for k in range(len(pairs), rows * cols):
        axes[k // cols][k % cols].set_visible(False)
    for ax in axes[-1]:
        ax.set_xlabel("frequency (Hz)")
    fig.suptitle(f"string stability over frequency: {title}", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def stability_command(ref, freqs_text, out, amplitude, sets, engine, clock, transient_s, cycles, ramp_cycles) -> str:
    import shlex

    argv = ["coopcruise", "string-stability", ref, "--freqs", freqs_text, "--amplitude", f"{amplitude:g}"]
    for s in sets:
        argv += ["--set", s]
    if engine != "simulate":
        argv += ["--engine", engine, "--clock", clock]
    argv += ["--transient", f"{transient_s:g}", "--cycles", f"{cycles:g}"]
    if ramp_cycles:
        argv += ["--ramp-cycles", f"{ramp_cycles:g}"]
    return shlex.join([*argv, "--out", str(out)])


def verdict_text(stable: bool | None, peaks: list[dict]) -> str:
    if stable is None:
        return "no verdict (a run did not complete, or the platoon has no vehicle pair)"
    worst = max(peaks, key=lambda p: p["peak"])
    if stable:
        return f"string stable over the band: every peak is at most 1 (the largest {worst['peak']:.4g})"
    return (f"not string stable: the {worst['signal']} gain of {worst['pair']} peaks at {worst['peak']:.4g} "
            f"at {worst['at_hz']:g} Hz")


def report_text(base, command, responses, failed, peaks, stable, figure, wall_s, sweep_command) -> str:
    lines = [f"# String stability of {base.name} ({base.controller.kind})", "",
             "Reproduce it:", "", "```sh", command, "```", "",
             f"* {counted(len(responses), 'frequency', 'frequencies')} fitted"
             + (f", {counted(len(failed), 'run')} failed: " + "; ".join(failed) if failed else ""),
             f"* {base.n_vehicles} vehicles; the sweep's own report: `runs/report.md` (`{sweep_command}`)",
             f"* wall time of the runs: {wall_s:.1f} s", "",
             f"**Verdict:** {verdict_text(stable, peaks)}.", "",
             "Gain `|Γ_i(jω)|` of vehicle i's signal over vehicle i-1's at the leader's frequency: the spacing "
             "error from the second follower on, the acceleration from the first. String stable: every peak "
             "at most 1.", "", "| signal | pair | peak gain | at (Hz) |", "| --- | --- | --- | --- |"]
    lines += [f"| {p['signal']} | {p['pair']} | {p['peak']:.4g} | {p['at_hz']:g} |" for p in peaks]
    if figure is not None:
        lines += ["", f"![magnitude]({figure.name})"]
    poor = poor_fits(responses)
    if poor:
        lines += ["", f"**Not a sine** (the fit explains less than {NOT_A_SINE:.0%} of the signal): the response is "
                  "nonlinear there (a controller that switches between solutions, a bound that binds), and its gain "
                  f"is the first harmonic's: {'; '.join(poor[:40])}" + (f"; and {len(poor) - 40} more" if len(poor) > 40
                                                                         else "") + "."]
    if responses:
        cols = [(sig, i) for sig in SIGNALS for i, _ in responses[0].gains(sig)]
        lines += ["", "## Gains per frequency", "", "| Hz | " + " | ".join(f"{sig} {pair_name(i)}" for sig, i in cols)
                  + " |", "| --- " * (len(cols) + 1) + "|"]
        for r in responses:
            g = {sig: dict(r.gains(sig)) for sig in SIGNALS}
            lines.append(f"| {r.freq_hz:g} | " + " | ".join(
                "" if g[sig].get(i) is None else f"{g[sig][i]:.4g}" for sig, i in cols) + " |")
    return "\n".join(lines) + "\n"
