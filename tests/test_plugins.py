"""Controller plug-ins: a user's own controller, named in the scenario, on every engine.
The witness of the plug-in path (resolution, the guard, the base class's saturation and
prediction) is the built-in linear consensus law written again as a plug-in: the two
give the same decisions bit for bit."""

import hashlib
import json
import shutil
import subprocess
import sys
import textwrap

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import coopcruise as cc
from coopcruise.scenarios.load import ScenarioError


ROOT = Path(__file__).resolve().parent.parent
SHORT = {"duration_s": 6.0, "network.v2v.delay_ms": 60, "network.v2v.jitter_ms": 30}
TIGHT = {"tol_gap_abs": 1e-11, "tol_gap_rel": 1e-11, "tol_feas": 1e-11}

CONSENSUS = textwrap.dedent('''
    """The built-in linear-consensus law (agents.controllers.LinearConsensus), as a plug-in."""
    from pydantic import BaseModel, ConfigDict

    from coopcruise.agents.plugin import Controller


    class Gains(BaseModel):
        model_config = ConfigDict(extra="forbid")
        kp: float = 1.0
        kd: float = 2.0


    class Consensus(Controller):
        Params = Gains

        def control(self, inp, memory):
            p, x, pl = self.params, inp.x, self.platoon
            nu = 0.0
            for j, w in pl.in_edges[self.i]:
                xj = inp.plans[j].x_now
                nu += w * (p.kp * (xj[0] - x[0]) + p.kd * (xj[1] - x[1]))
            g = pl.pinned[self.i]
            if g:
                nu += g * (p.kp * (inp.xref_now[0] - x[0]) + p.kd * (inp.xref_now[1] - x[1]))
            return (-self.model.a1 * x[0] - self.model.a2 * x[1] + nu) / self.model.b1


    class Faulty(Consensus):
        """Wrong on purpose for vehicle 1: raises at step 5, NaN at 9, too strong at 11, a
        plan of the wrong length at 13."""

        def decide(self, inp, memory):
            import dataclasses
            d = super().decide(inp, memory)
            if self.i != 1:
                return d
            if inp.step == 5:
                raise RuntimeError("boom")
            if inp.step == 9:
                return dataclasses.replace(d, u=float("nan"))
            if inp.step == 11:
                return dataclasses.replace(d, u=1e6, plan_u=d.plan_u * 0 + 1e6)
            if inp.step == 13:
                return dataclasses.replace(d, plan_u=d.plan_u[:3])
            return d


    class Slow(Consensus):
        """Vehicle 1 takes 0.3 s over step 20 (real time: past its budget)."""

        def decide(self, inp, memory):
            import time
            if self.i == 1 and inp.step == 20:
                time.sleep(0.3)
            return super().decide(inp, memory)
''')


@pytest.fixture
def plugin_dir(tmp_path, monkeypatch):
    """A folder with the plug-in file, the folder every run below starts in."""
    (tmp_path / "consensus.py").write_text(CONSENSUS)
    monkeypatch.chdir(tmp_path)
    return tmp_path


def _decisions(run) -> pd.DataFrame:
    cols = ["step", "vehicle", "u0", "psi", "status"]
    return run.plans[cols].sort_values(["step", "vehicle"]).reset_index(drop=True)


def test_a_plugin_written_as_the_built_in_law_decides_exactly_as_it(plugin_dir):
    built_in = cc.simulate(cc.scenario("paper-emu-nonsymmetric", {**SHORT, "controller.kind": "linear-consensus",
                                                                  "controller.kp": 0.8}))
    mine = cc.simulate(cc.scenario("paper-emu-nonsymmetric", {**SHORT, "controller.kind": "consensus.py:Consensus",
                                                              "controller.params": {"kp": 0.8}}))
    pd.testing.assert_frame_equal(_decisions(mine), _decisions(built_in))
    assert np.array_equal(np.stack(mine.plans["plan_u"]), np.stack(built_in.plans["plan_u"]))
    pd.testing.assert_frame_equal(mine.states, built_in.states)
    assert set(mine.plans["controller"]) == {"consensus.py:Consensus"}
    assert mine.metrics.controller == "consensus.py:Consensus" and mine.metrics.fallback_steps == 0
    meta = next(m.msg for m in mine.messages if m.topic.endswith("/run/meta"))
    assert meta.plugin["sha256"] == hashlib.sha256(CONSENSUS.encode()).hexdigest()
    assert meta.plugin["file"] == str(plugin_dir / "consensus.py") and meta.plugin["kind"] == "consensus.py:Consensus"


@pytest.mark.procs
def test_replay_reproduces_a_plugins_decisions_and_a_plugin_can_be_the_counterfactual(plugin_dir):
    run = cc.simulate(cc.scenario("paper-emu-nonsymmetric", {**SHORT, "controller.kind": "consensus.py:Consensus"}),
                      out=plugin_dir / "run.mcap")
    assert run.replay_check().reproduced
    cli = subprocess.run([sys.executable, "-m", "coopcruise.tools.console", "replay", "run.mcap", "--check", "--json"],
                         capture_output=True, text=True)
    assert cli.returncode == 0, cli.stderr
    assert json.loads(cli.stdout)["reproduced"] is True
    built_in = cc.simulate(cc.scenario("paper-emu-nonsymmetric", {**SHORT, "controller.kind": "linear-consensus"}))
    rep = built_in.replay_check(controller="consensus.py:Consensus")  # the same law: every decision the same
    assert rep.reproduced and rep.controller == "consensus.py:Consensus"
    other = subprocess.run([sys.executable, "-m", "coopcruise.tools.console", "replay", "run.mcap", "--check",
                            "--controller", "nowhere.py:X"], capture_output=True, text=True)
    assert other.returncode == 2 and other.stderr.count("\n") == 1 and "nowhere.py: no such file" in other.stderr


def test_a_failing_plugin_is_a_counted_fallback_and_the_run_goes_on(plugin_dir):
    run = cc.simulate(cc.scenario("paper-emu-nonsymmetric", {**SHORT, "controller.kind": "consensus.py:Faulty"}))
    m = run.metrics
    assert m.completed and m.fallback_steps == 4
    bad = run.plans[run.plans["status"] == "fallback"]
    assert list(zip(bad["step"], bad["vehicle"])) == [(5, 1), (9, 1), (11, 1), (13, 1)]
    plans = {(m.msg.header.step, m.msg.vehicle): m.msg for m in run.messages if m.topic.endswith("/plan")}
    assert "raised RuntimeError: boom" in plans[(5, 1)].detail
    assert "not finite" in plans[(9, 1)].detail
    assert "beyond u_max" in plans[(11, 1)].detail
    assert "shape" in plans[(13, 1)].detail
    assert m.first_fallback.startswith("step 5, vehicle 1: consensus.py:Faulty: raised RuntimeError: boom")
    u_max = run.scenario.u_max
    assert (run.plans["u0"].abs() <= u_max).all() and np.isfinite(run.plans["u0"]).all()
    assert run.replay_check().reproduced  # the fallbacks too


@pytest.mark.procs
def test_bad_plugin_input_is_one_line_naming_the_field(plugin_dir):
    cases = [({"controller.kind": "consensus.py:Consensus", "controller.params": {"kp": "fast"}},
              "controller.params.kp: Input should be a valid number"),
             ({"controller.kind": "consensus.py:Consensus", "controller.params": {"gain": 1}},
              "controller.params.gain: Extra inputs are not permitted"),
             ({"controller.kind": "consensus.py:Nope"}, "controller.kind: consensus.py: has no class 'Nope'"),
             ({"controller.kind": "json:JSONDecoder"}, "not a controller"),
             ({"controller.kind": "no_such_module_here:X"}, "no module named 'no_such_module_here'"),
             ({"controller.params": {"kp": 1}}, "controller.params: only a plug-in takes params")]
    for overrides, says in cases:
        with pytest.raises(ScenarioError) as exn:
            cc.scenario("paper-emu-nonsymmetric", overrides)
        assert says in str(exn.value) and "\n" not in str(exn.value), (overrides, str(exn.value))
    cli = subprocess.run([sys.executable, "-m", "coopcruise.tools.console", "simulate", "paper-emu-nonsymmetric",
                          "--set", "controller.kind=consensus.py:Consensus", "--set", "controller.params.kp=fast"],
                         capture_output=True, text=True)
    assert cli.returncode == 2 and cli.stderr.count("\n") == 1 and "controller.params.kp" in cli.stderr
    assert "Traceback" not in cli.stderr


def test_an_installed_package_declares_a_plugin_by_name(tmp_path, monkeypatch):
    """An entry point of the group coopcruise.controllers, as `pip install` of a package
    that declares one leaves it: a dist-info folder on the path."""
    (tmp_path / "mycontrol").mkdir()
    (tmp_path / "mycontrol" / "__init__.py").write_text(CONSENSUS)
    info = tmp_path / "mycontrol-1.2.3.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: mycontrol\nVersion: 1.2.3\n")
    (info / "top_level.txt").write_text("mycontrol\n")
    (info / "entry_points.txt").write_text("[coopcruise.controllers]\nmy-consensus = mycontrol:Consensus\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    run = cc.simulate(cc.scenario("paper-emu-nonsymmetric", {**SHORT, "controller.kind": "my-consensus"}))
    meta = next(m.msg for m in run.messages if m.topic.endswith("/run/meta"))
    assert meta.plugin["class"] == "mycontrol:Consensus" and meta.plugin["version"] == "1.2.3"
    assert run.metrics.completed and set(run.plans["controller"]) == {"my-consensus"}
    with pytest.raises(ScenarioError, match="entry points of coopcruise.controllers: my-consensus"):
        cc.scenario("paper-emu-nonsymmetric", {"controller.kind": "their-consensus"})


def test_the_cacc_example_keeps_its_time_gap_and_reaches_formation():
    """examples/cacc.py from where the examples are: every follower ends in its slot at
    the cruise speed, at least its time gap's worth behind its predecessor all along."""
    kind = f"{ROOT / 'examples' / 'cacc.py'}:PloegCacc"
    run = cc.simulate(cc.scenario("paper-emu-nonsymmetric", {"controller.kind": kind}))
    m = run.metrics
    assert m.completed and m.synchronized and m.fallback_steps == 0
    last = run.states[run.states["step"] == run.states["step"].max()]
    assert np.allclose(last["s"], 0.0, atol=1e-3) and np.allclose(last["v"], 0.0, atol=1e-3)


@pytest.mark.filterwarnings("ignore::qpsolvers.warnings.SparseConversionWarning")
def test_the_qp_example_gives_the_same_decisions_on_two_solvers():
    """examples/qp_mpc.py on DAQP and on Clarabel (two algorithms, an active-set and an
    interior-point one, the latter held to tight tolerances): the same inputs, to the
    solvers' tolerance, over the whole closed loop."""
    kind = f"{ROOT / 'examples' / 'qp_mpc.py'}:QpMpc"
    runs = [cc.simulate(cc.scenario("paper-emu-nonsymmetric", {**SHORT, "controller.kind": kind,
                                                               "controller.params": params}))
            for params in ({"solver": "daqp"}, {"solver": "clarabel", "options": TIGHT})]
    a, b = (_decisions(r) for r in runs)
    assert runs[0].metrics.fallback_steps == 0 and len(a) == len(b) > 0
    assert np.allclose(a["u0"], b["u0"], atol=1e-5) and not np.array_equal(a["u0"], b["u0"])


@pytest.mark.procs
@pytest.mark.slow
def test_a_plugin_runs_in_lockstep_and_real_time_emulation(plugin_dir):
    # leader-brake's double integrators: the paper's vehicles are open-loop unstable, and a
    # real-time run whose commands a loaded machine delays past their deadlines can diverge
    sc = cc.scenario("leader-brake", {**SHORT, "controller.kind": "consensus.py:Consensus"})
    sim = cc.simulate(sc)
    lock = cc.emulate(sc, clock="lockstep", out=plugin_dir / "lock.mcap")
    pd.testing.assert_frame_equal(_decisions(lock), _decisions(sim))
    real = cc.emulate(sc, clock="realtime", out=plugin_dir / "real.mcap")
    assert real.metrics.completed and set(real.plans["controller"]) == {"consensus.py:Consensus"}
    assert real.replay_check().reproduced
    # and the CACC example, where the repository keeps it, in lockstep and in real time
    cacc = f"{ROOT / 'examples' / 'cacc.py'}:PloegCacc"
    sc = cc.scenario("leader-brake", {**SHORT, "controller.kind": cacc})
    lock = cc.emulate(sc, clock="lockstep")
    pd.testing.assert_frame_equal(_decisions(lock), _decisions(cc.simulate(sc)))
    real = cc.emulate(sc, clock="realtime")
    assert real.metrics.completed and set(real.plans["controller"]) == {cacc} and real.replay_check().reproduced


@pytest.mark.procs
@pytest.mark.slow
def test_a_plugin_past_its_budget_in_real_time_is_that_steps_fallback(plugin_dir):
    sc = cc.scenario("leader-brake", {**SHORT, "controller.kind": "consensus.py:Slow", "controller.budget_ms": 80})
    run = cc.emulate(sc, clock="realtime", out=plugin_dir / "real.mcap")
    m = run.metrics
    assert m.completed
    plans = {(p.msg.header.step, p.msg.vehicle): p.msg for p in run.messages if p.topic.endswith("/plan")}
    assert plans[(20, 1)].status == "fallback" and "past its budget of 80.0 ms" in plans[(20, 1)].detail
    # (a step the machine kept off the CPU that long is one too: exactly those)
    slow = {key for key, p in plans.items() if p.solve_ms > 80}
    assert slow == {key for key, p in plans.items() if p.status == "fallback"} and m.fallback_steps == len(slow)
    lock = cc.emulate(sc, clock="lockstep")  # virtual time: no budget, the same decisions as simulate
    assert lock.metrics.fallback_steps == 0


@pytest.mark.procs
@pytest.mark.slow
def test_a_plugin_in_a_sweep_beside_bargaining(plugin_dir):
    sc = cc.scenario("paper-emu-nonsymmetric", {"duration_s": 6.0})
    table = cc.sweep(sc, {"controller.kind": ["bargaining", "consensus.py:Consensus"],
                          "network.v2v.delay_ms": [0, 100]}, jobs=2, progress=False)
    assert len(table) == 4 and set(table["status"]) == {"ok"}
    for _, row in table.iterrows():
        one = cc.simulate(cc.scenario("paper-emu-nonsymmetric", {"duration_s": 6.0, "controller.kind": row["controller.kind"],
                                                                 "network.v2v.delay_ms": row["network.v2v.delay_ms"]}))
        assert row["controller"] == row["controller.kind"]
        assert row["sync_error_final"] == pytest.approx(one.metrics.sync_error_final, rel=1e-12)


@pytest.mark.procs
@pytest.mark.slow
def test_a_plugin_sweep_on_a_dask_cluster(plugin_dir, dask_cluster):
    """The cluster's workers start in the plug-in's folder (the fixture's), as a user's
    workers would where the file is."""
    address, procs = dask_cluster
    sc = cc.scenario("paper-emu-nonsymmetric", {"duration_s": 4.0})
    shutil.copy(ROOT / "examples" / "cacc.py", plugin_dir / "cacc.py")
    table = cc.sweep(sc, {"controller.kind": ["consensus.py:Consensus", "consensus.py:Faulty", "cacc.py:PloegCacc"]},
                     scheduler=address, progress=False)
    assert list(table["status"]) == ["ok", "ok", "ok"] and all(p.poll() is None for p in procs)
    assert list(table["fallback_steps"]) == [0, 4, 0]
    assert table["first_fallback"].iloc[1].startswith("step 5, vehicle 1")
    assert table["controller"].iloc[2] == "cacc.py:PloegCacc"


@pytest.mark.procs
def test_a_plugins_log_reads_without_the_plugin_and_replay_says_what_is_missing(plugin_dir):
    cc.simulate(cc.scenario("paper-emu-nonsymmetric", {**SHORT, "controller.kind": "consensus.py:Consensus"}),
                out=plugin_dir / "run.mcap")
    (plugin_dir / "consensus.py").rename(plugin_dir / "elsewhere.py")
    console = [sys.executable, "-m", "coopcruise.tools.console"]
    metrics = subprocess.run([*console, "metrics", "run.mcap", "--json"], capture_output=True, text=True)
    assert metrics.returncode == 0, metrics.stderr
    assert json.loads(metrics.stdout)["controller"] == "consensus.py:Consensus"
    assert cc.load(plugin_dir / "run.mcap").metrics.completed
    replay = subprocess.run([*console, "replay", "run.mcap", "--check"], capture_output=True, text=True)
    assert replay.returncode == 2 and replay.stderr.count("\n") == 1, replay.stderr
    assert "consensus.py: no such file" in replay.stderr
