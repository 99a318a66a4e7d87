"""The bench in containers: docker-compose.yml run by docker-compose, every node a
container of the one node image (built here from the host's wheels, on a local base
image where none can be pulled), the nodes Zenoh clients of the router container."""

import os
import shutil
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

from coopcruise.bus.zenoh.access import roles, write_keys

from coopcruise.bus.wire.messages import Command, Plan, PlantState, RunMeta
from coopcruise.bus.log.recorder import read_log
from coopcruise.tools.metrics import compute_metrics
from coopcruise.tools.runlog import load_run

from runs import run_log, same_run

pytestmark = [pytest.mark.slow, pytest.mark.docker]
ROOT = Path(__file__).resolve().parents[1]
NET = ["duration_s=8", "network.v2v.delay_ms=130", "network.v2v.jitter_ms=60", "network.v2v.loss=0.1", "seed=5"]


def _compose_command() -> list[str] | None:
    """docker-compose (1.29 here), or the `docker compose` plugin where that is what there is."""
    if shutil.which("docker-compose"):
        return ["docker-compose"]
    if shutil.which("docker") and subprocess.run(["docker", "compose", "version"], capture_output=True).returncode == 0:
        return ["docker", "compose"]
    return None


COMPOSE = _compose_command()


def _no_engine() -> str | None:
    if shutil.which("docker") is None:
        return "no docker on this machine"
    if COMPOSE is None:
        return "neither docker-compose nor the docker compose plugin"
    if subprocess.run(["docker", "info"], capture_output=True, timeout=60).returncode != 0:
        return "the Docker engine does not answer"
    return None


# this checkout's node image (docker/prepare.sh builds it): another checkout's tests on the
# same host build and run their own
TAG = subprocess.run([str(ROOT / "docker" / "prepare.sh"), "--tag"], capture_output=True, text=True,
                     check=True).stdout.strip()


@pytest.fixture(scope="module")
def image():
    why = _no_engine()
    if why:
        pytest.skip(f"compose tests skipped: {why}")
    r = subprocess.run([str(ROOT / "docker" / "prepare.sh"), sys.executable, "--dask"], capture_output=True,
                       text=True, timeout=1200)
    assert r.returncode == 0, r.stderr[-2000:]
    return r.stdout.strip()


class Stack:
    """docker-compose.yml in a project of its own under tmp_path (its scenarios/ and
    runs/compose/ beside it), named uniquely."""

    def __init__(self, tmp_path: Path, mtls: bool = False, **env):
        self.dir = tmp_path
        self.project = "cc" + uuid.uuid4().hex[:10]
        shutil.copy(ROOT / "docker-compose.yml", tmp_path / "docker-compose.yml")
        (tmp_path / "scenarios").mkdir()
        shutil.copytree(ROOT / "examples", tmp_path / "examples")  # the plug-ins the nodes mount
        (tmp_path / "runs" / "compose").mkdir(parents=True)
        self.keys = write_keys(tmp_path / "keys", roles(4), mtls=mtls)  # what `coopcruise keys --out keys` makes
        self.env = {**os.environ, "COOPCRUISE_RUN_ID": self.project, "COOPCRUISE_IMAGE_TAG": TAG, **env}
        self.env.pop("COOPCRUISE_KEYS", None)

    def cmd(self, *args) -> list[str]:
        return [*COMPOSE, "-p", self.project, *args]

    def up(self, timeout: float = 300) -> subprocess.CompletedProcess:
        return subprocess.run(self.cmd("up", "--no-color", "--exit-code-from", "coordinator"), cwd=self.dir,
                              env=self.env, capture_output=True, text=True, timeout=timeout)

    def logs(self) -> list[Path]:
        return sorted((self.dir / "runs" / "compose").glob("*.mcap"))

    def wait_for_log(self, size: int, timeout: float) -> None:
        """Until the run's log has grown past `size` bytes (or `timeout` seconds have passed)."""
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            logs = self.logs()
            if logs and logs[0].stat().st_size > size:
                return
            time.sleep(0.2)

    def down(self) -> None:
        """`down`, and nothing of the project is left. docker-compose 1.29 can return from a
        `down` right after an interrupted `up` while a container it stopped is still being
        removed: one more `down` then removes it (seen once)."""
        label = f"label=com.docker.compose.project={self.project}"
        for attempt in range(3):
            subprocess.run(self.cmd("down", "--remove-orphans"), cwd=self.dir, env=self.env, capture_output=True,
                           timeout=120)
            left = subprocess.run(["docker", "ps", "-aq", "--filter", label], capture_output=True,
                                  text=True).stdout.split()
            nets = subprocess.run(["docker", "network", "ls", "-q", "--filter", label], capture_output=True,
                                  text=True).stdout.split()
            if not left and not nets:
                return
            time.sleep(1.0)
        assert left == [] and nets == [], (left, nets)


@pytest.fixture
def stack(tmp_path, image):
    made = []

    def make(mtls: bool = False, **env):
        s = Stack(tmp_path, mtls=mtls, **env)
        made.append(s)
        return s

    yield make
    for s in made:
        s.down()  # and nothing is left behind


def test_the_bench_runs_in_containers_and_logs_the_run(stack):
    s = stack(COOPCRUISE_SET="duration_s=20")
    r = s.up()
    assert r.returncode == 0, r.stdout[-3000:]
    [log] = s.logs()
    assert log.name.endswith(f"-{s.project}.mcap")
    msgs = list(read_log(log))
    meta = next(m.msg for m in msgs if isinstance(m.msg, RunMeta))
    assert meta.scenario["name"] == "paper-emu-nonsymmetric" and meta.scenario["duration_s"] == 20
    assert meta.clock == "realtime" and meta.engine == "emulate"
    for i in range(4):
        assert sorted(m.msg.header.step for m in msgs if isinstance(m.msg, PlantState) and m.msg.vehicle == i) == list(range(201))
        assert sum(isinstance(m.msg, Command) and m.msg.vehicle == i for m in msgs) == 200
        assert sum(isinstance(m.msg, Plan) and m.msg.vehicle == i for m in msgs) == 200
    assert compute_metrics(load_run(log))["synchronized"]


def test_plain_up_twice_is_two_runs_each_with_its_own_log(stack):
    """No run id given: both runs use the compose file's default one (`compose`), and the
    second is a new run all the same, not taken for a restart of the first."""
    s = stack(COOPCRUISE_SET="duration_s=4")
    s.env.pop("COOPCRUISE_RUN_ID")
    for attempt in (1, 2):
        r = s.up()
        assert r.returncode == 0, (attempt, r.stdout[-3000:])
        subprocess.run(s.cmd("down", "--remove-orphans"), cwd=s.dir, env=s.env, capture_output=True, timeout=120)
    logs = s.logs()
    assert len(logs) == 2 and all(f.name.endswith("-compose.mcap") and ".seg" not in f.name for f in logs), logs
    metas = [next(m.msg for m in read_log(f) if isinstance(m.msg, RunMeta)) for f in logs]
    assert metas[0].t0_unix < metas[1].t0_unix  # two starts, one per file
    for f in logs:
        assert compute_metrics(load_run(f))["end_reason"] == "completed"


def test_lockstep_in_containers_equals_simulate(stack):
    """Separate hosts on a real network, v2v delay, jitter and loss from the network
    model: the same trajectories as the in-process engine, bit for bit."""
    s = stack(COOPCRUISE_CLOCK="lockstep", COOPCRUISE_SET=" ".join(NET))
    r = s.up()
    assert r.returncode == 0, r.stdout[-3000:]
    [log] = s.logs()
    same_run(run_log("paper-emu-nonsymmetric", *NET), log)


INTRUDER = """
import sys, time, zenoh
from coopcruise.bus.wire.messages import Command, Header
from coopcruise.bus.zenoh.bus import ZenohEndpoints, zenoh_config
run = sys.argv[1]
ep = ZenohEndpoints(mode="client", connect=("tls/router:7447",), gossip=False, keys="/keys")
with zenoh.open(zenoh_config(ep, "agent/2")) as s:
    print("connected", flush=True)
    for k in range(200):
        cmd = Command(header=Header(run_id=run, sender="agent/1", seq=10**6 + k, step=k, t=0.0), vehicle=1, u=-30.0)
        s.put(f"coopcruise/{run}/vehicle/1/command", cmd.model_dump_json())
        time.sleep(0.01)
print("sent")
"""


def test_with_mutual_tls_in_containers_an_intruder_with_another_nodes_certificate_changes_nothing(stack):
    """`coopcruise keys --mtls`: every container holds only its own certificate and key, no
    password exists. An intruder in agent 2's container, holding agent 2's certificate,
    sends vehicle 1 hard-braking commands that claim to be agent 1's during a lockstep run:
    the router denies them (the rules name nodes by their certificates' common names) and
    counts them in the log, and the run equals `simulate`'s bit for bit."""
    from coopcruise.bus.wire.messages import Diagnostics

    # long enough in wall time (lockstep runs some 7 times faster than real time) for the intruder
    s = stack(mtls=True, COOPCRUISE_CLOCK="lockstep", COOPCRUISE_SET=" ".join(["duration_s=150", *NET[1:]]))
    assert not (s.keys / "credentials.txt").exists()
    p = subprocess.Popen(s.cmd("up", "--no-color", "--exit-code-from", "coordinator"), cwd=s.dir, env=s.env,
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    s.wait_for_log(20_000, 180)
    intruder = subprocess.run(s.cmd("exec", "-T", "agent-2", "python", "-c", INTRUDER, s.project), cwd=s.dir,
                              env=s.env, capture_output=True, text=True, timeout=120)
    out, _ = p.communicate(timeout=300)
    assert p.returncode == 0, out[-3000:]
    assert intruder.stdout.split() == ["connected", "sent"], (intruder.stdout, intruder.stderr[-2000:])
    [log] = s.logs()
    same_run(run_log("paper-emu-nonsymmetric", "duration_s=150", *NET[1:]), log)
    said = [m.msg.rejected for m in read_log(log) if isinstance(m.msg, Diagnostics) and m.msg.header.sender == "router"]
    assert said and said[-1].get("denied by Zenoh: put by agent-2 on agent/1's topic", 0) > 0, said


def test_a_controller_plugin_runs_in_containers_as_in_simulate(stack, monkeypatch):
    """The scenario names examples/cacc.py; the coordinator and the agents find it where
    the compose file mounts ./examples; in lockstep the run is simulate's, bit for bit."""
    over = ["duration_s=6", "controller.kind=examples/cacc.py:PloegCacc", "controller.params.h=0.5", *NET]
    s = stack(COOPCRUISE_CLOCK="lockstep", COOPCRUISE_SET=" ".join(over))
    r = s.up()
    assert r.returncode == 0, r.stdout[-3000:]
    [log] = s.logs()
    monkeypatch.chdir(s.dir)  # where the scenario's path to the plug-in holds
    same_run(run_log("paper-emu-nonsymmetric", *over), log)
    plans = [m.msg for m in read_log(log) if isinstance(m.msg, Plan)]
    assert {p.controller for p in plans} == {"examples/cacc.py:PloegCacc"} and all(p.status == "baseline" for p in plans)


def test_a_bad_scenario_fails_at_once_and_nothing_hangs(stack):
    s = stack(COOPCRUISE_SET="vehicles.9.a1=1")
    t0 = time.monotonic()
    r = s.up(timeout=120)
    assert r.returncode == 2
    assert "| coopcruise: --set: vehicles.9" in r.stdout  # the coordinator's one line
    assert time.monotonic() - t0 < 60
    assert s.logs() == []  # no log of a run that never started


def test_ctrl_c_on_up_stops_every_service_and_the_log_stays_readable(stack):
    s = stack(COOPCRUISE_SET="duration_s=120")
    p = subprocess.Popen(s.cmd("up", "--no-color"), cwd=s.dir, env=s.env, stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL)
    s.wait_for_log(100_000, 120)  # until states are being recorded
    p.send_signal(signal.SIGINT)
    p.wait(timeout=60)
    running = subprocess.run(["docker", "ps", "-q", "--filter", f"label=com.docker.compose.project={s.project}"],
                             capture_output=True, text=True).stdout.split()
    assert running == []
    states = [m for m in read_log(s.logs()[0]) if isinstance(m.msg, PlantState)]
    assert len(states) > 20


def _crash(s: Stack, service: str) -> None:
    """SIGKILL the node process inside a service's container (a crash: the container exits
    with 137 and its restart policy applies; `docker kill` would count as a stop by hand)."""
    kill = ("import os, signal\n"
            "for p in os.listdir('/proc'):\n"
            "    if p.isdigit() and int(p) > 1 and b'coopcruise' in open(f'/proc/{p}/cmdline', 'rb').read():\n"
            "        os.kill(int(p), signal.SIGKILL)\n")
    subprocess.run(s.cmd("exec", "-T", service, "python", "-c", kill), cwd=s.dir, env=s.env, capture_output=True,
                   timeout=60)


def test_a_crashed_agent_and_recorder_are_restarted_and_nothing_is_lost(stack):
    """agent-1 and the recorder crash mid-run: their restart policies start them again,
    the agent rejoins the run (its partners bargained without it meanwhile), the recorder
    continues the log in a second segment, and the run completes with every message in
    the segments and the platoon synchronized. (Vehicle 1 coasts while its container
    restarts, about 2 s: its open-loop modes grow 2.7x in that time. Vehicle 2's grow 100x,
    and after about 2 s away it could not be brought back within its input bound: the run
    diverged whenever the restart was slow.)"""
    from coopcruise.bus.wire.messages import Bye
    from coopcruise.tools.runlog import read_run

    s = stack(COOPCRUISE_SET="duration_s=40 faults.fallback=coast controller.max_plan_age_steps=4")
    p = subprocess.Popen(s.cmd("up", "--no-color", "--exit-code-from", "coordinator"), cwd=s.dir, env=s.env,
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    s.wait_for_log(300_000, 180)  # until states are being recorded
    _crash(s, "agent-1")
    time.sleep(3.0)
    _crash(s, "recorder")
    out, _ = p.communicate(timeout=300)
    assert p.returncode == 0, out[-3000:]
    first = [f for f in s.logs() if ".seg" not in f.name]
    assert len(first) == 1 and first[0].with_name(first[0].stem + ".seg1.mcap").exists()
    msgs, _meta, _sc = read_run(first[0])
    plans = [m.msg for m in msgs if isinstance(m.msg, Plan)]
    assert any(p.left_out == [1] for p in plans)  # bargained without the dead agent
    seqs = [p.header.seq for p in plans if p.vehicle == 1]
    assert sorted(seqs) == list(range(len(seqs))) and len(seqs) < 400  # rejoined with unbroken numbers, after a gap
    byes = [m.msg for m in msgs if isinstance(m.msg, Bye)]
    for topic, last in {t: q for b in byes for t, q in b.sent.items()}.items():
        if "/hello" not in topic and "/clock/" not in topic:
            assert sorted(m.msg.header.seq for m in msgs if m.topic == topic) == list(range(last + 1)), topic
    assert compute_metrics(load_run(first[0]))["synchronized"]


def _cut_off(s: Stack, service: str, seconds: float) -> float:
    """`docker network disconnect` a service's container from the project's network for
    `seconds`, then `connect` it again (its name kept); returns the wall time of the connect."""
    [cid] = subprocess.run(s.cmd("ps", "-q", service), cwd=s.dir, env=s.env, capture_output=True, text=True,
                           check=True).stdout.split()
    net = f"{s.project}_default"
    subprocess.run(["docker", "network", "disconnect", net, cid], check=True, capture_output=True, timeout=60)
    time.sleep(seconds)
    subprocess.run(["docker", "network", "connect", "--alias", service, net, cid], check=True, capture_output=True,
                   timeout=60)
    return time.time()


def test_an_agent_cut_off_by_a_partition_comes_back_agrees_again_and_nothing_is_lost(stack):
    """agent-1's container taken off the network for 3 s, mid-run, then put back: its vehicle
    gets the plant's fallback meanwhile, its partners bargain without it, it reconnects by
    itself (a Zenoh client) and decides again, the run completes with the platoon
    synchronized, and the log holds every message the byes say was sent. (The agent used
    to take the silence for the plant's death, stop with status 0, and leave its vehicle
    on the fallback for the rest of the run.)"""
    from coopcruise.bus.wire.messages import Bye
    from coopcruise.tools.runlog import read_run

    s = stack(COOPCRUISE_SET="duration_s=40 faults.fallback=coast controller.max_plan_age_steps=4")
    p = subprocess.Popen(s.cmd("up", "--no-color", "--exit-code-from", "coordinator"), cwd=s.dir, env=s.env,
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    s.wait_for_log(300_000, 180)  # until states are being recorded
    connected = _cut_off(s, "agent-1", 3.0)
    out, _ = p.communicate(timeout=300)
    assert p.returncode == 0, out[-3000:]
    [first] = [f for f in s.logs() if ".seg" not in f.name]
    msgs, meta, _sc = read_run(first)
    plans = [m for m in msgs if isinstance(m.msg, Plan)]
    assert any(m.msg.left_out == [1] for m in plans)  # bargained without it while it was away
    mine = sorted((m.log_time_ns / 1e9, m.msg.header.step) for m in plans if m.msg.vehicle == 1)
    assert max(m.msg.header.step for m in plans if m.msg.vehicle == 1) == 399  # deciding to the end
    gap, (cut, _) = max((b[0] - a[0], a) for a, b in zip(mine, mine[1:]))
    assert gap > 2.0, gap  # the recorder heard nothing of it while it was off the network
    back = meta.t0_unix + next(t for t, _ in mine if t > cut)  # (log times are on the run's clock)
    print(f"agent-1 off the network {gap:.1f} s; its first plan after the cut {back - connected:+.2f} s from the connect")
    byes = [m.msg for m in msgs if isinstance(m.msg, Bye)]
    for topic, last in {t: q for b in byes for t, q in b.sent.items()}.items():
        if "/hello" not in topic and "/clock/" not in topic:
            assert sorted(m.msg.header.seq for m in msgs if m.topic == topic) == list(range(last + 1)), topic
    m = compute_metrics(load_run(first))
    assert m["end_reason"] == "completed" and m["synchronized"]


def test_a_recorder_cut_off_by_a_partition_misses_nothing(stack):
    """The recorder's container off the network for 3 s, mid-run: once it is back, the log
    holds every message the byes say was sent, and the run completes."""
    from coopcruise.bus.wire.messages import Bye
    from coopcruise.tools.runlog import read_run

    s = stack(COOPCRUISE_SET="duration_s=30")
    p = subprocess.Popen(s.cmd("up", "--no-color", "--exit-code-from", "coordinator"), cwd=s.dir, env=s.env,
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    s.wait_for_log(300_000, 180)
    _cut_off(s, "recorder", 3.0)
    out, _ = p.communicate(timeout=300)
    assert p.returncode == 0, out[-3000:]
    msgs = [m for f in s.logs() if ".seg" not in f.name for m in read_run(f)[0]]
    byes = [m.msg for m in msgs if isinstance(m.msg, Bye)]
    missing = {}
    for topic, last in {t: q for b in byes for t, q in b.sent.items()}.items():
        if "/hello" not in topic and "/clock/" not in topic:
            got = {m.msg.header.seq for m in msgs if m.topic == topic}
            if len(got) != last + 1:
                missing[topic] = last + 1 - len(got)
    assert missing == {}
    assert compute_metrics(load_run(s.logs()[0]))["end_reason"] == "completed"


def test_a_router_restarted_mid_run_never_leaves_the_run_hanging(stack):
    """The router crashes mid-run and its restart policy starts it again: the clients
    reconnect by themselves, and the run either completes or ends (`failed`, or by a fault
    of the run: what the vehicles did without commands) with a readable log saying why,
    within a bounded time (the `up` below has 300 s); it never hangs. (A
    router stopped by hand, `docker restart`, ends every container: `up --exit-code-from`
    aborts on a container that exits for good.)"""
    from coopcruise.tools.runlog import read_run

    s = stack(COOPCRUISE_SET="duration_s=30")
    p = subprocess.Popen(s.cmd("up", "--no-color", "--exit-code-from", "coordinator"), cwd=s.dir, env=s.env,
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    s.wait_for_log(300_000, 180)
    _crash(s, "router")  # its restart policy starts it again
    out, _ = p.communicate(timeout=300)
    [first] = [f for f in s.logs() if ".seg" not in f.name]
    msgs, _meta, _sc = read_run(first)  # readable
    assert any(isinstance(lm.msg, PlantState) for lm in msgs)
    m = compute_metrics(load_run(first))
    states = sorted(lm.log_time_ns / 1e9 for lm in msgs if isinstance(lm.msg, PlantState) and lm.msg.vehicle == 0)
    away = max(b - a for a, b in zip(states, states[1:]))
    print(f"after a router crash: up exited {p.returncode}, the run {m['end_reason']}; no state logged for {away:.1f} s")
    assert m["end_reason"] != "interrupted", out[-3000:]  # it ended, and the log says how
    assert (p.returncode == 0) == (m["end_reason"] == "completed"), out[-3000:]
    if m["end_reason"] != "completed":  # the plant's run/end (collided, uncontrolled) or the coordinator's failed
        from coopcruise.bus.wire.messages import Bye, RunEnd

        why = [lm.msg.detail for lm in msgs if isinstance(lm.msg, RunEnd)] or \
              [lm.msg.reason for lm in msgs if isinstance(lm.msg, Bye) and lm.msg.reason.startswith("failed")]
        assert why and why[-1], out[-3000:]


@pytest.mark.parametrize("exit_code_from", [False, True], ids=["up", "up-exit-code-from"])
def test_a_coordinator_killed_mid_run_leaves_nothing_waiting_and_the_log_says_why(stack, exit_code_from):
    """The coordinator's container crashes mid-run (it has no restart policy). With plain
    `up`, the run goes on to its end, every other container exits by itself, status 0,
    within a bounded time (the `communicate` below), and the recorder's bye in the log says
    why the run has no close. With `up --exit-code-from coordinator`, compose stops every
    container at once: the log, readable, says it was stopped after the coordinator left."""
    from coopcruise.bus.wire.messages import Bye, RunEnd
    from coopcruise.tools.runlog import read_run

    s = stack(COOPCRUISE_SET="duration_s=30")
    p = subprocess.Popen(s.cmd("up", "--no-color", *(("--exit-code-from", "coordinator") if exit_code_from else ())),
                         cwd=s.dir, env=s.env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    s.wait_for_log(300_000, 180)
    _crash(s, "coordinator")
    out, _ = p.communicate(timeout=180)
    label = f"label=com.docker.compose.project={s.project}"
    status = dict(line.split(" ", 1) for line in subprocess.run(
        ["docker", "ps", "-a", "--filter", label, "--format", "{{.Label \"com.docker.compose.service\"}} "
         "{{.State}}:{{.Status}}"], capture_output=True, text=True).stdout.split("\n") if line)
    assert not any(st.startswith("running") for st in status.values()), (status, out[-3000:])
    [first] = [f for f in s.logs() if ".seg" not in f.name]
    msgs, _meta, sc = read_run(first)  # readable
    why = [m.msg.reason for m in msgs if isinstance(m.msg, Bye) and m.msg.header.sender == "recorder"]
    if exit_code_from:
        assert p.returncode != 0, out[-3000:]
        assert len(why) == 1 and why[0].startswith("stopped ") and why[0].endswith(
            "after the coordinator left the bus"), why
        return
    assert all("Exited (0)" in st for name, st in status.items() if name != "coordinator"), status
    [end] = [m.msg for m in msgs if isinstance(m.msg, RunEnd)]
    assert end.steps == sc.n_steps  # the run went on without the coordinator
    assert len(why) == 1 and why[0].startswith("failed: the coordinator left the bus"), (why, out[-3000:])


# the host's Python and the image's may differ in their patch version (docs/how-to/sweeps.md)
@pytest.mark.filterwarnings("ignore:Mismatched versions found")
def test_a_sweep_runs_on_the_dask_cluster_the_compose_file_starts(image, tmp_path):
    """docker-compose.dask.yml as shipped, but for its host ports (the scheduler's on a free
    loopback port, no dashboard): a scheduler and two workers from the node image run a
    sweep's points, simulated and emulated in lockstep, with the metrics of the host's local
    pool."""
    import csv

    import yaml

    from coopcruise.bus.zenoh.bus import free_ports
    from coopcruise.tools import cli
    from coopcruise.tools.sweep import TIMING_COLUMNS

    [port] = free_ports(1)
    doc = yaml.safe_load((ROOT / "docker-compose.dask.yml").read_text())
    doc["services"]["scheduler"]["ports"] = [f"127.0.0.1:{port}:8786"]
    (tmp_path / "docker-compose.yml").write_text(yaml.safe_dump(doc))
    project = ["-p", "cc" + uuid.uuid4().hex[:10]]
    grid = ["sweep", "paper-emu-nonsymmetric", "--set", "duration_s=3", "--set", "network.v2v.delay_ms=0,100", "--quiet"]

    def rows(folder: Path) -> list[dict]:
        with (folder / "metrics.csv").open() as f:
            return [{k: v for k, v in r.items() if k not in {*TIMING_COLUMNS, "engine", "clock"}}
                    for r in csv.DictReader(f)]

    try:
        subprocess.run([*COMPOSE, *project, "up", "-d"], cwd=tmp_path, check=True, capture_output=True, timeout=120,
                       env={**os.environ, "COOPCRUISE_IMAGE_TAG": TAG})
        assert cli.main([*grid, "--out", str(tmp_path / "local")]) == 0
        for name, engine in (("sim", []), ("lockstep", ["--engine", "emulate", "--clock", "lockstep"])):
            out = tmp_path / name
            assert cli.main([*grid, *engine, "--scheduler", f"tcp://127.0.0.1:{port}", "--out", str(out)]) == 0
            assert rows(out) == rows(tmp_path / "local"), name
            assert "the Dask cluster at tcp://127.0.0.1" in (out / "report.md").read_text()
            assert len(list(out.glob("*.mcap"))) == 2  # the logs came back from the containers
    finally:
        down = subprocess.run([*COMPOSE, *project, "down", "-v", "-t", "5"], cwd=tmp_path, capture_output=True,
                              text=True, timeout=120)
        assert down.returncode == 0, down.stderr[-2000:]
