"""`coopcruise sweep`: the grid, its bad inputs (one line, exit 2, before any run), the
folder it writes, resume, and the same metrics from simulate, a lockstep emulation and a
Dask cluster of separate processes."""

from __future__ import annotations

import csv
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from coopcruise.tools import cli
from coopcruise.tools.metrics import compute_metrics
from coopcruise.tools.runlog import load_run
from coopcruise.tools.sweep import ENGINE_REVISION, TIMING_COLUMNS, Grid, SweepError, axis_label, parse_grid, plan_sweep
from coopcruise.tools.sweep.figures import _pyplot, figure, figure_context, plot_sweep
from coopcruise.tools.sweep.tables import summarize
from coopcruise.tools.sweep.journal import RunRecord


ROOT = Path(__file__).resolve().parents[1]
PNG = b"\x89PNG\r\n\x1a\n"
# 15 s of paper-emu-nonsymmetric: the platoon agrees at 0 and 2000 ms of v2v delay, not at 4000
DELAY_GRID = ["--set", "duration_s=15", "--set", "network.v2v.delay_ms=0:4000:2000"]
# the engines differ in these and in nothing else
NOT_COMPARED = {*TIMING_COLUMNS, "engine", "clock"}


def sweep(*args: str) -> int:
    return cli.main(["sweep", "paper-emu-nonsymmetric", *args])


def read_csv(path: Path) -> list[dict]:
    with path.open() as f:
        return list(csv.DictReader(f))


def comparable(rows: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if k not in NOT_COMPARED} for r in rows]


# ----------------------------------------------------------------------------- the grid

def test_ranges_include_the_stop_and_keep_their_type():
    g = parse_grid(["network.v2v.delay_ms=0:200:50", "network.v2v.loss=0:0.3:0.1", "network.v2v.jitter_ms=0:10:4"])
    assert [a.values for a in g.axes] == [(0, 50, 100, 150, 200), (0.0, 0.1, 0.2, 0.3), (0, 4, 8)]
    assert all(type(v) is int for v in g.axes[0].values) and all(type(v) is float for v in g.axes[1].values)
    assert g.n_points == 5 * 4 * 3 and g.n_runs == 60


def test_value_lists_are_json_items_and_name_the_runs():
    g = parse_grid(["controller.kind=bargaining,centralized", "vehicles.2.x0=[1,0.5],[-1, 2]", "duration_s=15",
                    "network.v2v.distribution=uniform,pareto,0:1:1"], seeds=2)
    assert g.axes[0].values == ("bargaining", "centralized")
    assert g.axes[1].values == ([1, 0.5], [-1, 2])
    assert g.axes[2].values == (15,) and g.varying == (0, 1, 3)
    assert g.axes[3].values == ("uniform", "pareto", 0, 1)
    first = g.points()[0]
    assert g.assignments(first) == ["controller.kind=bargaining", "vehicles.2.x0=[1,0.5]", "duration_s=15",
                                    "network.v2v.distribution=uniform"]
    assert g.run_name(first, 3) == "controller.kind=bargaining_vehicles.2.x0=1,0.5_network.v2v.distribution=uniform_seed=3"
    assert g.run_name(g.points()[4], 0).startswith("controller.kind=bargaining_vehicles.2.x0=-1,2_")


def test_seeds_are_the_scenario_seed_and_the_next_ones():
    plan = plan_sweep("paper-emu-nonsymmetric", ["seed=7", "network.v2v.delay_ms=0,150"], seeds=3)
    assert [(r.values[1], r.seed) for r in plan.runs] == [(0, 7), (0, 8), (0, 9), (150, 7), (150, 8), (150, 9)]
    assert all(r.scenario["seed"] == r.seed for r in plan.runs)
    assert len({r.key for r in plan.runs}) == len({r.name for r in plan.runs}) == 6


def test_over_ten_thousand_runs_needs_force():
    with pytest.raises(SweepError, match="10,201 runs"):
        parse_grid(["network.v2v.delay_ms=0:100:1", "network.v2v.jitter_ms=0:100:1"])
    assert parse_grid(["network.v2v.delay_ms=0:100:1", "network.v2v.jitter_ms=0:100:1"], force=True).n_runs == 10_201
    assert parse_grid(["network.v2v.delay_ms=0:99:1", "network.v2v.jitter_ms=0:99:1"]).n_runs == 10_000


@pytest.mark.parametrize("args, says", [
    (["--set", "network.v2v.delay_mss=0,100"], "network.v2v.delay_mss: unknown field"),
    (["--set", "network.v2v.delay_ms=0,fast"], "network.v2v.delay_ms: Input should be a valid number"),
    (["--set", "network.v2v.loss=0,1.5"], "network.v2v.loss: must lie in [0, 1)"),
    (["--set", "controller.kind=bargaining,fancy"], "controller.kind: 'fancy': no such controller (built-in: bargaining,"),
    (["--set", "network.v2v.delay_ms="], "empty value list"),
    (["--set", "network.v2v.delay_ms=0,,100"], "an empty item"),
    (["--set", "network.v2v.delay_ms=200:0:50"], "the range '200:0:50' is empty"),
    (["--set", "network.v2v.delay_ms=0:200:0"], "must not be zero"),
    (["--set", "network.v2v.delay_ms=0:200"], "a range is start:stop:step"),
    (["--set", "network.v2v.delay_ms=0:100:1", "--set", "network.v2v.jitter_ms=0:100:1"], "pass --force"),
    (["--set", "network.v2v.delay_ms=0,1", "--set", "network.v2v.delay_ms=2"], "given twice"),
    (["--set", "network.v2v.delay_ms=0,1", "--seeds", "0"], "at least one seed"),
    (["--set", "network.v2v.delay_ms=0,1", "--clock", "lockstep"], "--clock is for --engine emulate"),
    (["--set", "network.v2v.delay_ms=0,1", "--jobs", "2", "--scheduler", "tcp://127.0.0.1:1"], "--jobs is for"),
    (["--set", "network.v2v.delay_ms=0,NaN"], "network.v2v.delay_ms: Input should be a finite number"),
    (["--set", "network.v2v.jitter_ms=0,1e400"], "network.v2v.jitter_ms: Input should be a finite number"),
    (["--set", "network.v2v.delay_ms=0,1", "--scheduler", "foo"], "--scheduler foo: not an address"),
    (["--set", "seed=1,2", "--seeds", "2"], "the point seed=1 with seed 2 and the point seed=2 with seed 2 are one "
                                            "run (the same resolved scenario); --set seed=... and --seeds overlap"),
    (["--set", "duration_s=1,1.0"], "the point duration_s=1 with seed 0 and the point duration_s=1.0 with seed 0 are "
                                    "one run"),
    (["--set", "network.v2v.delay_ms=0,1", "--scheduler", "tcp://host:port"], "not an address"),
])
def test_bad_input_is_one_line_exit_2_before_any_run(tmp_path, capsys, monkeypatch, args, says):
    def no_run(*a, **k):
        raise AssertionError("a run started")

    monkeypatch.setattr("coopcruise.tools.sweep.run_local", no_run)
    monkeypatch.setattr("coopcruise.tools.sweep.run_dask", no_run)
    out = tmp_path / "out"
    assert sweep(*args, "--out", str(out)) == 2
    err = capsys.readouterr().err
    assert err.startswith("coopcruise: ") and err.count("\n") == 1 and says in err, err
    assert not out.exists()  # nothing made either


def test_an_out_folder_that_cannot_be_made_is_one_line_exit_2(tmp_path, capsys):
    (tmp_path / "file").write_text("")
    assert sweep("--set", "network.v2v.delay_ms=0,1", "--out", str(tmp_path / "file" / "sweep")) == 2
    err = capsys.readouterr().err
    assert err.startswith("coopcruise: sweep: --out ") and "cannot make the folder" in err and err.count("\n") == 1, err


def test_axis_labels_name_the_override_and_its_unit():
    assert axis_label("network.v2v.delay_ms") == "v2v delay (ms)"
    assert axis_label("network.sensor.jitter_ms") == "sensor jitter (ms)"
    assert axis_label("network.actuation.loss") == "actuation loss (drop probability)"
    assert axis_label("controller.mu") == "mu"
    assert axis_label("controller.kind") == "controller kind"
    assert axis_label("duration_s") == "duration (s)"
    assert axis_label("spacing_m") == "spacing (m)"
    assert axis_label("vehicles.2.a1") == "vehicle 2 a1"


def test_a_heatmap_reads_its_cells_apart_and_says_when_it_is_flat():
    """A minimum-gap map spanning 17.897-17.914 m read "17.9" in every cell from purple to
    yellow: the cells now carry the digits that tell them apart, and a map whose cells are
    all equal says so instead of a scale."""
    plan = plan_sweep("paper-emu-nonsymmetric", ["network.v2v.delay_ms=0,100", "network.v2v.jitter_ms=0,5"])
    gaps = {(0, 0): 17.897, (0, 5): 17.9025, (100, 0): 17.9083, (100, 5): 17.914}

    def rows(value):
        return [{"network.v2v.delay_ms": v[0], "network.v2v.jitter_ms": v[1], "runs": 1, "failed": 0,
                 "synchronized_mean": 1.0, "min_gap_m_mean": value(v)} for v in plan.grid.points()]

    fig = figure(plan.grid, rows(lambda v: gaps[tuple(v)]), "min_gap_m", "minimum gap", "m")
    texts = sorted(t.get_text() for t in fig.axes[0].texts)
    assert len(set(texts)) == 4, texts
    assert all(float(t) == pytest.approx(g, abs=5e-4) for t, g in zip(texts, sorted(gaps.values())))
    flat = figure(plan.grid, rows(lambda v: 17.9), "min_gap_m", "minimum gap", "m")
    assert "every cell 17.9" in flat.axes[1].get_ylabel()
    assert {t.get_text() for t in flat.axes[0].texts} == {"17.9"}


def test_summary_is_mean_and_std_over_the_seeds_of_the_runs_that_completed(tmp_path):
    plan = plan_sweep("paper-emu-nonsymmetric", ["network.v2v.delay_ms=0,100", "network.v2v.jitter_ms=0,5"], seeds=2)
    records = {}
    for r in plan.runs:
        x = 1.0 + r.values[0] / 100 + r.values[1] + r.seed  # seeds 0 and 1: mean x + 0.5, std 0.5
        m = {"synchronized": r.values[0] == 0, "sync_error_rms": x, "agreement_time_s": None, "min_gap_m": 10.0,
             "disagreement_steps": 3, "string_stability_gain": 1.5, "end_reason": "completed"}
        failed = r.values == (100, 5) and r.seed == 1
        records[r.key] = RunRecord.from_json({"key": r.key, "status": "failed" if failed else "ok", "metrics": m,
                                              "wall_s": 0.5})
    header, rows = summarize(plan.grid, plan.runs, records)
    assert "end_reason_mean" not in header and "agreement_time_s_mean" in header
    by = {(row["network.v2v.delay_ms"], row["network.v2v.jitter_ms"]): row for row in rows}
    assert by[(0, 0)]["sync_error_rms_mean"] == pytest.approx(1.5) and by[(0, 0)]["sync_error_rms_std"] == 0.5
    assert by[(0, 5)]["synchronized_mean"] == 1.0 and by[(100, 0)]["synchronized_mean"] == 0.0
    assert by[(100, 5)]["failed"] == 1 and by[(100, 5)]["sync_error_rms_std"] == 0.0  # the one that completed
    assert by[(0, 0)]["agreement_time_s_mean"] is None
    written = plot_sweep(plan.grid, rows, tmp_path)
    assert sorted(p.name for p in written) == sorted(f"{k}.png" for k in (
        "sync_error_rms", "agreement_time_s", "disagreement_steps", "min_gap_m"))
    assert all(p.read_bytes()[:8] == PNG for p in written)
    assert plot_sweep(Grid(plan.grid.axes[:0]), rows[:1], tmp_path / "none") == []  # one point: nothing to draw


def test_every_figure_names_what_the_sweep_holds_fixed():
    """A figure read alone says its scenario, engine, one-value overrides and seeds (a
    one-axis line plot had no title at all)."""
    plan = plan_sweep("paper-emu-nonsymmetric", ["duration_s=10", "network.v2v.delay_ms=0,100",
                                                 "network.v2v.jitter_ms=20"], seeds=3)
    context = figure_context(plan)
    assert context == "paper-emu-nonsymmetric, simulate; duration (s) = 10, v2v jitter (ms) = 20; 3 seeds"
    lockstep = plan_sweep("paper-emu-nonsymmetric", ["network.v2v.delay_ms=0,100"], engine="emulate", clock="lockstep")
    assert figure_context(lockstep) == "paper-emu-nonsymmetric, emulate (lockstep); 1 seed"
    rows = [{"runs": 1, "failed": 0, "synchronized_mean": 1.0, "min_gap_m_mean": 10.0, "min_gap_m_std": 0.0}] * 2
    plt, _ = _pyplot()
    two = plan_sweep("paper-emu-nonsymmetric", ["network.v2v.delay_ms=0,100", "network.v2v.jitter_ms=0,5",
                                                "network.v2v.loss=0.1"])
    titles = []
    for grid, rs, ctx in ((plan.grid, rows, context), (two.grid, rows * 2, figure_context(two))):
        fig = figure(grid, rs, "min_gap_m", "minimum gap", "m", ctx)
        titles.append(" ".join([fig.get_suptitle(), *(ax.get_title() for ax in fig.axes)]).replace("\n", " "))
        plt.close(fig)
    assert "duration (s) = 10, v2v jitter (ms) = 20; 3 seeds" in titles[0]
    assert "v2v loss (drop probability) = 0.1; 1 seed" in titles[1]


def test_a_heatmap_without_a_single_value_draws_no_colour_scale():
    """Where no point has a value (the agreement never reached anywhere: every cell reads
    "never"), a colour bar would show a scale of nothing; where one has, it is there."""
    plan = plan_sweep("paper-emu-nonsymmetric", ["network.v2v.delay_ms=0,100", "network.v2v.jitter_ms=0,5"])
    never = [{"runs": 1, "failed": 0, "synchronized_mean": 0.0, "agreement_time_s_mean": None}] * 4
    some = [*never[:3], {**never[3], "agreement_time_s_mean": 4.2}]
    plt, _ = _pyplot()
    bars = []
    for rows in (never, some):
        fig = figure(plan.grid, rows, "agreement_time_s", "agreement time", "s")
        bars.append([ax.get_ylabel() for ax in fig.axes if ax.get_ylabel() == "agreement time (s)"])
        texts = [t.get_text() for ax in fig.axes for t in ax.texts]
        plt.close(fig)
        assert texts.count("never") == sum(r["agreement_time_s_mean"] is None for r in rows)
    assert bars == [[], ["agreement time (s)"]]


@pytest.mark.procs
@pytest.mark.parametrize("user,threads", [(None, 1), ("2", 2)])
def test_a_coopcruise_process_runs_one_blas_thread_unless_the_user_set_it(user, threads):
    """Set before numpy loads, it shows in the process's threads: OpenBLAS starts one per
    extra thread it may use (what a sweep's workers and emulated nodes inherit)."""
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"}
    if user is not None:
        env["OPENBLAS_NUM_THREADS"] = user
    probe = ("import os, coopcruise.tools.cli, numpy; "
             "print(os.environ['OPENBLAS_NUM_THREADS'], len(os.listdir('/proc/self/task')))")
    seen = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True, env=env)
    assert seen.stdout.split() == [user or "1", str(threads)]


def test_the_dask_compose_file_starts_a_scheduler_and_two_workers_from_the_dask_image():
    doc = yaml.safe_load((ROOT / "docker-compose.dask.yml").read_text())
    svc = doc["services"]
    assert {s["image"] for s in svc.values()} == {"coopcruise-dask:${COOPCRUISE_IMAGE_TAG:-latest}"}
    assert svc["scheduler"]["entrypoint"] == ["dask"] and svc["scheduler"]["command"][0] == "scheduler"
    assert "8786:8786" in svc["scheduler"]["ports"]
    workers = [s for s in svc.values() if s["command"][0] == "worker"]
    assert len(workers) == 2 and all("tcp://scheduler:8786" in w["command"] for w in workers)


# ----------------------------------------------------------------------------- whole sweeps

@pytest.fixture(scope="module")
def delay_sweep(tmp_path_factory):
    """The delay grid, simulated once on a pool of two (shared by the engine and Dask tests)."""
    out = tmp_path_factory.mktemp("sweep") / "delay"
    code = sweep(*DELAY_GRID, "--jobs", "2", "--quiet", "--out", str(out))
    return code, out


@pytest.mark.procs
@pytest.mark.slow
def test_delay_sweep_shows_the_error_grow_and_the_agreement_break(delay_sweep):
    code, out = delay_sweep
    assert code == 0
    rows = read_csv(out / "metrics.csv")
    assert [r["network.v2v.delay_ms"] for r in rows] == ["0", "2000", "4000"]
    assert [r["status"] for r in rows] == ["ok"] * 3 and {r["seed"] for r in rows} == {"0"}
    err = [float(r["sync_error_rms"]) for r in rows]
    assert err[0] < err[1] < err[2]
    assert [r["synchronized"] for r in rows] == ["True", "True", "False"]
    # at 4 s of v2v delay vehicle 3 runs into vehicle 2: the run ends there, a result (status
    # ok) with no verdict on the bargain, which it did not finish
    assert [r["collided"] for r in rows] == ["False", "False", "True"] and rows[2]["end_reason"] == "collided"
    assert [r["bargain_reached"] for r in rows] == ["True", "True", ""]
    assert rows[2]["agreement_time_s"] == "" and float(rows[0]["agreement_time_s"]) < float(rows[1]["agreement_time_s"])
    # every row is `coopcruise metrics` of its log
    m = compute_metrics(load_run(out / rows[1]["log"]))
    assert rows[1]["log"] == "network.v2v.delay_ms=2000_seed=0.mcap"
    assert float(rows[1]["sync_error_rms"]) == m["sync_error_rms"] and rows[1]["min_gap_m"] == repr(m["min_gap_m"])
    summary = read_csv(out / "summary.csv")
    assert [s["synchronized_mean"] for s in summary] == ["1.0", "1.0", "0.0"] and summary[0]["runs"] == "1"
    for name in ("sync_error_rms", "agreement_time_s", "disagreement_steps", "min_gap_m", "string_gain_l2_max"):
        assert (out / f"{name}.png").read_bytes()[:8] == PNG
    assert json.loads(rows[0]["spacing_error_l2"])[0] >= 0  # per-vehicle figures as JSON lists
    report = (out / "report.md").read_text()
    assert ("coopcruise sweep paper-emu-nonsymmetric --set duration_s=15 --set network.v2v.delay_ms=0:4000:2000 "
            f"--out {out}") in report
    assert "Not synchronized (in a seed or more): `network.v2v.delay_ms=4000`" in report
    assert "| v2v delay (ms) |" in report and "![sync_error_rms](sync_error_rms.png)" in report
    assert "| agreement time (s) |" in report and "| minimum gap (m) |" in report  # the table's units
    assert "3 points x 1 seed (the scenario's) = 3 runs" in report and "a local pool of 2 worker processes" in report
    assert "a dotted line: every run of the point failed" in report and "grey" not in report  # one axis: line plots
    assert "Runs with a collision (a result, not a failure):" in report and "`network.v2v.delay_ms=4000_seed=0`: vehicle 3" in report
    manifest = json.loads((out / "sweep.json").read_text())
    assert manifest["axes"] == [["duration_s", [15]], ["network.v2v.delay_ms", [0, 2000, 4000]]]


@pytest.mark.procs
@pytest.mark.slow
def test_a_lockstep_emulation_gives_the_same_metrics_as_simulate(delay_sweep, tmp_path):
    code, sim = delay_sweep
    assert code == 0
    out = tmp_path / "emu"
    assert sweep(*DELAY_GRID, "--engine", "emulate", "--clock", "lockstep", "--jobs", "1", "--quiet",
                 "--out", str(out)) == 0
    emu, ref = read_csv(out / "metrics.csv"), read_csv(sim / "metrics.csv")
    assert {r["engine"] for r in emu} == {"emulate"} and {r["clock"] for r in emu} == {"lockstep"}
    assert comparable(emu) == comparable(ref)


@pytest.mark.procs
@pytest.mark.slow
def test_the_command_forks_its_workers_and_they_run_what_spawned_ones_do(tmp_path, monkeypatch):
    """The `coopcruise` process runs one thread (OpenBLAS's is off), so its pool forks;
    the runs of a forked pool are those of a spawned one."""
    probe = ("import coopcruise.tools.cli; from coopcruise.tools.sweep import pool_context; "
             "print(pool_context({'simulate'}).get_start_method())")
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"}
    started = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True, env=env)
    assert started.stdout.strip() == "fork"
    grid = ["--set", "duration_s=4", "--set", "network.v2v.delay_ms=0,150", "--jobs", "2", "--quiet"]
    forked = subprocess.run([sys.executable, "-m", "coopcruise.tools.cli", "sweep", "paper-emu-nonsymmetric", *grid, "--out", str(tmp_path / "fork")],
                            capture_output=True, text=True, env=env)
    assert forked.returncode == 0, forked.stderr
    from coopcruise.tools.sweep import pool as sweep_module

    monkeypatch.setattr(sweep_module, "_single_threaded", lambda: False)
    assert sweep_module.pool_context({"simulate"}).get_start_method() == "spawn"
    assert sweep(*grid, "--out", str(tmp_path / "spawn")) == 0
    a, b = read_csv(tmp_path / "fork" / "metrics.csv"), read_csv(tmp_path / "spawn" / "metrics.csv")
    assert len(a) == 2 and comparable(a) == comparable(b)


@pytest.mark.procs
@pytest.mark.slow
def test_a_rerun_skips_the_runs_done_and_redoes_the_failed_ones(tmp_path, capsys):
    # sensor delay 200 ms drives the platoon past a tight divergence bound: that run fails
    grid = ["--set", "duration_s=5", "--set", "divergence_bound=20", "--set", "network.sensor.delay_ms=0,200",
            "--jobs", "2", "--out", str(tmp_path)]
    assert sweep(*grid) == 1
    cap = capsys.readouterr()
    assert "2 ran (1 failed), 0 done before" in cap.out
    assert "2/2 runs  1 failed" in cap.err and "ETA" in cap.err  # the progress bar
    rows = read_csv(tmp_path / "metrics.csv")
    assert [r["status"] for r in rows] == ["ok", "failed"]
    assert rows[1]["reason"].startswith("diverged: ") and rows[1]["end_reason"] == "diverged"
    ok, bad = (tmp_path / r["log"] for r in rows)
    before = ok.stat().st_mtime_ns, bad.stat().st_mtime_ns
    assert "Failed runs" in (tmp_path / "report.md").read_text()

    assert sweep(*grid, "--quiet") == 1
    cap = capsys.readouterr()
    assert "1 ran (1 failed), 1 done before" in cap.out and cap.err == ""  # --quiet: no progress
    assert ok.stat().st_mtime_ns == before[0] and bad.stat().st_mtime_ns > before[1]
    assert len(read_csv(tmp_path / "metrics.csv")) == 2  # one row per run, the last attempt's
    assert len((tmp_path / "runs.jsonl").read_text().splitlines()) == 3


@pytest.mark.procs
def test_a_rerun_redoes_the_runs_another_revision_of_the_engines_made(tmp_path, capsys):
    grid = ["--set", "duration_s=1", "--set", "network.v2v.delay_ms=0,100", "--jobs", "1", "--out", str(tmp_path)]
    assert sweep(*grid, "--quiet") == 0
    journal = tmp_path / "runs.jsonl"
    records = [json.loads(line) for line in journal.read_text().splitlines()]
    assert [r["revision"] for r in records] == [ENGINE_REVISION] * 2
    records[1].pop("revision")  # as the code before revisions wrote it: revision 1
    journal.write_text("".join(json.dumps(r) + "\n" for r in records))
    capsys.readouterr()
    assert sweep(*grid) == 0
    cap = capsys.readouterr()
    assert f"1 run made by another revision of the engines (1; this one is {ENGINE_REVISION}) run again" in cap.err
    assert "1 ran (0 failed), 1 done before" in cap.out
    assert json.loads(journal.read_text().splitlines()[-1])["revision"] == ENGINE_REVISION


@pytest.mark.procs
def test_a_rerun_with_nothing_left_to_run_keeps_the_report_and_figures_unless_one_is_missing(tmp_path, capsys):
    grid = ["--set", "duration_s=2", "--set", "network.v2v.delay_ms=0,100", "--quiet", "--out", str(tmp_path)]
    assert sweep(*grid) == 0
    report = (tmp_path / "report.md").read_text()
    figures = sorted(tmp_path.glob("*.png"))
    assert figures and "the last invocation: a local pool" in report
    stamps = {p: p.stat().st_mtime_ns for p in [*figures, tmp_path / "summary.csv"]}
    summary = (tmp_path / "summary.csv").read_text()
    assert sweep(*grid) == 0
    assert "0 ran (0 failed), 2 done before" in capsys.readouterr().out
    assert (tmp_path / "report.md").read_text() == report  # still says how the runs were made
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps  # nothing drawn or written again
    figures[0].unlink()
    (tmp_path / "summary.csv").write_text("torn")
    assert sweep(*grid) == 0
    assert figures[0].read_bytes()[:8] == PNG and (tmp_path / "summary.csv").read_text() == summary
    assert "nothing left to run" in (tmp_path / "report.md").read_text()


@pytest.mark.procs
@pytest.mark.slow
@pytest.mark.parametrize("engine,limit", [(["--engine", "simulate"], "0.01"),
                                          (["--engine", "emulate", "--clock", "lockstep"], "0.05")])
def test_a_run_past_its_time_limit_fails_and_is_redone(tmp_path, capsys, engine, limit):
    """An emulation too (it checks its limit while it waits, not on the ticks)."""
    grid = ["--set", "duration_s=3", "--set", "network.v2v.delay_ms=0,150", *engine, "--jobs", "1", "--quiet",
            "--out", str(tmp_path)]
    assert sweep(*grid, "--timeout", limit) == 1
    rows = read_csv(tmp_path / "metrics.csv")
    assert [r["status"] for r in rows] == ["failed", "failed"]
    assert all(r["reason"].startswith(f"timeout: not finished after {limit} s") for r in rows), rows
    assert sweep(*grid) == 0  # the time limit is no part of the grid: the same sweep, resumed
    assert "2 ran (0 failed), 0 done before" in capsys.readouterr().out
    assert [r["status"] for r in read_csv(tmp_path / "metrics.csv")] == ["ok", "ok"]


@pytest.mark.procs
@pytest.mark.slow
def test_another_grid_in_the_same_folder_is_refused_unless_forced(tmp_path, capsys):
    first = ["--set", "duration_s=0.5", "--set", "network.v2v.delay_ms=0,150", "--jobs", "1", "--quiet"]
    assert sweep(*first, "--out", str(tmp_path)) == 0
    capsys.readouterr()
    kept = (tmp_path / "metrics.csv").read_text()
    for other in (["--set", "duration_s=0.5", "--set", "network.v2v.delay_ms=0,300"],
                  ["--set", "duration_s=0.5", "--set", "network.v2v.delay_ms=0,150", "--seeds", "2"],
                  ["--set", "duration_s=0.5", "--set", "network.v2v.delay_ms=0,150", "--engine", "emulate"]):
        assert sweep(*other, "--jobs", "1", "--quiet", "--out", str(tmp_path)) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "holds another sweep" in err and "--force" in err, err
    assert (tmp_path / "metrics.csv").read_text() == kept
    # the same grid spelt another way is the same sweep
    assert sweep("--set", "duration_s=0.5", "--set", "network.v2v.delay_ms=0:150:150", "--jobs", "1", "--quiet",
                 "--out", str(tmp_path)) == 0
    assert "0 ran (0 failed), 2 done before" in capsys.readouterr().out
    # forced: the runs of the new grid that were done are kept, the others' logs go
    assert sweep("--set", "duration_s=0.5", "--set", "network.v2v.delay_ms=0,300", "--jobs", "1", "--quiet",
                 "--force", "--out", str(tmp_path)) == 0
    assert "1 ran (0 failed), 1 done before" in capsys.readouterr().out
    assert sorted(p.name for p in tmp_path.glob("*.mcap")) == ["network.v2v.delay_ms=0_seed=0.mcap",
                                                               "network.v2v.delay_ms=300_seed=0.mcap"]
    assert [r["network.v2v.delay_ms"] for r in read_csv(tmp_path / "metrics.csv")] == ["0", "300"]


@pytest.mark.procs
@pytest.mark.slow
def test_a_dask_cluster_gives_the_same_metrics_as_the_local_pool(delay_sweep, dask_cluster, tmp_path):
    code, local = delay_sweep
    assert code == 0
    address, procs = dask_cluster
    out = tmp_path / "dask"
    assert sweep(*DELAY_GRID, "--scheduler", address, "--quiet", "--out", str(out)) == 0
    assert all(p.poll() is None for p in procs)  # the cluster ran it, and is still up
    assert comparable(read_csv(out / "metrics.csv")) == comparable(read_csv(local / "metrics.csv"))
    for row in read_csv(out / "metrics.csv"):  # the logs came back
        assert math.isclose(compute_metrics(load_run(out / row["log"]))["sync_error_rms"], float(row["sync_error_rms"]))
    assert "the Dask cluster at tcp://127.0.0.1:" in (out / "report.md").read_text()


@pytest.mark.procs
@pytest.mark.slow
def test_lockstep_emulations_on_a_dask_cluster_give_the_same_metrics_as_simulate(delay_sweep, dask_cluster, tmp_path):
    """A Dask worker runs a point in a thread of its own: the launcher runs there (taking no
    signals off the main thread), its nodes forked by the worker's starter, and the logs
    and metrics come back all the same."""
    code, sim = delay_sweep
    assert code == 0
    address, procs = dask_cluster
    out = tmp_path / "dask-emu"
    assert sweep(*DELAY_GRID, "--engine", "emulate", "--clock", "lockstep", "--scheduler", address, "--quiet",
                 "--out", str(out)) == 0
    emu = read_csv(out / "metrics.csv")
    assert {r["engine"] for r in emu} == {"emulate"} and all((out / r["log"]).exists() for r in emu)
    assert comparable(emu) == comparable(read_csv(sim / "metrics.csv"))


def test_no_scheduler_at_the_address_is_one_line(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr("coopcruise.tools.sweep.cluster.DASK_CONNECT_S", 1.0)
    out = tmp_path / "sweep"
    assert sweep("--set", "duration_s=0.5", "--scheduler", "tcp://127.0.0.1:9", "--out", str(out)) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--scheduler tcp://127.0.0.1:9: cannot connect" in err, err
    assert not out.exists()  # the folder it made for the sweep is gone again


@pytest.mark.procs
def test_a_pool_worker_lets_ctrl_c_pass_between_runs_and_takes_it_during_one():
    """Ctrl-C reaches the whole process group. A worker waiting for work lets it pass (it
    printed a traceback of its wait, and the pool broke); during a run it interrupts the
    run as before."""
    import multiprocessing
    import signal
    from concurrent.futures import ProcessPoolExecutor

    from coopcruise.tools.sweep import pool as sw

    with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("fork"), initializer=sw._interrupts_off) as pool:
        pid = pool.submit(os.getpid).result(timeout=30)
        os.kill(pid, signal.SIGINT)  # idle
        time.sleep(0.2)
        assert pool.submit(os.getpid).result(timeout=30) == pid  # the same worker, alive
        assert pool.submit(signal.getsignal, signal.SIGINT).result(timeout=30) == signal.SIG_IGN


def test_a_run_in_a_pool_worker_takes_ctrl_c_and_lets_it_pass_after(monkeypatch):
    import signal

    from coopcruise.tools.sweep import pool as sw

    monkeypatch.setattr(sw, "run_point", lambda task: signal.getsignal(signal.SIGINT))
    before = signal.getsignal(signal.SIGINT)
    try:
        assert sw._run_point_here({}) is signal.default_int_handler  # the run is interruptible
        assert signal.getsignal(signal.SIGINT) == signal.SIG_IGN  # and the worker's wait is not
    finally:
        signal.signal(signal.SIGINT, before)


@pytest.mark.procs
def test_a_value_written_another_way_is_the_same_run(tmp_path, capsys):
    """A rerun with `duration_s=1.0` where the sweep had `duration_s=1` resumes it: the runs
    are known by the scenario they run, not by how its values were written."""
    out = tmp_path / "sweep"
    assert sweep("--set", "duration_s=1", "--set", "network.v2v.delay_ms=0,50", "--quiet", "--out", str(out)) == 0
    capsys.readouterr()
    assert sweep("--set", "duration_s=1.0", "--set", "network.v2v.delay_ms=0.0,50", "--out", str(out)) == 0
    assert "0 ran (0 failed), 2 done before" in capsys.readouterr().out


def test_a_heatmap_cell_reads_as_a_number_a_person_writes():
    from coopcruise.tools.sweep import cell_text

    assert [cell_text(v) for v in (1008.0, 250.4, 99.94, 0.01234, 2.5e-7, 3.2e6, -1500.0)] == [
        "1008", "250", "99.9", "0.0123", "2.5e-07", "3.2e+06", "-1500"]


@pytest.mark.procs
def test_a_collided_run_is_a_result_marked_in_the_table_the_report_and_the_figures(tmp_path, capsys):
    """One point starts with vehicle 2 into vehicle 1 (gap -2 m): its run ends `collided`,
    which the sweep records as a result (status ok, collided), lists in the report and marks
    on the figure; the other point is a plain run."""
    out = tmp_path / "sw"
    assert cli.main(["sweep", "leader-brake", "--set", "duration_s=2", "--set", "vehicles.2.x0=[0,0],[22,0]",
                     "--jobs", "1", "--out", str(out), "--quiet"]) == 0
    with (out / "metrics.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [(r["status"], r["collided"], r["end_reason"]) for r in rows] == [
        ("ok", "False", "completed"), ("ok", "True", "collided")]
    report = (out / "report.md").read_text()
    assert "Runs with a collision" in report and f"`{Path(rows[1]['log']).stem}`: vehicle 2 at t=0 s" in report
    summary = list(csv.DictReader((out / "summary.csv").open()))
    assert [float(r["collided_mean"]) for r in summary] == [0.0, 1.0]
