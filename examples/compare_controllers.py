"""The five controllers side by side: every preset given run under each built-in controller
(one sweep per preset, `cc.sweep`), and one Markdown table of what the comparison in the
docs reads: agreement time, final synchronization error, input energy, jerk, the peak
spacing error, the worst string gain, the smallest gap and the fallbacks.

    python examples/compare_controllers.py                       # the docs' table (all presets)
    python examples/compare_controllers.py leader-brake --set duration_s=20 --jobs 2
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import coopcruise as cc

KINDS = ["bargaining", "centralized-bargaining", "centralized", "decentralized", "linear-consensus"]
PRESETS = ["paper-sim-symmetric", "paper-sim-nonsymmetric", "paper-emu-symmetric", "paper-emu-nonsymmetric",
           "leader-brake", "plexe-sinusoidal", "plexe-brake"]
COLUMNS = ["agreement (s)", "final sync error", "input energy", "jerk RMS (m/s³)", "peak spacing error (m)",
           "string gain (peak)", "min gap (m)", "fallback steps"]


def _num(v, digits: int = 3) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "–"
    return f"{v:.{digits}g}"


def row(rec) -> list[str]:
    """One run's cells (a row of the sweep's table)."""
    peaks = json.loads(rec["spacing_error_peak_m"]) if isinstance(rec["spacing_error_peak_m"], str) else []
    peak = max((p for p in peaks[1:] if p is not None), default=None)  # the followers'
    gap = _num(rec["min_gap_m"]) + (" (collided)" if rec.get("collided") in (True, "True") else "")
    agree = rec["agreement_time_s"]
    agree = "never" if agree is None or (isinstance(agree, float) and math.isnan(agree)) else f"{agree:.1f}"
    return [agree, _num(rec["sync_error_final"], 2), f"{rec['input_energy']:.0f}",
            _num(rec["jerk_rms"]), _num(peak), _num(rec["string_gain_peak_max"]), gap, str(int(rec["fallback_steps"]))]


def compare(presets: list[str], overrides: list[str], jobs: int | None, out: Path | None) -> str:
    lines = ["| scenario | controller | " + " | ".join(COLUMNS) + " |", "| --- " * (len(COLUMNS) + 2) + "|"]
    for preset in presets:
        sc = cc.scenario(preset, overrides)
        table = cc.sweep(sc, {"controller.kind": KINDS}, jobs=jobs, out=None if out is None else out / preset)
        for _, rec in table.iterrows():
            lines.append(f"| {preset} | {rec['controller.kind']} | " + " | ".join(row(rec)) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("presets", nargs="*", default=PRESETS, help="the scenarios (default: the docs' seven)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="PATH=VALUE")
    ap.add_argument("--jobs", type=int, default=None)
    ap.add_argument("--out", type=Path, default=None, help="keep each preset's sweep in OUT/<preset>")
    args = ap.parse_args(argv)
    print(compare(args.presets, args.overrides, args.jobs, args.out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
