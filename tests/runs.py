"""Whole runs shared by several tests: each (scenario, overrides) is simulated once per
session into a real MCAP file and read back through the log reader."""

from __future__ import annotations

import atexit
import shutil
from functools import lru_cache

import numpy as np
from pathlib import Path
import tempfile

from coopcruise.bus.recorder import McapRecorder
from coopcruise.scenarios.load import load_scenario
from coopcruise.tools.metrics import compute_metrics
from coopcruise.tools.runlog import load_run
from coopcruise.tools.simulate import simulate

_DIR = Path(tempfile.mkdtemp(prefix="coopcruise-test-runs-"))
atexit.register(shutil.rmtree, _DIR, ignore_errors=True)  # the session's runs leave nothing behind


@lru_cache(maxsize=None)
def run_log(preset: str, *overrides: str) -> Path:
    sc = load_scenario(preset, list(overrides))
    path = _DIR / f"{preset}-{abs(hash(overrides))}.mcap"
    with McapRecorder.to_path(path) as rec:
        simulate(sc, rec.write)
    return path


@lru_cache(maxsize=None)
def run_metrics(preset: str, *overrides: str) -> dict:
    return compute_metrics(load_run(run_log(preset, *overrides)))


def same_run(sim_path, emu_path) -> None:
    """Two logs of one scenario and seed hold the same trajectories (to 1e-9), inputs,
    statuses and deadline misses."""
    a, b = load_run(sim_path), load_run(emu_path)
    assert a.x.shape == b.x.shape
    assert np.nanmax(np.abs(a.x - b.x)) <= 1e-9
    assert np.array_equal(np.nan_to_num(a.u), np.nan_to_num(b.u)) and (a.status == b.status).all()
    assert a.late == b.late
