"""End-to-end runs of the command line, as a user runs it."""

import json
import os
import subprocess
import sys

import pytest
from pathlib import Path


ROOT = Path(__file__).resolve().parents[1]


def cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "coopcruise.tools.cli", *args], capture_output=True, text=True, cwd=cwd)


@pytest.mark.procs
def test_simulate_metrics_plot(tmp_path):
    log = tmp_path / "run.mcap"
    r = cli("simulate", "paper-emu-nonsymmetric", "--set", "duration_s=3", "--out", str(log), "--quiet")
    assert r.returncode == 0, r.stderr
    assert "paper-emu-nonsymmetric: bargaining, 4 vehicles, 30 steps (completed)" in r.stdout
    r = cli("metrics", str(log), "--json")
    m = json.loads(r.stdout)
    need = {"synchronized", "agreement_time_s", "sync_error_final", "sync_error_rms", "bargain_reached",
            "string_stability_gain", "min_gap_m", "speed_max", "deadline_misses", "solve_ms_p50",
            "solve_ms_p99", "fallback_steps", "disagreement_steps"}
    assert need <= set(m) and m["deadline_misses"] == 0 and m["duration_s"] == pytest.approx(3.0)
    r = cli("plot", str(log), "--out", str(tmp_path / "png"))
    assert r.returncode == 0, r.stderr
    for name in ("sync", "cost", "control", "disagreement"):
        assert (tmp_path / "png" / f"{name}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.procs
def test_default_log_path_and_compare(tmp_path):
    logs = []
    for kind in ("bargaining", "centralized", "decentralized"):
        r = cli("simulate", "paper-emu-symmetric", "--set", "duration_s=2", "--set", f"controller.kind={kind}", "--quiet",
                cwd=tmp_path)
        assert r.returncode == 0, r.stderr
        logs += sorted((tmp_path / "runs").glob(f"paper-emu-symmetric-{kind}-*.mcap"))
    assert len(logs) == 3
    r = cli("plot", *map(str, logs), "--compare", "--out", str(tmp_path / "cmp"))
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "cmp" / "compare.png").stat().st_size > 10_000
    r = cli("plot", *map(str, logs), "--out", str(tmp_path / "x"))
    assert r.returncode == 2 and "--compare" in r.stderr


@pytest.mark.procs
def test_bench_solver_on_real_instances():
    r = cli("bench", "solver", "--set", "duration_s=1.5", "--instances", "60", "--slsqp-instances", "10", "--json", "--quiet")
    assert r.returncode == 0, r.stderr
    b = json.loads(r.stdout)
    assert {"p50_ms", "p99_ms", "slsqp_p50_ms", "speedup", "max_objective_gap"} <= set(b)
    assert b["n_vehicles"] == 7 and b["Np"] == 20 and b["slsqp_instances"] == 10
    assert b["max_objective_gap"] <= 1e-6  # SLSQP never finds a better bargain


@pytest.mark.procs
def test_bench_simulate_splits_the_step():
    r = cli("bench", "simulate", "--set", "duration_s=2", "--set", "network.v2v.delay_ms=100",
            "--set", "network.v2v.jitter_ms=20", "--repeat", "2", "--json", "--quiet")
    assert r.returncode == 0, r.stderr
    b = json.loads(r.stdout)
    assert b["scenario"] == "paper-emu-nonsymmetric" and b["steps"] == 20 and b["repeat"] == 2
    assert b["deliveries_drawn"] == 20 * 6  # every v2v plan of the chain, one draw per reader
    parts = ("decide_ms", "record_ms", "network_ms", "other_ms")
    assert b["step_ms"] == pytest.approx(sum(b[k] for k in parts)) and 0 < b["solve_ms"] <= b["decide_ms"]
    assert cli("bench", "simulate", "--repeat", "0").returncode == 2


@pytest.mark.procs
def test_bench_emulate_splits_the_lockstep_window():
    """Every part of the split is an interval inside its window, so each part's median is
    at most the window's; every window of the run is stamped by every node."""
    r = cli("bench", "emulate", "--clock", "lockstep", "--set", "duration_s=3", "--json", "--quiet")
    assert r.returncode == 0, r.stderr
    w = json.loads(r.stdout)["window"]
    assert w["windows"] == 30  # 3 s at 0.1 s: windows 0..29 (the plant stamps the final publish too)
    parts = ("to_agents_ms", "step_ms", "to_plant_ms", "plant_ms")
    assert all(0 < w[p] <= w["window_ms"] for p in parts), w


@pytest.mark.procs
def test_node_roles_other_than_the_coordinator_take_no_scenario():
    r = cli("node", "agent", "paper-emu-nonsymmetric", "--run-id", "x", "--vehicle", "1")
    assert r.returncode == 2 and "runs the one the coordinator sends" in r.stderr and "Traceback" not in r.stderr
    r = cli("node", "agent", "--run-id", "x")
    assert r.returncode == 2 and "--vehicle is required" in r.stderr


@pytest.mark.procs
def test_a_coordinator_with_a_bad_scenario_fails_in_one_line():
    env = {**os.environ, "COOPCRUISE_SET": "vehicles.9.a1=1", "COOPCRUISE_RUN_ID": "badrun"}
    r = subprocess.run([sys.executable, "-m", "coopcruise.tools.cli", "node", "coordinator"], capture_output=True,
                       text=True, env=env, timeout=60)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.count("\n") == 1 and "vehicles.9" in r.stderr


@pytest.mark.procs
def test_the_compose_file_is_the_generated_one(tmp_path):
    """docker-compose.yml is `coopcruise compose paper-emu-nonsymmetric`; a 7-vehicle
    scenario gets 7 agent services."""
    r = cli("compose", "paper-emu-nonsymmetric")
    assert r.returncode == 0, r.stderr
    assert r.stdout == (ROOT / "docker-compose.yml").read_text()
    r = cli("compose", "paper-sim-nonsymmetric", "--set", "controller.kind=centralized")
    assert r.returncode == 0 and all(f"  agent-{i}:" in r.stdout for i in range(7)) and "  agent-7:" not in r.stdout
    assert "controller.kind=centralized" in r.stdout
    mine = tmp_path / "my.toml"
    mine.write_text((ROOT / "scenarios" / "presets" / "paper-emu-symmetric.toml").read_text())
    r = cli("compose", str(mine))  # the coordinator's container could not see it
    assert r.returncode == 2 and "must lie under scenarios/" in r.stderr


@pytest.mark.procs
def test_ctrl_c_during_simulate_names_the_partial_log(tmp_path):
    """A run interrupted without --out: its log went to a name the user never typed, so
    the interruption says where it is; what is there is a readable log of the steps done."""
    import signal
    import time

    from coopcruise.bus.wire.messages import PlantState
    from coopcruise.bus.log.recorder import read_log

    p = subprocess.Popen([sys.executable, "-m", "coopcruise.tools.cli", "simulate", "paper-sim-nonsymmetric",
                          "--set", "duration_s=600"], cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                         text=True, start_new_session=True)
    try:
        for line in p.stderr:  # the progress: the run is under way
            if line.startswith("step "):
                break
        time.sleep(0.3)
        os.killpg(p.pid, signal.SIGINT)
        err = p.communicate(timeout=60)[1]
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 130, err
    line = next(ln for ln in err.splitlines() if ln.startswith("coopcruise: interrupted"))
    logs = list((tmp_path / "runs").glob("paper-sim-nonsymmetric-bargaining-*.mcap"))
    assert len(logs) == 1 and line == f"coopcruise: interrupted; the log so far: {logs[0].relative_to(tmp_path)}"
    assert any(isinstance(m.msg, PlantState) for m in read_log(logs[0]))


def test_the_documentation_lists_every_environment_variable_as_the_settings_read_it():
    """The reference page's table is made from the settings at build time (docs/hooks.py)."""
    import importlib.util
    from pathlib import Path

    from coopcruise.settings import Settings

    root = Path(__file__).resolve().parents[1]
    spec = importlib.util.spec_from_file_location("docs_hooks", root / "docs" / "hooks.py")
    hooks = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(hooks)
    page = hooks.on_page_markdown((root / "docs" / "reference" / "environment.md").read_text(), None, None, None)
    for name, field in Settings.model_fields.items():
        assert f"| `COOPCRUISE_{name.upper()}` |" in page and field.description in page, name
    assert page.count("| `COOPCRUISE_") == len(Settings.model_fields)


@pytest.mark.procs
@pytest.mark.parametrize("name, value", [("COOPCRUISE_SEED", "three"), ("COOPCRUISE_CLOCK", "sundial"),
                                         ("COOPCRUISE_ZENOH_MODE", "router-ish")])
def test_a_variable_that_does_not_parse_is_one_line_naming_it_and_exit_2(name, value):
    import os

    r = subprocess.run([sys.executable, "-m", "coopcruise.tools.cli", "node", "coordinator", "--run-id", "x"],
                       capture_output=True, text=True, env={**os.environ, name: value}, timeout=60)
    assert r.returncode == 2, r.stderr
    assert r.stderr.count("\n") == 1 and r.stderr.startswith(f"coopcruise: {name}: {value!r}"), r.stderr
    assert "Traceback" not in r.stderr


def test_a_bad_variable_fails_only_where_it_is_read(monkeypatch):
    """The Zenoh endpoints are read even with a bad coordinator variable (the coordinator
    needs them to tell the waiting nodes that the run will not start), and the bad one
    fails where it is read."""
    from coopcruise.bus.zenoh.bus import endpoints_from_env
    from coopcruise.settings import SettingsError, settings

    monkeypatch.setenv("COOPCRUISE_CLOCK", "sundial")
    monkeypatch.setenv("COOPCRUISE_ZENOH_CONNECT", "tcp/a:1,tcp/b:2")
    assert endpoints_from_env().connect == ("tcp/a:1", "tcp/b:2")
    with pytest.raises(SettingsError, match="COOPCRUISE_CLOCK: 'sundial'"):
        settings("clock")
    with pytest.raises(SettingsError, match="COOPCRUISE_CLOCK"):
        settings()
    with pytest.raises(ValueError, match="no such setting"):
        settings("clocks")


@pytest.mark.procs
def test_a_command_whose_extra_is_not_installed_says_which_in_one_line(tmp_path):
    """A lean installation (the node image: no analysis extra) asked to plot: one line
    naming the extra, exit 2; the node commands need none of them."""
    from coopcruise.bus.log.recorder import McapRecorder
    from coopcruise.scenarios.load import load_scenario
    from coopcruise.tools.simulate import simulate

    log = tmp_path / "run.mcap"
    with McapRecorder.to_path(log) as rec:
        simulate(load_scenario("paper-emu-nonsymmetric", ["duration_s=1"]), rec.write)
    lean = ("import sys\nfor m in ('matplotlib', 'pyarrow', 'pandas', 'foxglove', 'dask', 'distributed'):\n"
            "    sys.modules[m] = None\nfrom coopcruise.tools.cli import main\nsys.exit(main(sys.argv[1:]))\n")
    r = subprocess.run([sys.executable, "-c", lean, "plot", str(log), "--out", str(tmp_path / "png")],
                       capture_output=True, text=True)
    assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr
    assert "plot: needs matplotlib" in r.stderr and "coopcruise[analysis]" in r.stderr
    r = subprocess.run([sys.executable, "-c", lean, "metrics", str(log), "--json"], capture_output=True, text=True)
    assert r.returncode == 0 and json.loads(r.stdout)["n_vehicles"] == 4  # numpy is all metrics needs
