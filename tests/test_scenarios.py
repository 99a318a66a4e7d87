"""Scenario files: presets, overrides, and one-line errors with exit status 2."""

import json
import subprocess
import sys

import pytest

from coopcruise.scenarios.load import ScenarioError, load_scenario, preset_names


PRESETS = ["paper-sim-symmetric", "paper-sim-nonsymmetric", "paper-emu-symmetric", "paper-emu-nonsymmetric", "nonbargaining"]


def test_all_presets_exist_and_load():
    assert set(PRESETS) <= set(preset_names())
    sizes = {p: load_scenario(p).n_vehicles for p in PRESETS}
    assert sizes == {"paper-sim-symmetric": 7, "paper-sim-nonsymmetric": 7, "paper-emu-symmetric": 4,
                     "paper-emu-nonsymmetric": 4, "nonbargaining": 4}


def test_presets_carry_the_papers_tables():
    ns = load_scenario("paper-sim-nonsymmetric")
    assert [(v.a1, v.a2, v.b1) for v in ns.vehicles][2] == (-0.5, 2.5, 0.75)
    assert ns.vehicles[3].x0 == (3.0, 2.3)
    emu = load_scenario("paper-emu-nonsymmetric")
    assert [v.x0 for v in emu.vehicles] == [(1.0, 2.0), (1.0, 4.0), (-1.0, 2.0), (1.0, 4.0)]
    sym = load_scenario("paper-sim-symmetric")
    assert all((v.a1, v.a2, v.b1) == (1.0, -1.0, -1.0) for v in sym.vehicles)


def test_overrides_reach_nested_fields_and_list_items():
    sc = load_scenario("paper-emu-nonsymmetric", ["vehicles.2.a1=-0.9", "vehicles.2.x0=[1,0.5]",
                                                  "controller.kind=centralized", "network.v2v.delay_ms=40"])
    assert sc.vehicles[2].a1 == -0.9 and sc.vehicles[2].x0 == (1.0, 0.5)
    assert sc.controller.kind == "centralized" and sc.network.v2v.delay_ms == 40


@pytest.mark.parametrize("override,field", [
    ("controller.Np=0", "controller"),
    ("dt=0", "dt"),
    ("dt=0.0333333333333", "dt: must be a whole number of nanoseconds"),
    ("vehicles.0.colour=1", "vehicles.0.colour"),
    ("vehicles.1.a1=fast", "vehicles.1.a1"),
    ("graph.edges=[[0,1],[1,9],[2,3]]", "graph.edges.1"),
    ("graph.edges=[[1,2],[2,3]]", "graph.edges"),
    ("controller.kind=magic", "controller.kind"),
    ("network.v2v.delay_ms=NaN", "network.v2v.delay_ms: Input should be a finite number"),
    ("vehicles.1.a1=-inf", "vehicles.1.a1: Input should be a finite number"),
])
def test_bad_values_name_the_field(override, field):
    with pytest.raises(ScenarioError) as e:
        load_scenario("paper-emu-nonsymmetric", [override])
    msg = str(e.value)
    assert msg.startswith("preset:paper-emu-nonsymmetric: ") and field in msg and "\n" not in msg


def test_leader_reaching_nobody_is_rejected(tmp_path):
    text = (
        'dt = 0.1\nduration_s = 1.0\n[graph]\nedges = [[1, 2]]\n'
        '[[vehicles]]\na1 = -1.0\na2 = -1.0\nb1 = 1.0\nx0 = [0.0, 0.0]\n' * 1
        + ''.join('[[vehicles]]\na1 = -1.0\na2 = -1.0\nb1 = 1.0\nx0 = [0.0, 0.0]\n' for _ in range(2))
    )
    f = tmp_path / "lonely.toml"
    f.write_text(text)
    with pytest.raises(ScenarioError, match=r"lonely.toml: graph.edges: the leader \(vehicle 0\) reaches nobody"):
        load_scenario(str(f))


def _cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "coopcruise.tools.cli", *args], capture_output=True, text=True, cwd=cwd)


@pytest.mark.procs
def test_cli_bad_scenario_is_one_line_exit_2(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text('dt = 0.1\nduration_s = 5\nwheels = 4\n[graph]\nedges=[[0,1]]\n'
                 '[[vehicles]]\na1=1.0\na2=1.0\nb1=1.0\nx0=[0,0]\n[[vehicles]]\na1=1.0\na2=1.0\nb1=1.0\nx0=[0,0]\n')
    r = _cli("simulate", str(f), "--quiet")
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "bad.toml" in lines[0] and "wheels" in lines[0] and "Traceback" not in r.stderr


@pytest.mark.procs
def test_cli_missing_file_and_bad_log_exit_2(tmp_path):
    r = _cli("simulate", str(tmp_path / "nope.toml"))
    assert r.returncode == 2 and "nope.toml" in r.stderr and "Traceback" not in r.stderr
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file")
    r = _cli("metrics", str(junk))
    assert r.returncode == 2 and "junk.mcap" in r.stderr and "Traceback" not in r.stderr


@pytest.mark.procs
def test_cli_scenario_prints_the_resolved_scenario():
    r = _cli("scenario", "nonbargaining", "--set", "seed=9")
    assert r.returncode == 0
    data = json.loads(r.stdout)
    assert data["seed"] == 9 and data["vehicles"][0]["uncertainty"]["kind"] == "sin"
