"""Nodes forked warm (tools.starter): each is the process `coopcruise node ...` would be,
with its own output, environment, title and exit status, and a run of them is the run."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from coopcruise.scenarios.load import load_scenario
from coopcruise.tools import starter
from coopcruise.tools.emulate import emulate

from runs import run_log, same_run

pytestmark = pytest.mark.procs


def test_a_forked_node_has_its_own_output_environment_title_and_status(tmp_path):
    s = starter.shared()
    log = tmp_path / "plant.log"
    env = {**os.environ, "COOPCRUISE_RUN_ID": ""}
    bad = s.start(["node", "plant"], env, str(log))  # no run id: a usage error, exit 2
    assert bad.wait(timeout=30) == 2
    assert log.read_text().strip().splitlines() == [
        "coopcruise: node plant: --run-id (or COOPCRUISE_RUN_ID) is required"]
    # appended to, as a restarted node's output is
    again = s.start(["node", "plant"], {**env, "COOPCRUISE_RUN_ID": ""}, str(log), append=True)
    assert again.wait(timeout=30) == 2 and len(log.read_text().splitlines()) == 2
    # a node that waits for its coordinator: its command line, then SIGKILL, reported as -9
    argv = ["node", "plant", "--run-id", "nobody", "--listen", "tcp/127.0.0.1:0", "--timeout", "60"]
    live = s.start(argv, {**env, "COOPCRUISE_ZENOH_GOSSIP": "0"}, str(tmp_path / "live.log"))
    with pytest.raises(subprocess.TimeoutExpired):
        live.wait(timeout=0.5)
    title = open(f"/proc/{live.pid}/cmdline", "rb").read().rstrip(b"\0").decode()
    assert title.split()[-len(argv):] == argv
    live.send_signal(signal.SIGKILL)
    assert live.wait(timeout=10) == -signal.SIGKILL and live.poll() == -signal.SIGKILL


def test_a_forked_node_runs_in_the_callers_folder_not_the_starters(tmp_path, monkeypatch):
    """A scenario's relative paths (a plug-in file) hold where the launcher runs, as they
    would for a process it started: the fork goes to the caller's folder of the moment."""
    s = starter.shared()  # started where the suite runs
    (tmp_path / "mine.toml").write_text('name = "mine"\n[[vehicles]]\na1 = -1.0\na2 = -1.0\nb1 = 1.0\n'
                                        'x0 = [1.0, 0.0]\n[graph]\nedges = []\n')
    monkeypatch.chdir(tmp_path)
    log = tmp_path / "scenario.log"
    ran = s.start(["scenario", "mine.toml"], dict(os.environ), str(log))
    assert ran.wait(timeout=30) == 0, log.read_text()
    assert json.loads(log.read_text())["name"] == "mine"


def test_the_starter_is_one_per_process_and_comes_back_when_it_dies():
    s = starter.shared()
    assert starter.shared() is s
    s.proc.kill()
    s.proc.wait()
    deadline = time.monotonic() + 5
    while s.alive() and time.monotonic() < deadline:
        time.sleep(0.05)
    t = starter.shared()
    assert t is not s and t.alive()


@pytest.mark.slow
@pytest.mark.parametrize("warm", ["1", "0"])
def test_a_lockstep_run_is_the_same_forked_warm_or_started_cold(tmp_path, monkeypatch, warm):
    monkeypatch.setenv(starter.ENV_SWITCH, warm)
    over = ["duration_s=3"]
    out = tmp_path / "run.mcap"
    s = emulate(load_scenario("paper-emu-nonsymmetric", over), clock="lockstep", out=out, timeout=30)
    assert s.reason == "completed"
    same_run(run_log("paper-emu-nonsymmetric", *over), out)


def test_a_forked_node_ends_with_its_exit_handlers_run():
    """A forked node leaves by `os._exit` (the starter's state is not its to tear down), but
    first runs what it registered to run at exit, as an interpreter's normal end does."""
    code = ("import atexit; from coopcruise.tools.starter import leave; "
            "atexit.register(print, 'the handler ran'); leave(3)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 3 and r.stdout == "the handler ran\n", r


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="one processor: nothing to place a node on")
@pytest.mark.parametrize("warm", ["1", "0"])
def test_a_node_placed_on_a_processor_runs_there_with_every_thread_it_starts(tmp_path, monkeypatch, warm):
    from coopcruise.tools.emulate import CLI, _Children

    monkeypatch.setenv(starter.ENV_SWITCH, warm)
    cpu = max(os.sched_getaffinity(0))
    kids = _Children(tmp_path)
    kids.start("plant", [*CLI, "node", "plant", "--run-id", "nobody", "--listen", "tcp/127.0.0.1:0",
                         "--timeout", "60"], cpus=[cpu])
    try:
        tasks = f"/proc/{kids.procs['plant'].pid}/task"
        deadline = time.monotonic() + 30
        while len(os.listdir(tasks)) < 4 and time.monotonic() < deadline:  # its Zenoh session's threads
            time.sleep(0.05)
        placed = {}
        for t in os.listdir(tasks):
            try:
                placed[t] = os.sched_getaffinity(int(t))
            except ProcessLookupError:  # a thread that has ended since
                pass
        assert len(placed) >= 4 and all(cpus == {cpu} for cpus in placed.values()), placed
    finally:
        kids.stop_all()


def test_lockstep_agents_go_in_blocks_one_processor_each_only_when_they_outnumber_them(monkeypatch):
    from coopcruise.tools.emulate import PIN_SWITCH, agent_cpus

    monkeypatch.delenv(PIN_SWITCH, raising=False)
    assert agent_cpus(4, [0, 1]) == [[0], [0], [1], [1]]
    assert agent_cpus(3, [2, 5]) == [[2], [2], [5]]
    assert agent_cpus(8, [0, 1, 2, 3]) == [[0], [0], [1], [1], [2], [2], [3], [3]]
    assert agent_cpus(4, [0, 1, 2, 3]) == [None] * 4  # a processor each already
    assert agent_cpus(4, [0]) == [None] * 4  # nowhere else to go
    monkeypatch.setenv(PIN_SWITCH, "0")
    assert agent_cpus(4, [0, 1]) == [None] * 4


def _maps_solvers(pid: int) -> bool:
    """Does the process have Clarabel's extension loaded (imported)?"""
    return "clarabel" in open(f"/proc/{pid}/maps").read()


def test_the_starter_imports_the_solvers_only_once_asked_and_every_later_fork_has_them(tmp_path):
    s = starter.Starter()  # a fresh one: the shared one may have been asked already
    env = {**os.environ, "COOPCRUISE_ZENOH_GOSSIP": "0"}
    argv = ["node", "plant", "--run-id", "nobody", "--listen", "tcp/127.0.0.1:0", "--timeout", "60"]
    forks = []
    try:
        forks.append(s.start(argv, env, str(tmp_path / "before.log")))
        assert not _maps_solvers(s.proc.pid) and not _maps_solvers(forks[0].pid)
        s.import_solvers()
        s.import_solvers()  # asked again: once was enough
        forks.append(s.start(argv, env, str(tmp_path / "after.log")))
        assert _maps_solvers(forks[1].pid) and _maps_solvers(s.proc.pid)
        assert not _maps_solvers(forks[0].pid)  # a fork made before keeps what it had
    finally:
        for f in forks:
            f.kill()
            f.wait(timeout=10)
        s.close()


def test_emulate_starts_the_starter_before_the_command_line_imports_and_asks_solvers_for_real_time_only():
    code = """if True:
        import sys
        from coopcruise.tools import console, starter
        seen = []
        def spy(solvers=False):
            seen.append(("coopcruise.tools.cli" in sys.modules, solvers))
            raise SystemExit(0)
        starter.shared = spy
        for argv in (["emulate", "x", "--clock", "lockstep"], ["emulate", "x"], ["bench", "emulate", "--clock=lockstep"],
                     ["emulate", "--help"], ["simulate", "x"]):
            try:
                console.main(argv)
            except SystemExit:
                pass
        print(seen)
    """
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                       env={**os.environ, starter.ENV_SWITCH: "1"})
    # emulate and bench emulate: the starter first; --help and simulate: never (their
    # --help and runs exit from the command line's own parsing, past the spy)
    assert r.stdout.strip().splitlines()[-1] == "[(False, False), (False, True), (False, False)]", r


def _agents_with_solvers(argv: list[str], env: dict, err: Path, limit_s: float = 120.0) -> dict[int, bool]:
    """Run `coopcruise <argv>` (an emulation) in a session of its own, its errors to `err`;
    for each of its agents, whether Clarabel was loaded the last time it was looked at."""
    seen: dict[int, bool] = {}
    with err.open("w") as out:
        proc = subprocess.Popen([sys.executable, "-m", "coopcruise.tools.console", *argv], stdout=subprocess.DEVNULL,
                                stderr=out, env=env, start_new_session=True)
    deadline = time.monotonic() + limit_s
    while proc.poll() is None:
        if time.monotonic() > deadline:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
            pytest.fail(f"coopcruise {' '.join(argv)} still running after {limit_s:.0f} s")
        for d in os.listdir("/proc"):
            if d.isdigit():
                try:
                    stat = open(f"/proc/{d}/stat").read()
                    in_session = int(stat[stat.rindex(")") + 2:].split()[3]) == proc.pid
                    if in_session and b"node agent" in open(f"/proc/{d}/cmdline", "rb").read().replace(b"\0", b" "):
                        seen[int(d)] = _maps_solvers(int(d))
                except OSError:  # gone since
                    pass
        time.sleep(0.1)
    assert proc.returncode == 0, err.read_text()
    return seen


@pytest.mark.slow
def test_a_lockstep_agent_forked_warm_leaves_the_solvers_for_their_first_use_and_one_started_cold_has_them(tmp_path):
    argv = ["emulate", "paper-emu-nonsymmetric", "--clock", "lockstep", "--quiet", "--set", "duration_s=30"]
    warm = _agents_with_solvers([*argv, "--out", str(tmp_path / "warm.mcap")], {**os.environ, starter.ENV_SWITCH: "1"},
                                tmp_path / "warm.err")
    cold = _agents_with_solvers([*argv, "--out", str(tmp_path / "cold.mcap")], {**os.environ, starter.ENV_SWITCH: "0"},
                                tmp_path / "cold.err")
    assert len(warm) == 4 and not any(warm.values()), warm  # this run never needs them
    assert len(cold) == 4 and all(cold.values()), cold  # a container's agent: imported with its own


@pytest.mark.slow
def test_a_coopcruise_folder_where_the_command_is_typed_does_not_shadow_the_nodes(tmp_path):
    """The nodes and the starter are `python -m ...` processes, which would put the
    directory the command was typed in first on their import path: a `coopcruise` folder
    there (a checkout's parent, a user's own) must not be what they import."""
    shadow = tmp_path / "coopcruise"
    shadow.mkdir()
    (shadow / "__init__.py").write_text("raise ImportError('the shadow package was imported')\n")
    console = Path(sys.executable).parent / "coopcruise"
    r = subprocess.run([str(console), "emulate", "paper-emu-nonsymmetric", "--clock", "lockstep", "--quiet",
                        "--set", "duration_s=1", "--out", "run.mcap"], cwd=tmp_path, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "run.mcap").exists() and "shadow" not in r.stderr
