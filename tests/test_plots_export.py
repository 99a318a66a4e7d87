"""`coopcruise plot` (the network and gaps views, shared axes in --compare, the log-axis
floor) and `coopcruise export` (a log as tables), on real runs written to MCAP and read
back."""

import csv
import json
import math
import subprocess
import sys
from collections import Counter

import matplotlib.pyplot as plt
import numpy as np
import pyarrow.parquet as pq
import pytest

from coopcruise.bus.wire.messages import Command, NetEvent, Plan, PlantState
from coopcruise.bus.log.recorder import McapRecorder, read_log
from coopcruise.scenarios.load import load_scenario
from coopcruise.tools.export import SCHEMAS, TABLES, default_out_dir, tables, write_tables
from coopcruise.tools.metrics import compute_metrics
from coopcruise.tools.plots import (LOG_FLOOR, compare_figure, floored, gap_minimum, link_series, network_figure,
                                    plot_run, run_figures)
from coopcruise.tools.runlog import load_run, read_run
from coopcruise.tools.simulate import simulate


# every link class delayed, jittered and lossy, so every kind of link has deliveries and drops
NET = ["network.v2v.delay_ms=150", "network.v2v.jitter_ms=30", "network.v2v.loss=0.1",
       "network.sensor.delay_ms=30", "network.sensor.jitter_ms=10", "network.sensor.loss=0.1",
       "network.actuation.delay_ms=20", "network.actuation.loss=0.05", "seed=3"]


def cli(*args):
    return subprocess.run([sys.executable, "-m", "coopcruise.tools.cli", *args], capture_output=True, text=True)


def _simulated(path, overrides):
    with McapRecorder.to_path(path) as rec:
        simulate(load_scenario("paper-emu-nonsymmetric", overrides), rec.write)
    return path


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    plt.close("all")


@pytest.fixture(scope="module")
def lossy(tmp_path_factory):
    """A 4 s run on a network that delays and drops on every link class."""
    return _simulated(tmp_path_factory.mktemp("lossy") / "run.mcap", ["duration_s=4", *NET])


@pytest.fixture(scope="module")
def exported(lossy, tmp_path_factory):
    """The lossy run exported both ways: (csv folder, parquet folder)."""
    msgs, _, _ = read_run(lossy)
    tabs = tables(msgs)
    out = tmp_path_factory.mktemp("export")
    write_tables(tabs, out / "csv", "csv")
    write_tables(tabs, out / "parquet", "parquet")
    return out / "csv", out / "parquet"


def _parquet(folder, name) -> dict[str, list]:
    return pq.read_table(folder / f"{name}.parquet").to_pydict()


def _csv(folder, name) -> dict[str, list]:
    """A CSV table back in the types of its schema (plan_u, plan_x from JSON)."""
    schema = SCHEMAS[name]
    with (folder / f"{name}.csv").open(newline="") as f:
        rows = list(csv.reader(f))
    assert rows[0] == schema.names
    cols = {n: [] for n in schema.names}
    for row in rows[1:]:
        for field, cell in zip(schema, row):
            kind = str(field.type)
            if cell == "":
                v = None
            elif kind.startswith("list"):
                v = json.loads(cell)
            elif kind == "int64":
                v = int(cell)
            elif kind == "double":
                v = float(cell)
            elif kind == "bool":
                v = {"True": True, "False": False}[cell]
            else:
                v = cell
            cols[field.name].append(v)
    return cols


# --- export ----------------------------------------------------------------------------

def test_every_message_is_one_row(lossy, exported):
    kinds = Counter(type(lm.msg) for lm in read_log(lossy))
    want = {"states": kinds[PlantState], "commands": kinds[Command], "plans": kinds[Plan], "network": kinds[NetEvent]}
    assert min(want.values()) > 100  # the run has something of each
    for folder in exported:
        for name in TABLES:
            got = _parquet(folder, name) if folder.name == "parquet" else _csv(folder, name)
            assert len(got["step"]) == want[name], (folder.name, name)


def test_the_tables_hold_what_run_data_holds(lossy, exported):
    run = load_run(lossy)
    st = _parquet(exported[1], "states")
    k, i = np.array(st["step"]), np.array(st["vehicle"])
    assert np.array_equal(np.array(st["s"]), run.x[k, i, 0]) and np.array_equal(np.array(st["v"]), run.x[k, i, 1])
    assert np.array_equal(np.array(st["speed"]), run.speed[k, i])
    gap = np.array([np.nan if g is None else g for g in st["gap"]])
    assert np.array_equal(gap, run.gap[k, i], equal_nan=True) and np.isnan(gap[i == 0]).all()
    assert np.array_equal(np.array(st["t"]), run.t[k])
    pl = _parquet(exported[1], "plans")
    k, i = np.array(pl["step"]), np.array(pl["vehicle"])
    assert np.array_equal(np.array(pl["u0"]), run.u[k, i]) and np.array_equal(np.array(pl["psi"]), run.psi[k, i])
    assert np.array_equal(np.array(pl["beta"], dtype=float), run.beta[k, i])
    assert all(u[0] == u0 for u, u0 in zip(pl["plan_u"], pl["u0"]))
    Np = run.scenario.controller.Np
    assert {len(u) for u in pl["plan_u"]} == {Np} and {len(x) for x in pl["plan_x"]} == {Np}
    net = _parquet(exported[1], "network")
    delay = np.array([np.nan if d is None else d for d in net["delay_ms"]])
    assert np.array_equal(delay, run.net.delay_ms, equal_nan=True)
    assert net["dropped"] == run.net.dropped.tolist() and net["sender"] == run.net.sender.tolist()
    assert np.isnan(delay[np.array(net["dropped"])]).all() and not np.isnan(delay[~np.array(net["dropped"])]).any()


def test_the_commands_table_names_each_command(lossy, exported):
    cmds = [lm.msg for lm in read_log(lossy) if isinstance(lm.msg, Command)]
    tab = _parquet(exported[1], "commands")
    assert tab["u"] == [c.u for c in cmds] and tab["seq"] == [c.header.seq for c in cmds]
    assert tab["sender"] == [f"agent/{c.vehicle}" for c in cmds] == [c.header.sender for c in cmds]


def test_csv_and_parquet_hold_the_same_values(exported):
    """CSV's floats read back exactly; missing values are empty in one, null in the other."""
    for name in TABLES:
        a, b = _csv(exported[0], name), _parquet(exported[1], name)
        assert a.keys() == b.keys()
        for col in a:
            assert a[col] == b[col], (name, col)


@pytest.mark.procs
def test_the_cli_writes_beside_the_log_by_default(lossy, tmp_path):
    log = tmp_path / "mine.mcap"
    log.write_bytes(lossy.read_bytes())
    r = cli("export", str(log), "--format", "parquet")
    assert r.returncode == 0, r.stderr
    folder = default_out_dir(log)
    assert folder == tmp_path / "mine-export"
    assert r.stdout.split() == [str(folder / f"{name}.parquet") for name in TABLES]
    assert all((folder / f"{name}.parquet").stat().st_size > 0 for name in TABLES)
    r = cli("export", str(log), "--out", str(tmp_path / "here"))  # csv, the default
    assert r.returncode == 0 and r.stdout.split() == [str(tmp_path / "here" / f"{n}.csv") for n in TABLES]


def test_an_ideal_network_exports_an_empty_network_table(tmp_path):
    log = _simulated(tmp_path / "ideal.mcap", ["duration_s=1"])
    msgs, _, _ = read_run(log)
    written = write_tables(tables(msgs), tmp_path / "out", "csv")
    net = [p for p in written if p.name == "network.csv"][0]
    assert net.read_text().splitlines() == [",".join(SCHEMAS["network"].names)]
    assert pq.read_schema(write_tables(tables(msgs), tmp_path / "pq", "parquet")[-1]).names == SCHEMAS["network"].names


@pytest.mark.procs
def test_a_bad_log_is_one_line_and_exit_2(tmp_path):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all" * 100)
    r = cli("export", str(junk))
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "Traceback" not in r.stderr, r.stderr
    assert not default_out_dir(junk).exists()


# --- plots -----------------------------------------------------------------------------

def test_the_network_view_has_one_series_per_link_with_the_logs_counts(lossy):
    events = [lm.msg for lm in read_log(lossy) if isinstance(lm.msg, NetEvent)]
    delivered = Counter((e.msg_sender, e.receiver, e.link) for e in events if not e.dropped)
    dropped = Counter((e.msg_sender, e.receiver, e.link) for e in events if e.dropped)
    series = link_series(load_run(lossy).net)
    links = {(s.sender, s.receiver, s.link) for s in series}
    assert len(series) == len(links) == len(set(delivered) | set(dropped)) == 14  # 4 sensor, 4 actuation, 6 v2v
    assert {s.link for s in series} == {"sensor", "actuation", "v2v"}
    for s in series:
        key = (s.sender, s.receiver, s.link)
        assert (s.delivered, s.dropped) == (delivered[key], dropped[key])
        assert f"{s.delivered} delivered, {s.dropped} dropped" in s.label
        want = [e.delay_ms for e in events if (e.msg_sender, e.receiver, e.link) == key and not e.dropped]
        assert s.delay_ms.tolist() == want
    assert sum(s.dropped for s in series) == sum(e.dropped for e in events) > 0
    fig = network_figure(load_run(lossy))
    delays, lane = fig.axes
    assert [t.get_text() for t in delays.get_legend().get_texts()] == [s.label for s in series]
    assert [len(line.get_xdata()) for line in lane.get_lines()] == [s.dropped for s in series]


def test_a_run_on_an_ideal_network_has_no_network_view(tmp_path):
    log = _simulated(tmp_path / "ideal.mcap", ["duration_s=1"])
    run = load_run(log)
    assert len(run.net) == 0 and link_series(run.net) == [] and network_figure(run) is None
    names = [p.name for p in plot_run(run, tmp_path / "png")]
    assert "network.png" not in names and "gaps.png" in names
    assert "network.png" in [p.name for p in plot_run(load_run(_simulated(tmp_path / "l.mcap", ["duration_s=1", *NET])),
                                                        tmp_path / "png2")]


def test_the_gaps_view_marks_the_smallest_gap(lossy):
    run = load_run(lossy)
    low = gap_minimum(run)
    assert low.gap_m == compute_metrics(run)["min_gap_m"] == np.nanmin(run.gap)
    assert run.gap[round(low.t / run.scenario.dt), low.vehicle] == low.gap_m and low.vehicle > 0
    ax = run_figures(run)["gaps"].axes[0]
    marks = [line for line in ax.get_lines() if line.get_label().startswith("min ")]
    assert len(marks) == 1 and list(marks[0].get_ydata()) == [low.gap_m] and list(marks[0].get_xdata()) == [low.t]
    vehicles = [line.get_label() for line in ax.get_lines() if line.get_label().startswith("vehicle")]
    assert vehicles == [f"vehicle {i}" for i in range(1, run.scenario.n_vehicles)]  # vehicle 0 has no one ahead


def test_log_axes_start_at_the_floor():
    got = floored(np.array([0.0, 1e-47, -1.0, 1e-3, np.nan, LOG_FLOOR / 2]))
    assert got[:3].tolist() == [LOG_FLOOR] * 3 and got[3] == 1e-3 and np.isnan(got[4]) and got[5] == LOG_FLOOR


def test_a_single_runs_cost_is_drawn_from_the_floor(tmp_path):
    """psi reaches round-off (below 1e-12) on this run; it is drawn at the floor, as the
    axis label says."""
    run = load_run(_simulated(tmp_path / "long.mcap", ["duration_s=20"]))
    assert np.nanmin(run.psi) < LOG_FLOOR
    for stem in ("cost", "disagreement"):
        ax = run_figures(run)[stem].axes[0]
        ys = np.concatenate([line.get_ydata() for line in ax.get_lines() if line.get_label().startswith("vehicle")])
        assert np.nanmin(ys) == LOG_FLOOR and f"{LOG_FLOOR:.0e}" in ax.get_ylabel()


def test_compare_shares_the_y_axis_along_each_row(tmp_path):
    runs = [load_run(_simulated(tmp_path / f"{k}.mcap", ["duration_s=1", f"controller.kind={k}"]))
            for k in ("bargaining", "decentralized", "centralized")]
    fig = compare_figure(runs)
    axes = np.array(fig.axes).reshape(-1, len(runs))
    for row in axes:
        shared = row[0].get_shared_y_axes()
        assert all(shared.joined(row[0], ax) for ax in row[1:])
        assert len({ax.get_ylim() for ax in row}) == 1
    assert not axes[0, 0].get_shared_y_axes().joined(axes[0, 0], axes[1, 0])  # rows keep their own scale
    cost = axes[2]
    assert cost[0].get_yscale() == "log" and f"{LOG_FLOOR:.0e}" in cost[0].get_ylabel()
    for ax in cost:
        ys = np.concatenate([line.get_ydata() for line in ax.get_lines() if line.get_label().startswith("vehicle")])
        assert np.nanmin(ys) >= LOG_FLOOR and not math.isnan(np.nanmax(ys))


@pytest.mark.procs
def test_compare_titles_each_column_by_what_differs_or_by_its_label(tmp_path):
    """Four runs, two controllers by two seeds: each column says its controller and seed,
    not only the controller (which read "bargaining | bargaining | centralized | ...")."""
    logs = [_simulated(tmp_path / f"{k}-{seed}.mcap", ["duration_s=1", f"controller.kind={k}", f"seed={seed}"])
            for k in ("bargaining", "centralized") for seed in (1, 2)]
    fig = compare_figure([load_run(p) for p in logs])
    titles = [ax.get_title() for ax in fig.axes[:4]]
    assert titles == [f"controller.kind={k}\nseed={seed}" for k in ("bargaining", "centralized") for seed in (1, 2)]
    named = compare_figure([load_run(p) for p in logs], ["a", "b", "c", "d"])
    assert [ax.get_title() for ax in named.axes[:4]] == ["a", "b", "c", "d"]
    r = cli("plot", *map(str, logs), "--compare", "--out", str(tmp_path / "cmp"),
            *(a for lab in ("a", "b", "c", "d") for a in ("--label", lab)))
    assert r.returncode == 0, r.stderr
    r = cli("plot", *map(str, logs), "--compare", "--out", str(tmp_path / "cmp"), "--label", "a")
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "one per log" in r.stderr


@pytest.mark.procs
def test_the_cli_plot_writes_the_new_views(lossy, tmp_path):
    r = cli("plot", str(lossy), "--out", str(tmp_path / "png"))
    assert r.returncode == 0, r.stderr
    names = [line.rsplit("/", 1)[-1] for line in r.stdout.split()]
    assert names == ["sync.png", "gaps.png", "cost.png", "control.png", "disagreement.png", "network.png"]
    for name in names:
        assert (tmp_path / "png" / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
