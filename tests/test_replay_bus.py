"""`coopcruise replay RUN.mcap --bus`: a recorded run back on Zenoh under a new run id; a
recorder of the replay logs the same messages in the same order per topic. And logs of
another schema version are refused in one line."""

import json
import subprocess
import sys
from collections import defaultdict

import pytest

from coopcruise.bus.wire.messages import Bye, RunMeta
from coopcruise.bus.log.recorder import McapRecorder, read_log
from coopcruise.bus.zenoh.bus import free_ports
from coopcruise.scenarios.load import load_scenario
from coopcruise.tools.emulate import emulate
from coopcruise.tools.simulate import simulate

pytestmark = pytest.mark.procs

NET = ["network.v2v.delay_ms=130", "network.v2v.jitter_ms=60", "network.v2v.loss=0.1", "seed=3"]


def cli(*args, **kw):
    return subprocess.run([sys.executable, "-m", "coopcruise.tools.cli", *args], capture_output=True, text=True, **kw)


def per_topic(path, run_id):
    """topic (without the run prefix) -> the messages on it in order, run id blanked;
    hellos left out (a replay does not repeat the original's handshake, and its byes do
    not list them)."""
    out = defaultdict(list)
    for lm in read_log(path):
        if lm.topic.endswith("/hello"):
            continue
        msg = lm.msg
        if isinstance(msg, RunMeta):
            msg = msg.model_copy(update={"replay_of": None, "t0_unix": 0.0})
        elif isinstance(msg, Bye):  # what a bye lists of its node's hellos
            msg = msg.model_copy(update={"sent": {t: n for t, n in msg.sent.items() if not t.endswith("/hello")}})
        out[lm.topic.split("/", 2)[2]].append(msg.model_dump_json().replace(run_id, "RUN"))
    return out


def record_replay(tmp_path, log, speed="max", *extra):
    port = free_ports(1)[0]
    out = tmp_path / "replayed.mcap"
    rec = subprocess.Popen([sys.executable, "-m", "coopcruise.tools.cli", "node", "recorder", "--run-id", "rerun",
                            "--listen", f"tcp/127.0.0.1:{port}", "--out", str(out), "--timeout", "30"],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        r = cli("replay", str(log), "--bus", "--run-id", "rerun", "--connect", f"tcp/127.0.0.1:{port}",
                "--wait-for", "recorder", "--speed", speed, "--json", "--quiet", *extra, timeout=120)
        assert rec.wait(timeout=60) == 0, rec.stderr.read()
    finally:
        rec.kill()
        rec.wait()
    assert r.returncode == 0, r.stderr
    return out, json.loads(r.stdout)


def original_id(log):
    return next(lm.msg.header.run_id for lm in read_log(log) if isinstance(lm.msg, RunMeta))


def test_a_replayed_simulate_run_is_recorded_message_for_message(tmp_path):
    log = tmp_path / "sim.mcap"
    with McapRecorder.to_path(log) as rec:
        simulate(load_scenario("paper-emu-nonsymmetric", ["duration_s=3", *NET]), rec.write)
    out, rep = record_replay(tmp_path, log)
    a, b = per_topic(log, original_id(log)), per_topic(out, "rerun")
    assert a == b and sum(map(len, a.values())) == rep["messages"] > 300
    meta = next(lm.msg for lm in read_log(out) if isinstance(lm.msg, RunMeta))
    assert meta.replay_of == original_id(log) and meta.header.run_id == "rerun"


@pytest.mark.slow
def test_a_replayed_real_time_run_keeps_its_pace_and_its_messages(tmp_path):
    """A real-time emulation (hellos, byes, network events) replayed at twice its pace: the
    same messages per topic, in the same order, though the recorder of the replay stamps
    them on a clock of its own (the pace itself is a benchmark figure, not a test)."""
    sc = load_scenario("paper-emu-nonsymmetric", ["duration_s=3", *NET])
    log = emulate(sc, clock="realtime", out=tmp_path / "rt.mcap", timeout=30).out
    out, rep = record_replay(tmp_path, log, "2")
    a, b = per_topic(log, original_id(log)), per_topic(out, "rerun")
    assert a == b and any(t.endswith("/bye") for t in a) and any(t.startswith("net/") for t in a)
    assert rep["messages"] == sum(map(len, a.values()))


def test_a_bad_speed_and_a_missing_action_are_one_line(tmp_path):
    log = tmp_path / "sim.mcap"
    with McapRecorder.to_path(log) as rec:
        simulate(load_scenario("paper-emu-nonsymmetric", ["duration_s=1"]), rec.write)
    for args in (["--bus", "--speed", "fast"], ["--bus", "--speed", "0"], [], ["--bus", "--check"]):
        r = cli("replay", str(log), *args)
        assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr, args


def _meta_log(path, **fields):
    from mcap.writer import Writer

    meta = {"header": {"run_id": "abc", "sender": "coordinator", "seq": 0, "step": 0, "t": 0.0},
            "scenario": {}, "seed": 0, "engine": "simulate", "clock": "virtual", "version": "9.9", **fields}
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema(name="coopcruise.RunMeta", encoding="jsonschema", data=b"{}")
        cid = w.register_channel(topic="coopcruise/abc/run/meta", message_encoding="json", schema_id=sid)
        w.add_message(cid, log_time=0, publish_time=0, data=json.dumps(meta).encode())
        w.finish()
    return path


@pytest.mark.parametrize("fields, said", [({"schema_version": 7}, "schema_version: 7"),
                                          ({"schema_version": 1, "from_the_future": 1}, "from_the_future")])
@pytest.mark.parametrize("command", [["metrics"], ["plot", "--out", "p"], ["replay", "--check"]])
def test_a_log_of_another_schema_version_is_one_line(tmp_path, fields, said, command):
    log = _meta_log(tmp_path / "future.mcap", **fields)
    r = cli(command[0], str(log), *command[1:], cwd=tmp_path)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and said in r.stderr and str(log) in r.stderr
