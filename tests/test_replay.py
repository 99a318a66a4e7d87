"""`coopcruise replay --check`: every recorded decision re-executed against the inputs
its plan message names, for logs of every engine; a tampered decision is found; another
controller on the same inputs is a counterfactual."""

import json
import os
import subprocess
import sys

import pytest

from coopcruise.bus.wire.messages import Plan
from coopcruise.bus.log.recorder import McapRecorder, read_log
from coopcruise.scenarios.load import load_scenario
from coopcruise.tools.emulate import emulate
from coopcruise.tools.simulate import simulate

pytestmark = pytest.mark.procs

NET = ["network.v2v.delay_ms=130", "network.v2v.jitter_ms=60", "network.v2v.loss=0.1",
       "network.sensor.delay_ms=40", "network.sensor.loss=0.2", "seed=5"]


def cli(*args):
    return subprocess.run([sys.executable, "-m", "coopcruise.tools.cli", *args], capture_output=True, text=True)


def _simulated(tmp_path, name, overrides):
    path = tmp_path / f"{name}.mcap"
    with McapRecorder.to_path(path) as rec:
        simulate(load_scenario("paper-emu-nonsymmetric", overrides), rec.write)
    return path


def _replay(path, *extra):
    r = cli("replay", str(path), "--check", "--json", *extra)
    return r, (json.loads(r.stdout) if r.stdout.strip() else None)


@pytest.mark.parametrize("kind", ["bargaining", "centralized-bargaining", "centralized", "decentralized"])
def test_a_simulated_run_replays_exactly(tmp_path, kind):
    log = _simulated(tmp_path, kind, ["duration_s=6", f"controller.kind={kind}", *NET])
    r, rep = _replay(log)
    assert r.returncode == 0, r.stderr
    plans = sum(isinstance(lm.msg, Plan) for lm in read_log(log))  # sensor loss: some steps have none
    assert rep["reproduced"] and rep["first_diff"] is None and rep["decisions"] == plans > 150
    assert rep["max_command_diff"] <= 1e-9 and rep["max_plan_diff"] <= 1e-9 and rep["max_beta_diff"] <= 1e-9


def test_one_vehicle_from_the_middle_of_a_run(tmp_path):
    """The memory a decision needs (beta, the cost scale, the previous plan) is in the
    previous plan message: a replay can start anywhere."""
    log = _simulated(tmp_path, "mid", ["duration_s=6", *NET])
    r, rep = _replay(log, "--vehicle", "2", "--from-step", "37")
    assert r.returncode == 0, r.stderr
    assert rep["reproduced"] and [v["vehicle"] for v in rep["vehicles"]] == [2]
    assert rep["vehicles"][0]["steps"] == sum(
        isinstance(lm.msg, Plan) and lm.msg.vehicle == 2 and lm.msg.header.step >= 37 for lm in read_log(log))


def test_a_tampered_decision_is_found(tmp_path):
    log = _simulated(tmp_path, "orig", ["duration_s=4"])
    bad = tmp_path / "tampered.mcap"
    with McapRecorder.to_path(bad) as rec:
        for lm in read_log(log):
            m = lm.msg
            if isinstance(m, Plan) and m.vehicle == 2 and m.header.step == 10:
                m = m.model_copy(update={"plan_u": [m.plan_u[0] + 1e-6, *m.plan_u[1:]]})
            rec.write(lm.topic, m, lm.log_time_ns / 1e9)
    r, rep = _replay(bad)
    assert r.returncode == 1
    assert rep["first_diff"] == {"step": 10, "vehicle": 2}
    assert 5e-7 < rep["max_command_diff"] < 2e-6


def test_another_controller_on_the_same_inputs(tmp_path):
    log = _simulated(tmp_path, "cf", ["duration_s=4"])
    r, rep = _replay(log, "--controller", "decentralized", "--out", str(tmp_path / "cmp"))
    assert r.returncode == 0, r.stderr
    assert rep["controller"] == "decentralized" and rep["recorded_controller"] == "bargaining"
    assert rep["max_command_diff"] > 1e-3 and rep["decisions"] == 160
    assert (tmp_path / "cmp" / "replay-decentralized.png").stat().st_size > 10_000
    text = cli("replay", str(log), "--check", "--controller", "decentralized", "--out", str(tmp_path / "cmp"))
    assert text.returncode == 0 and "vehicle 0:" in text.stdout and "beta" not in text.stdout  # decentralized has none
    same = cli("replay", str(log), "--check")
    assert "beta 0" in same.stdout  # bargaining against bargaining: its disagreement points compared


def test_a_bad_log_is_one_line_and_exit_2(tmp_path):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(os.urandom(4096))
    r = cli("replay", str(junk), "--check")
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "Traceback" not in r.stderr


@pytest.mark.slow
@pytest.mark.parametrize("clock", ["lockstep", "realtime"])
def test_an_emulated_run_replays_exactly(tmp_path, clock):
    """A real-time run is not deterministic; each of its decisions, given its recorded
    inputs, is."""
    sc = load_scenario("paper-emu-nonsymmetric", ["duration_s=6", *NET])
    out = tmp_path / f"{clock}.mcap"
    assert emulate(sc, clock=clock, out=out, timeout=30).reason == "completed"
    r, rep = _replay(out)
    assert r.returncode == 0, r.stderr
    assert rep["reproduced"] and rep["decisions"] > 150  # sensor loss: some steps have no decision
