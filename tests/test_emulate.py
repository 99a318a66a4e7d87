"""The distributed emulator: every node its own process on a real Zenoh bus (loopback,
explicit endpoints, no scouting), against the in-process engine."""

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from coopcruise.bus.wire.messages import Plan, PlantState, RunMeta
from coopcruise.bus.log.recorder import read_log
from coopcruise.scenarios.load import load_scenario
from coopcruise.bus.run import new_run_id
from coopcruise.tools.emulate import emulate
from coopcruise.tools.metrics import compute_metrics
from coopcruise.tools.runlog import load_run

from runs import run_log, same_run as _same_run

pytestmark = [pytest.mark.slow, pytest.mark.procs]

# sensor loss leaves windows in which an agent sends no command (its clock/done goes alone)
NET = ["network.v2v.delay_ms=130", "network.v2v.jitter_ms=60", "network.v2v.loss=0.1",
       "network.sensor.delay_ms=40", "network.sensor.jitter_ms=30", "network.sensor.loss=0.2",
       "network.actuation.delay_ms=50", "network.actuation.jitter_ms=20", "network.actuation.distribution=pareto",
       "seed=5"]


# every plan reaches its reader exactly at that reader's step (40 + 100 ms after the state it
# answers, as the reader's own state: 40 ms) and every command the plant at the next tick
ON_THE_STEPS = ["network.sensor.delay_ms=40", "network.v2v.delay_ms=100", "network.actuation.delay_ms=60"]


@pytest.mark.parametrize("overrides", [[], NET, ON_THE_STEPS], ids=["ideal-network", "delay-jitter-loss", "delays-on-the-steps"])
def test_lockstep_equals_simulate(tmp_path, overrides):
    over = ["duration_s=60"] if not overrides else ["duration_s=8", *overrides]
    sc = load_scenario("paper-emu-nonsymmetric", over)
    out = tmp_path / "lockstep.mcap"
    s = emulate(sc, clock="lockstep", out=out, timeout=30)
    assert s.reason == "completed" and s.steps == sc.n_steps
    _same_run(run_log("paper-emu-nonsymmetric", *over), out)
    if not overrides:
        _dones_go_after_the_plans(out, sc.n_vehicles)


def _dones_go_after_the_plans(out: Path, n: int) -> None:
    """An agent's clock/done rides on its last command, which it puts after its plans, so
    a done never lists a plan a killed node never sent: on the one router link the
    recorder receives an agent's plan of window k before its command of window k (the
    MCAP sequence is the recorder's receipt order)."""
    from mcap.reader import make_reader
    first: dict[tuple[str, int], int] = {}
    with out.open("rb") as f:
        for _, channel, message in make_reader(f).iter_messages():
            kind = channel.topic.rsplit("/", 1)[1]
            if kind in ("plan", "command") and "/vehicle/" in channel.topic:
                step = json.loads(message.data)["header"]["step"]
                first.setdefault((channel.topic, step), message.sequence)
    for i in range(n):
        plan = {k: q for (t, k), q in first.items() if t.endswith(f"vehicle/{i}/plan")}
        command = {k: q for (t, k), q in first.items() if t.endswith(f"vehicle/{i}/command")}
        both = sorted(plan.keys() & command.keys())
        assert len(both) > 100
        assert all(plan[k] < command[k] for k in both), i


def test_two_concurrent_emulations_do_not_interfere(tmp_path):
    """Two `coopcruise emulate` commands at once on one machine, as two users would."""
    overs = [["duration_s=4"], ["duration_s=4", "controller.kind=decentralized", "vehicles.1.x0=[0,-1]"]]
    outs = [tmp_path / "a.mcap", tmp_path / "b.mcap"]
    procs = []
    for over, out in zip(overs, outs):
        sets = [a for o in over for a in ("--set", o)]
        procs.append(subprocess.Popen([sys.executable, "-m", "coopcruise.tools.cli", "emulate", "paper-emu-nonsymmetric",
                                       "--clock", "lockstep", "--out", str(out), "--quiet", *sets],
                                      stdout=subprocess.PIPE, stderr=subprocess.PIPE))
    for p in procs:
        _, err = p.communicate(timeout=120)
        assert p.returncode == 0, err.decode()
    for k in range(2):
        _same_run(run_log("paper-emu-nonsymmetric", *overs[k]), outs[k])
        run_ids = {lm.msg.header.run_id for lm in read_log(outs[k])}
        assert len(run_ids) == 1  # nothing of the other run was recorded


def test_realtime_run_each_vehicle_its_own_process(tmp_path):
    sc = load_scenario("paper-emu-nonsymmetric", ["duration_s=20"])
    out = tmp_path / "rt.mcap"
    run_id = new_run_id()
    solvers: dict[int, bool] = {}  # agent pid: Clarabel loaded (in real time, from its start on)
    ended = threading.Event()

    def look() -> None:
        while not ended.wait(0.5):
            for pid in _procs_with(f"node agent --run-id {run_id}"):
                try:
                    solvers[pid] = "clarabel" in Path(f"/proc/{pid}/maps").read_text()
                except OSError:  # gone since
                    pass

    watcher = threading.Thread(target=look, daemon=True)
    watcher.start()
    try:
        s = emulate(sc, clock="realtime", out=out, timeout=30, run_id=run_id)
    finally:
        ended.set()
        watcher.join()
    assert s.reason == "completed"
    assert len(solvers) == 4 and all(solvers.values()), solvers
    msgs = list(read_log(out))
    meta = next(m.msg for m in msgs if isinstance(m.msg, RunMeta))
    assert meta.engine == "emulate" and meta.clock == "realtime"
    agents = [f"agent/{i}" for i in range(4)]
    pids = [meta.pids[a] for a in agents] + [meta.pids["plant"], meta.pids["recorder"]]
    assert len(set(pids)) == len(pids) and os.getpid() not in pids
    for i, a in enumerate(agents):
        plans = [m.msg for m in msgs if isinstance(m.msg, Plan) and m.msg.vehicle == i]
        assert {p.header.sender for p in plans} == {a}
        assert sorted(p.header.step for p in plans) == list(range(200))
        states = [m.msg for m in msgs if isinstance(m.msg, PlantState) and m.msg.vehicle == i]
        assert sorted(st.header.step for st in states) == list(range(201))
        assert sum(1 for m in msgs if m.topic.endswith(f"vehicle/{i}/command")) == 200
    m = compute_metrics(load_run(out))
    assert m["synchronized"]


def _procs_with(tag: str) -> list[int]:
    found = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if tag in (d / "cmdline").read_bytes().decode(errors="replace"):
                    found.append(int(d.name))
            except OSError:
                pass
    return found


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL], ids=["sigterm", "sigkill"])
def test_killing_the_launcher_leaves_nothing_behind(tmp_path, sig):
    out = tmp_path / f"killed-{sig.name}.mcap"
    tmp = tmp_path / "tmp"  # where the launcher keeps its children's logs and the run's keys
    tmp.mkdir()
    p = subprocess.Popen([sys.executable, "-m", "coopcruise.tools.cli", "emulate", "paper-emu-nonsymmetric",
                          "--out", str(out), "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         env={**os.environ, "TMPDIR": str(tmp)})
    t0 = time.monotonic()
    while time.monotonic() - t0 < 60:  # until the run is under way: states are being recorded
        if out.exists() and out.stat().st_size > 50_000:
            break
        time.sleep(0.2)
    assert p.poll() is None
    p.send_signal(sig)
    p.wait(timeout=30)
    deadline = time.monotonic() + 15
    while _procs_with(str(out)) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert _procs_with(str(out)) == []
    states = [m for m in read_log(out) if isinstance(m.msg, PlantState)]
    assert len(states) > 4
    if sig != signal.SIGKILL:  # a launcher that can clean up removes its folder, keys and all
        assert list(tmp.iterdir()) == []



def test_ctrl_c_while_the_launcher_waits_for_the_recorder_stops_it(tmp_path):
    """Once the run has ended the launcher waits for the recorder to finish the log (up to
    --timeout). A recorder that does not (stopped here, as a debugger or an overloaded
    machine would leave it) must not hold a Ctrl-C for that long: the launcher stops every
    node and exits 130."""
    out = tmp_path / "held.mcap"
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    p = subprocess.Popen([sys.executable, "-m", "coopcruise.tools.cli", "emulate", "paper-emu-nonsymmetric",
                          "--clock", "lockstep", "--set", "duration_s=2", "--timeout", "600", "--out", str(out)],
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                         env={**os.environ, "TMPDIR": str(tmp)})
    recorder = None
    try:
        t0 = time.monotonic()
        while recorder is None and time.monotonic() - t0 < 60:
            recorder = next((pid for pid in _procs_with(str(out)) if pid != p.pid and "recorder" in
                             Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace")), None)
            time.sleep(0.05)
        assert recorder is not None
        lines = []
        for line in p.stderr:  # the progress: the run has started (a recorder stopped before
            lines.append(line)  # it acknowledged the start would only make the launch retry)
            if line.startswith("step "):
                os.kill(recorder, signal.SIGSTOP)  # the run goes on without it
            if "waiting for the recorder" in line:  # the launcher says it waits for the recorder's bye
                break
        assert any("step 20/20" in line for line in lines), lines
        assert "waiting for the recorder" in lines[-1], lines
        p.send_signal(signal.SIGINT)
        rest = p.communicate(timeout=60)[1]  # the grace a stopped child gets, not the 600 s
        assert p.returncode == 130, (p.returncode, rest[-2000:])
        assert "interrupted" in rest
    finally:
        if p.poll() is None:
            p.kill()
        if recorder is not None:
            try:
                os.kill(recorder, signal.SIGCONT)
            except ProcessLookupError:
                pass
    deadline = time.monotonic() + 15
    while _procs_with(str(out)) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert _procs_with(str(out)) == []


def _until_logged(log: Path, kind: type, count: int, timeout: float = 60.0) -> None:
    """Until `log`, being written, holds `count` messages of `kind` (read to its torn end)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            if sum(isinstance(m.msg, kind) for m in read_log(log, on_truncated=lambda detail: None)) >= count:
                return
        except Exception:  # noqa: BLE001 - not there yet, or not yet as much as an MCAP file's start
            pass
        time.sleep(0.05)
    raise AssertionError(f"{log}: not {count} {kind.__name__} messages within {timeout:.0f} s")


@pytest.mark.parametrize("clock", ["realtime", "lockstep"])
def test_ctrl_c_at_a_terminal_stops_every_node_without_a_traceback(tmp_path, clock):
    """A Ctrl-C at a terminal reaches the whole process group: the launcher and every node.
    Each stops, the launcher says so and exits 130, the log is readable, and no node's
    output (kept beside the log) holds a traceback: the recorder took the launcher's SIGTERM
    that follows the Ctrl-C as an exception, out of its Zenoh session's close."""
    out = tmp_path / f"stopped-{clock}.mcap"
    p = subprocess.Popen([sys.executable, "-m", "coopcruise.tools.cli", "emulate", "paper-emu-nonsymmetric",
                          "--clock", clock, "--set", "duration_s=600", "--out", str(out)],
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        for line in p.stderr:  # the progress: the run is under way
            if line.startswith("step "):
                break
        _until_logged(out, PlantState, 8)  # some steps in, so that the log has states to keep
        os.killpg(p.pid, signal.SIGINT)
        rest = p.communicate(timeout=60)[1]
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
    assert p.returncode == 130, rest
    assert "coopcruise: interrupted" in rest
    assert any(isinstance(m.msg, PlantState) for m in read_log(out))
    logs = sorted(out.with_suffix(".logs").glob("*.log"))
    assert {f.stem for f in logs} >= {"recorder", "plant", "agent-0"}, logs
    for f in logs:
        assert "Traceback" not in f.read_text(errors="replace"), f"{f.name}:\n{f.read_text(errors='replace')}"


@pytest.fixture
def busy_cores():
    """Every core kept busy by another process for the test's length."""
    spinners = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(os.cpu_count() or 2)]
    yield
    for p in spinners:
        p.kill()
        p.wait()


def test_lockstep_equals_simulate_with_the_cores_kept_busy(tmp_path, busy_cores):
    """Under load the nodes' sessions learn of each other's subscriptions late: a node
    that sent before its partners' subscriptions had reached it lost that message (a
    partner's first plan, once in a 25-run sweep). No node sends before every other has
    acknowledged the start, so every run still equals simulate."""
    over = ["duration_s=4", "network.v2v.delay_ms=100", "network.v2v.jitter_ms=20"]
    for k in range(3):
        sc = load_scenario("paper-emu-nonsymmetric", [*over, f"seed={k}"])
        out = tmp_path / f"run{k}.mcap"
        s = emulate(sc, clock="lockstep", out=out)
        assert s.reason == "completed"
        _same_run(run_log("paper-emu-nonsymmetric", *over, f"seed={k}"), out)
