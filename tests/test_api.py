"""The Python API (`import coopcruise as cc`): a run's DataFrames against its log read with
the mcap library alone, a Run from simulate against load of its log, lockstep against
simulate, a sweep's rows against the runs made one by one."""

import gc
import json
import subprocess
import sys
import textwrap

import numpy as np
import pandas as pd
import pytest
from mcap.reader import make_reader

import coopcruise as cc


SHORT = {"duration_s": 6.0}


def _raw(path, suffix):
    """Every message on topics ending in `suffix`, decoded from the file with json alone."""
    with open(path, "rb") as f:
        return [json.loads(m.data) for _, ch, m in make_reader(f).iter_messages() if ch.topic.endswith(suffix)]


def test_a_simulated_run_reads_as_its_log_says(tmp_path):
    out = tmp_path / "run.mcap"
    run = cc.simulate(cc.scenario("paper-emu-nonsymmetric", {**SHORT, "network.v2v.delay_ms": 120}, seed=3), out=out)
    assert out.is_file() and run.path == out
    raw = _raw(out, "/state")
    states = run.states
    assert len(states) == len(raw) > 0
    got = states.sort_values(["step", "vehicle"]).reset_index(drop=True)
    want = pd.DataFrame({"step": [m["header"]["step"] for m in raw], "vehicle": [m["vehicle"] for m in raw],
                         "s": [m["x"][0] for m in raw], "speed": [m["speed"] for m in raw]}
                        ).sort_values(["step", "vehicle"]).reset_index(drop=True)
    pd.testing.assert_frame_equal(got[["step", "vehicle", "s", "speed"]], want, check_dtype=False)
    commands = _raw(out, "/command")
    assert sorted(run.commands["u"]) == sorted(m["u"] for m in commands)
    assert set(run.plans["controller"]) == {"bargaining"}
    assert run.scenario.network.v2v.delay_ms == 120.0 and run.scenario.seed == 3
    assert len(run.network) == len(_raw(out, "/events")) > 0
    assert run.engine == "simulate" and run.clock == "virtual"


def test_a_run_from_simulate_equals_the_load_of_its_log(tmp_path):
    run = cc.simulate(cc.scenario("paper-sim-symmetric", SHORT), out=tmp_path / "a.mcap")
    again = cc.load(tmp_path / "a.mcap")
    assert again == run and again.metrics == run.metrics
    other = cc.simulate(cc.scenario("paper-sim-symmetric", {**SHORT, "seed": 7, "network.v2v.loss": 0.2}))
    assert other != run


@pytest.mark.procs
def test_metrics_are_typed_and_say_what_the_command_says(tmp_path):
    out = tmp_path / "run.mcap"
    run = cc.simulate(cc.scenario("paper-emu-nonsymmetric", SHORT), out=out)
    cli = subprocess.run([sys.executable, "-m", "coopcruise.tools.console", "metrics", str(out), "--json"],
                         capture_output=True, text=True, check=True)
    said = json.loads(cli.stdout)
    m = run.metrics
    assert set(said) == set(type(m).model_fields)
    for key, value in said.items():
        mine = getattr(m, key)
        assert mine == value or (isinstance(value, float) and np.isclose(mine, value, rtol=1e-12)), key
    assert isinstance(m.n_vehicles, int) and m.n_vehicles == 4
    with pytest.raises(Exception):
        m.n_vehicles = 5  # frozen


def test_the_figures_come_as_matplotlib_figures_by_name():
    from matplotlib.figure import Figure

    run = cc.simulate(cc.scenario("paper-emu-nonsymmetric", {**SHORT, "network.v2v.delay_ms": 50}))
    assert isinstance(run.plot("sync"), Figure)
    names = set(run.plot())
    assert {"sync", "gaps", "network"} <= names
    with pytest.raises(ValueError, match="'nope'.*sync"):
        run.plot("nope")


def test_replay_check_reproduces_every_decision_and_a_counterfactual_does_not():
    run = cc.simulate(cc.scenario("paper-emu-nonsymmetric", SHORT))
    rep = run.replay_check()
    assert rep.reproduced and rep.summary()["decisions"] == len(run.plans)
    other = run.replay_check(controller="decentralized")
    assert not other.reproduced and other.controller == "decentralized"


def test_a_log_in_a_temporary_folder_goes_with_its_run_unless_saved(tmp_path):
    run = cc.simulate(cc.scenario("paper-sim-symmetric", SHORT))
    folder = run.path.parent
    assert run.path.is_file()
    del run
    gc.collect()
    assert not folder.exists()
    run = cc.simulate(cc.scenario("paper-sim-symmetric", SHORT))
    first = run.path.parent
    kept = run.save(tmp_path / "kept" / "x.mcap")
    del run
    gc.collect()
    assert not first.exists() and kept.is_file()
    assert len(cc.load(kept).states) > 0


def test_bad_input_is_one_line_naming_the_field(tmp_path):
    with pytest.raises(cc.ScenarioError, match=r"^preset:paper-emu-nonsymmetric: network\.v2v\.delay_ms: .*number") as exn:
        cc.scenario("paper-emu-nonsymmetric", {"network.v2v.delay_ms": "fast"})
    assert "\n" not in str(exn.value)
    with pytest.raises(cc.ScenarioError, match="no such scenario file or preset"):
        cc.scenario("no-such-preset")
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not a log")
    from coopcruise.tools.runlog import LogError

    with pytest.raises(LogError, match="not an MCAP file"):
        cc.load(bad)
    with pytest.raises(ValueError, match="table 'x'"):
        cc.simulate(cc.scenario("paper-sim-symmetric", SHORT)).table("x")
    assert "paper-emu-nonsymmetric" in cc.presets()


@pytest.mark.procs
def test_a_script_beside_a_folder_named_coopcruise_imports_the_package(tmp_path):
    """A clone is a folder named coopcruise; a script beside it must still get the
    installed package, not the folder as a namespace package."""
    (tmp_path / "coopcruise").mkdir()
    (tmp_path / "script.py").write_text("import coopcruise as cc\nprint(cc.__version__, cc.scenario().name)\n")
    got = subprocess.run([sys.executable, "script.py"], cwd=tmp_path, capture_output=True, text=True)
    assert got.returncode == 0, got.stderr[-800:]
    assert got.stdout.split() == [cc.__version__, "paper-emu-nonsymmetric"]


@pytest.mark.procs
def test_importing_coopcruise_costs_a_node_none_of_the_analysis():
    code = textwrap.dedent("""
        import sys
        import coopcruise
        print(sorted(m for m in ("pandas", "matplotlib", "mcap", "zenoh") if m in sys.modules))
    """)
    got = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert got.stdout.strip() == "[]"


@pytest.mark.procs
@pytest.mark.slow
def test_lockstep_emulate_equals_simulate_through_the_api(tmp_path):
    sc = cc.scenario("paper-emu-nonsymmetric", {**SHORT, "network.v2v.jitter_ms": 30})
    sim = cc.simulate(sc)
    emu = cc.emulate(sc, clock="lockstep", out=tmp_path / "emu.mcap")
    assert emu.clock == "lockstep" and emu.engine == "emulate"
    cols = ["step", "vehicle", "s", "v", "speed", "u_applied"]
    key = ["step", "vehicle"]
    pd.testing.assert_frame_equal(emu.states[cols].sort_values(key).reset_index(drop=True),
                                  sim.states[cols].sort_values(key).reset_index(drop=True))
    assert emu.metrics.sync_error_final == sim.metrics.sync_error_final


@pytest.mark.procs
@pytest.mark.slow
def test_a_sweep_is_the_runs_made_one_by_one(tmp_path):
    sc = cc.scenario("paper-sim-symmetric", SHORT)
    table = cc.sweep(sc, {"network.v2v.delay_ms": [0, 150]}, seeds=2, jobs=2, out=tmp_path / "sw", progress=False)
    assert len(table) == 4 and set(table["status"]) == {"ok"}
    assert (tmp_path / "sw" / "report.md").is_file() and table.attrs["folder"] == str(tmp_path / "sw")
    for _, row in table.iterrows():
        one = cc.simulate(cc.scenario("paper-sim-symmetric", {**SHORT, "network.v2v.delay_ms": row["network.v2v.delay_ms"]},
                                      seed=int(row["seed"])))
        assert row["sync_error_final"] == pytest.approx(one.metrics.sync_error_final, rel=1e-12)
        assert row["n_vehicles"] == one.metrics.n_vehicles
    with pytest.raises(ValueError, match="a list of values"):
        cc.sweep(sc, {"network.v2v.delay_ms": 5})
