"""Whole runs shared by several tests: each (scenario, overrides) is simulated once per
session into a real MCAP file and read back through the log reader."""

from __future__ import annotations

import atexit
import shutil
from functools import lru_cache

import numpy as np
from pathlib import Path
import tempfile

from coopcruise.bus.log.recorder import McapRecorder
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


def same_run_data(kept, read) -> None:
    """A run built without reading its log (`kept`: from the messages as written) is the
    run the log reads back: every array, event and figure alike."""
    import json

    for field in ("t", "x", "speed", "gap", "plan_t", "u", "psi", "beta", "solve_ms", "kkt_residual",
                  "tick_error_ms", "latency_ms"):
        np.testing.assert_array_equal(getattr(kept, field), getattr(read, field), err_msg=field)
    for field in ("step", "t", "topic", "sender", "seq", "receiver", "link", "delay_ms", "dropped", "late_ms"):
        np.testing.assert_array_equal(getattr(kept.net, field), getattr(read.net, field), err_msg=f"net.{field}")
    assert (kept.status == read.status).all() and (kept.certificate == read.certificate).all()
    assert kept.end == read.end and kept.meta == read.meta and kept.rejected == read.rejected
    assert kept.late == read.late and kept.path == read.path
    assert json.dumps(compute_metrics(kept), sort_keys=True) == json.dumps(compute_metrics(read), sort_keys=True)


EVERY_MODEL = [  # every network model and manoeuvre of scenarios.links / scenarios.leader at once (on leader-brake)
    "seed=4", "graph.topology=bd", "graph.edges=[]",
    "leader.kind=sine", "leader.profile=[]", "leader.amplitude_mps=1.5", "leader.frequency_hz=0.4",
    'network.v2v={"delay_ms": 60, "jitter_ms": 30, "burst": {"p_good_bad": 0.1, "p_bad_good": 0.4}, '
    '"duplicate": 0.2, "duplicate_delay_ms": 70, "reorder": 0.1, "reorder_delay_ms": 150}',
    'network.sensor={"trace": {"delays_ms": [10, 35, 80, 20], "order": "random"}}',
    'network.actuation={"delay_ms": 20, "jitter_ms": 10, "loss": 0.05}',
    'network.links=[{"sender": 2, "receiver": "plant", "delay_ms": 95, "distribution": "constant"}]',
    'network.blackouts=[{"start_s": 2.0, "end_s": 3.0, "vehicle": 1}]',
]
