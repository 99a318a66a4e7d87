"""Reading logs that are not whole: a file whose writer was killed is read up to its torn
end (one line on stderr says so), and a run without its end gets no verdict; files that
are not coopcruise logs are one line and exit 2."""

import json
import subprocess
import sys

from mcap.writer import Writer

from coopcruise.bus.recorder import McapRecorder
from coopcruise.scenarios.load import load_scenario
from coopcruise.tools.simulate import simulate


def cli(*args):
    return subprocess.run([sys.executable, "-m", "coopcruise.tools.cli", *args], capture_output=True, text=True)


def _cut(tmp_path, fraction=0.5):
    whole = tmp_path / "whole.mcap"
    with McapRecorder.to_path(whole) as rec:
        simulate(load_scenario("paper-emu-nonsymmetric", ["duration_s=6"]), rec.write)
    data = whole.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * fraction)])
    return whole, cut


def test_a_log_cut_in_half_is_read_to_its_torn_end(tmp_path):
    whole, cut = _cut(tmp_path)
    r = cli("metrics", str(cut), "--json")
    assert r.returncode == 0, r.stderr
    assert r.stderr.count("\n") == 1 and "truncated after" in r.stderr and "Traceback" not in r.stderr
    m = json.loads(r.stdout)
    assert m["end_reason"] == "interrupted"
    assert m["synchronized"] is None and m["bargain_reached"] is None and m["agreement_time_s"] is None
    full = json.loads(cli("metrics", str(whole), "--json").stdout)
    assert full["end_reason"] == "completed" and full["synchronized"] is True
    assert 0 < m["duration_s"] < full["duration_s"]


def test_replay_of_a_cut_log_checks_every_decision_it_holds(tmp_path):
    _, cut = _cut(tmp_path, 0.7)
    r = cli("replay", str(cut), "--check", "--json")
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    assert rep["reproduced"] and rep["decisions"] > 50


def test_an_mcap_of_another_program_is_one_line_and_exit_2(tmp_path):
    other = tmp_path / "other.mcap"
    with other.open("wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema(name="x", encoding="jsonschema", data=b"{}")
        cid = w.register_channel(topic="/camera/info", message_encoding="json", schema_id=sid)
        w.add_message(cid, log_time=1, data=b"{}", publish_time=1)
        w.finish()
    for cmd in (["metrics", str(other)], ["replay", str(other), "--check"]):
        r = cli(*cmd)
        assert r.returncode == 2 and r.stderr.count("\n") == 1 and "Traceback" not in r.stderr, r.stderr
