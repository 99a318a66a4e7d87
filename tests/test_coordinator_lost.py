"""A coordinator that dies mid-run (on several hosts, or in containers without `up
--exit-code-from`) says no last word: the run goes on to its end, every node leaves within
a bounded time, and the log holds the whole run and says why it has no close."""

import os
import signal
import subprocess
import sys
import time

import pytest
import zenoh

from coopcruise.bus.wire import topics
from coopcruise.bus.wire.messages import Bye, PlantState, RunEnd
from coopcruise.bus.zenoh import presence
from coopcruise.bus.zenoh.bus import ZenohEndpoints, free_ports, zenoh_config
from coopcruise.bus.zenoh.runtime import COORDINATOR_AWAY_S
from coopcruise.tools.runlog import read_run

from procs import run_id as unique_run_id


CLI = [sys.executable, "-m", "coopcruise.tools.cli"]


def _until(cond, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline, what
        time.sleep(0.01)


@pytest.mark.zenoh
def test_a_nodes_presence_goes_with_its_session_and_comes_back_with_a_new_one():
    ep = f"tcp/127.0.0.1:{free_ports(1)[0]}"
    hub = zenoh.open(zenoh_config(ZenohEndpoints(listen=(ep,), gossip=False)))
    node = None
    try:
        watch = presence.Presence(hub, "p1", topics.COORDINATOR, time.monotonic)
        assert watch.away_s() == 0.0 and watch.away_since() is None and not watch.seen  # never seen: not away
        node = zenoh.open(zenoh_config(ZenohEndpoints(connect=(ep,), gossip=False)))
        kept = [presence.declare(node, "p1", topics.COORDINATOR)]  # while the session lives
        _until(lambda: watch.seen, 10, "the token never reached the watcher")
        assert kept and watch.away_since() is None and watch.away_s() == 0.0
        node.close()  # as a killed process's link drops
        _until(lambda: watch.away_since() is not None, 10, "the session's end never reached the watcher")
        _until(lambda: watch.away_s() > 0.0, 10, "its absence does not count")
        node = zenoh.open(zenoh_config(ZenohEndpoints(connect=(ep,), gossip=False)))
        again = presence.declare(node, "p1", topics.COORDINATOR)
        _until(lambda: watch.away_since() is None, 10, "the token's return never reached the watcher")
        assert watch.away_s() == 0.0
        again.undeclare()
        _until(lambda: watch.away_since() is not None, 10, "an undeclared token still counts as here")
        watch.close()
    finally:
        if node is not None:
            node.close()
        hub.close()


@pytest.mark.procs
@pytest.mark.slow
def test_a_coordinator_killed_mid_run_leaves_no_node_waiting_and_the_log_says_why(tmp_path):
    rid = unique_run_id("orphan")
    router = f"tcp/127.0.0.1:{free_ports(1)[0]}"
    env = {**os.environ, "COOPCRUISE_ZENOH_MODE": "client", "COOPCRUISE_ZENOH_CONNECT": router,
           "COOPCRUISE_LINGER": "1"}
    for k in ("COOPCRUISE_ZENOH_KEYS", "COOPCRUISE_ZENOH_LISTEN"):
        env.pop(k, None)
    log = tmp_path / "run.mcap"
    out = {}

    def start(name, argv, environ=env):
        out[name] = (tmp_path / f"{name.replace('/', '-')}.out").open("wb")
        return subprocess.Popen([*CLI, *argv], env=environ, stdout=out[name], stderr=subprocess.STDOUT)

    procs = {"router": start("router", ["router", "--listen", router, "--run-id", rid],
                             {k: v for k, v in env.items() if not k.startswith("COOPCRUISE_ZENOH")})}
    procs["coordinator"] = start("coordinator", ["node", "coordinator", "paper-emu-nonsymmetric", "--set",
                                                 "duration_s=8", "--clock", "realtime", "--run-id", rid])
    procs["recorder"] = start("recorder", ["node", "recorder", "--run-id", rid, "--out", str(log)])
    procs["plant"] = start("plant", ["node", "plant", "--run-id", rid])
    for i in range(4):
        procs[f"agent/{i}"] = start(f"agent/{i}", ["node", "agent", "--vehicle", str(i), "--run-id", rid])
    try:
        said = tmp_path / "coordinator.out"
        _until(lambda: b"(30%" in said.read_bytes(), 120, f"the run never got going: {said.read_text()}")
        procs.pop("coordinator").send_signal(signal.SIGKILL)
        # the rest of the run (5.6 s), the coordinator's absence, and the slack of a loaded machine
        bound = 5.6 + COORDINATOR_AWAY_S + 30
        t0 = time.monotonic()
        for name, p in procs.items():
            left = max(0.1, bound - (time.monotonic() - t0))
            try:
                assert p.wait(timeout=left) == 0, f"{name}: {(tmp_path / (name.replace('/', '-') + '.out')).read_text()}"
            except subprocess.TimeoutExpired:
                raise AssertionError(f"{name} still waits {bound:.0f} s after the coordinator's death") from None
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait()
        for f in out.values():
            f.close()
    msgs, meta, sc = read_run(log)
    [end] = [m.msg for m in msgs if isinstance(m.msg, RunEnd)]
    assert end.steps == sc.n_steps  # the run went on to its end without the coordinator
    for i in range(sc.n_vehicles):
        steps = {m.msg.header.step for m in msgs if isinstance(m.msg, PlantState) and m.msg.vehicle == i}
        assert steps == set(range(sc.n_steps + 1))
    [why] = [m.msg.reason for m in msgs if isinstance(m.msg, Bye) and m.msg.header.sender == topics.RECORDER]
    assert why.startswith("failed: the coordinator left the bus"), why
    assert not any(isinstance(m.msg, Bye) and m.msg.header.sender == topics.COORDINATOR for m in msgs)
