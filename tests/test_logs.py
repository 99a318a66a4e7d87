"""Reading logs that are not whole: a file whose writer was killed is read up to its torn
end (one line on stderr says so), and a run without its end gets no verdict; files that
are not coopcruise logs are one line and exit 2."""

import json
import subprocess
import sys

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.writer import Writer

from coopcruise.bus.log.recorder import McapRecorder
from coopcruise.scenarios.load import load_scenario
from coopcruise.tools.simulate import simulate

from runs import same_run_data


def cli(*args):
    return subprocess.run([sys.executable, "-m", "coopcruise.tools.cli", *args], capture_output=True, text=True)


def _cut(tmp_path, fraction=0.5):
    whole = tmp_path / "whole.mcap"
    with McapRecorder.to_path(whole) as rec:
        simulate(load_scenario("paper-emu-nonsymmetric", ["duration_s=10"]), rec.write)
    data = whole.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * fraction)])
    return whole, cut


def _another_programs_log(path):
    """A whole MCAP file of one message on a topic that is not coopcruise's."""
    with path.open("wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema(name="x", encoding="jsonschema", data=b"{}")
        cid = w.register_channel(topic="/camera/info", message_encoding="json", schema_id=sid)
        w.add_message(cid, log_time=1, data=b"{}", publish_time=1)
        w.finish()
    return path


@pytest.mark.procs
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


def test_a_run_the_coordinator_gave_up_reads_failed_and_one_stopped_interrupted(tmp_path):
    """Neither log has run/end. One ends with the coordinator's word that the run failed
    (a node died and the launcher stopped the rest), the other without (Ctrl-C): metrics
    tell them apart."""
    from coopcruise.bus.wire import topics
    from coopcruise.bus.wire.messages import Bye, Header, RunEnd
    from coopcruise.tools.metrics import compute_metrics
    from coopcruise.tools.runlog import load_run

    msgs = []
    simulate(load_scenario("paper-emu-nonsymmetric", ["duration_s=3"]), lambda topic, msg: msgs.append((topic, msg)))
    short = [(t, m) for t, m in msgs if not isinstance(m, RunEnd) and m.header.t < 2.0]
    run_id = short[0][1].header.run_id
    bye = Bye(header=Header(run_id=run_id, sender=topics.COORDINATOR, seq=0, step=0, t=3.0), sent={},
              reason="failed: plant exited with status -9")
    figures = {}
    for name, last in (("failed", [(topics.bye(run_id, topics.COORDINATOR), bye)]), ("stopped", [])):
        with McapRecorder.to_path(tmp_path / f"{name}.mcap") as rec:
            for topic, msg in short + last:
                rec.write(topic, msg)
        figures[name] = compute_metrics(load_run(tmp_path / f"{name}.mcap", warn=lambda *a: None))
    assert figures["failed"]["end_reason"] == "failed" and figures["stopped"]["end_reason"] == "interrupted"
    assert all(f["synchronized"] is None and not f["completed"] for f in figures.values())


@pytest.mark.procs
def test_replay_of_a_cut_log_checks_every_decision_it_holds(tmp_path):
    _, cut = _cut(tmp_path, 0.7)
    r = cli("replay", str(cut), "--check", "--json")
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    assert rep["reproduced"] and rep["decisions"] > 50


@pytest.mark.procs
def test_an_mcap_of_another_program_is_one_line_and_exit_2(tmp_path):
    other = _another_programs_log(tmp_path / "other.mcap")
    for cmd in (["metrics", str(other)], ["replay", str(other), "--check"]):
        r = cli(*cmd)
        assert r.returncode == 2 and r.stderr.count("\n") == 1 and "Traceback" not in r.stderr, r.stderr


def test_a_run_kept_as_written_is_the_run_its_log_reads_back(tmp_path):
    """A sweep's simulated point computes its metrics from the messages as they were
    written (McapRecorder(keep=True)), not from the file read back: the two give the same
    arrays and the same figures, on a network that delays, reorders and drops."""
    from coopcruise.tools.runlog import kept_run, load_run

    sc = load_scenario("paper-emu-nonsymmetric", ["duration_s=12", "network.v2v.delay_ms=120",
                                                  "network.v2v.jitter_ms=110", "network.v2v.loss=0.2",
                                                  "network.sensor.delay_ms=20", "network.sensor.jitter_ms=15"])
    path = tmp_path / "run.mcap"
    with McapRecorder.to_path(path, keep=True) as rec:
        simulate(sc, rec.write)
    kept, read = kept_run(path, rec.kept), load_run(path)
    assert len(read.net) > 100  # the network did something to be read back
    same_run_data(kept, read)


def test_a_run_built_as_its_messages_come_in_any_order_is_the_run_its_log_reads(tmp_path):
    """The recorder builds its run as it writes, in the order the bus brings the messages
    (not their log times): any such order, those of one log time kept in their order (as
    the file has them), gives the arrays of the log read back."""
    import random

    from coopcruise.tools.rundata import RunBuilder
    from coopcruise.tools.runlog import load_run

    sc = load_scenario("paper-emu-nonsymmetric", ["duration_s=8", "network.v2v.delay_ms=120",
                                                  "network.v2v.jitter_ms=110", "network.v2v.loss=0.2"])
    path = tmp_path / "run.mcap"
    with McapRecorder.to_path(path, keep=True) as rec:
        simulate(sc, rec.write)
    read = load_run(path)
    written = rec.kept
    rng = random.Random(3)
    for _ in range(3):
        keys = [rng.random() for _ in written]  # an arrival order, ...
        by_time: dict[int, list[float]] = {}
        for lm, k in zip(written, keys):
            by_time.setdefault(lm.log_time_ns, []).append(k)
        for group in by_time.values():
            group.sort(reverse=True)
        placed = [by_time[lm.log_time_ns].pop() for lm in written]  # ... one log time's in their order
        order = [lm for _, lm in sorted(zip(placed, written), key=lambda pair: pair[0])]
        assert order != written
        run = RunBuilder(read.meta, read.scenario)
        for lm in order:
            run.add(lm.topic, lm.log_time_ns, lm.msg, lm.publish_time_ns)
        same_run_data(run.run(str(path)), read)


def test_a_recorder_writing_over_another_runs_log_does_not_read_it_first(tmp_path, monkeypatch):
    """A recorder whose --out already exists reads it only if it is its own run's (it was
    restarted): another run's complete log is told apart by its summary alone, and a torn
    one (no summary) is read."""
    from coopcruise.bus.log import node as recorder_node

    path, torn = tmp_path / "run.mcap", tmp_path / "torn.mcap"
    with McapRecorder.to_path(path) as rec:
        simulate(load_scenario("paper-emu-nonsymmetric", ["duration_s=2"]), rec.write, run_id="first")
    torn.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    assert len(recorder_node._earlier("first", path)) > 100  # its own: read, to be continued
    assert len(recorder_node._earlier("first", torn)) > 10
    reads = []
    real = recorder_node.read_segments
    monkeypatch.setattr(recorder_node, "read_segments", lambda p, *a: reads.append(p) or real(p, *a))
    assert recorder_node._earlier("second", path) == [] and reads == []
    assert recorder_node._earlier("second", torn) == [] and reads == [torn]


def test_a_keeping_recorder_lets_go_of_a_run_too_long_to_keep(tmp_path, monkeypatch, capsys):
    """What a recorder keeps is bounded (bus.log.recorder.KEEP_MAX): past it, it keeps nothing,
    and whoever wanted the run reads it back from the log instead."""
    from coopcruise.bus.log import recorder
    from coopcruise.tools.cli import main
    from coopcruise.tools.metrics import compute_metrics
    from coopcruise.tools.runlog import load_run

    from coopcruise.tools import runlog
    from coopcruise.tools.emulate import EmulateSummary

    monkeypatch.setattr(recorder, "KEEP_MAX", 50)
    sc = load_scenario("paper-emu-nonsymmetric", ["duration_s=2"])
    with McapRecorder.to_path(tmp_path / "a.mcap", keep=True) as rec:
        simulate(sc, rec.write)
    assert rec.kept is None

    def not_kept(*args):
        raise AssertionError("nothing was kept: the log is read back")

    monkeypatch.setattr(runlog, "kept_run", not_kept)
    out = tmp_path / "b.mcap"
    assert main(["simulate", "paper-emu-nonsymmetric", "--set", "duration_s=2", "--out", str(out), "--quiet",
                 "--json"]) == 0
    shown = json.loads(capsys.readouterr().out)
    assert shown["sync_error_final"] == compute_metrics(load_run(out))["sync_error_final"]
    # an emulation's run is read from its log
    summary = EmulateSummary(run_id="x", steps=20, reason="completed", detail="", wall_s=0.0, startup_s=0.0,
                             out=str(out))
    assert summary.run_data().x.shape == load_run(out).x.shape


def test_a_keeping_recorder_refuses_bytes_without_their_message(tmp_path):
    import pytest

    with McapRecorder.to_path(tmp_path / "a.mcap", keep=True) as rec:
        with pytest.raises(ValueError, match="needs the message"):
            rec.write_raw("coopcruise/r/node/plant/hello", b"{}", 0)


_OPS = st.lists(st.one_of(
    st.tuples(st.just("schema"), st.text(max_size=12), st.binary(max_size=300)),
    st.tuples(st.just("channel"), st.text(max_size=20), st.integers(0, 5),
              st.dictionaries(st.text(max_size=5), st.text(max_size=5), max_size=2)),
    st.tuples(st.just("message"), st.integers(0, 9), st.integers(0, 2**63),
              st.one_of(st.binary(max_size=40), st.binary(min_size=500, max_size=3000)),
              st.integers(0, 2**63), st.integers(0, 2**32 - 1)),
), max_size=120)


@settings(max_examples=150, deadline=None)
@given(ops=_OPS, chunk_size=st.sampled_from([1, 300, 2048, 64 * 1024]), profile=st.text(max_size=6))
def test_the_lean_writer_writes_the_librarys_file_byte_for_byte(ops, chunk_size, profile):
    """Schemas, channels and messages in any order (log times out of order, messages larger
    than a chunk, channels never used): the same bytes as mcap's own Writer."""
    import io

    from mcap.writer import CompressionType

    from coopcruise.bus.log.mcap_writer import ChunkedWriter

    ours, theirs = io.BytesIO(), io.BytesIO()
    a, b = ChunkedWriter(ours, chunk_size=chunk_size), Writer(theirs, compression=CompressionType.NONE,
                                                             chunk_size=chunk_size)
    for w in (a, b):
        w.start(profile=profile, library="coopcruise")
    schemas = channels = 0
    for op in ops:
        if op[0] == "schema":
            assert a.register_schema(name=op[1], encoding="jsonschema", data=op[2]) == \
                b.register_schema(name=op[1], encoding="jsonschema", data=op[2])
            schemas += 1
        elif op[0] == "channel":
            sid = min(op[2], schemas)
            assert a.register_channel(topic=op[1], message_encoding="json", schema_id=sid, metadata=op[3]) == \
                b.register_channel(topic=op[1], message_encoding="json", schema_id=sid, metadata=op[3])
            channels += 1
        elif channels:
            _, c, log, data, pub, seq = op
            for w in (a, b):
                w.add_message(c % channels + 1, log_time=log, data=data, publish_time=pub, sequence=seq)
    a.finish()
    b.finish()
    assert ours.getvalue() == theirs.getvalue()


@pytest.mark.procs
def test_a_file_that_is_no_run_log_says_why_in_one_line(tmp_path):
    """Each in words naming the file, exit 2, no traceback: an empty file, a text file, a
    folder, a log cut before its first message (the run/meta), and another program's MCAP."""
    whole, _ = _cut(tmp_path)
    (tmp_path / "empty.mcap").write_bytes(b"")
    (tmp_path / "text.mcap").write_text("hello\n")
    (tmp_path / "folder.mcap").mkdir()
    (tmp_path / "head.mcap").write_bytes(whole.read_bytes()[:1000])  # the header and schemas only
    _another_programs_log(tmp_path / "other.mcap")
    expected = {"empty.mcap": "an empty file", "text.mcap": "not an MCAP file", "folder.mcap": "a folder",
                "head.mcap": "truncated after 0 complete messages (EndOfFile); it holds no run/meta",
                "other.mcap": "/camera/info: not a coopcruise topic"}
    for name, words in expected.items():
        for cmd in ("metrics", "plot", "replay"):
            extra = {"metrics": [], "plot": ["--out", str(tmp_path / "figures")], "replay": ["--check"]}[cmd]
            r = cli(cmd, str(tmp_path / name), *extra)
            assert r.returncode == 2 and r.stderr.count("\n") == 1, (cmd, name, r.stderr)
            assert r.stderr.startswith(f"coopcruise: {tmp_path / name}: {words}"), (cmd, name, r.stderr)


@pytest.mark.procs
def test_merge_joins_a_restarted_recorders_segments_into_one_file_every_message_once(tmp_path):
    """A killed recorder's torn first file and the segment its successor continued into
    (the two overlapping, as the successor rewrites what the caches still hold): `merge`
    writes one complete file that the mcap library's seeking reader opens, holding every
    message of the whole run once, with its times and bytes."""
    from mcap.reader import make_reader

    from coopcruise.bus.log.recorder import read_log

    whole = tmp_path / "whole.mcap"
    with McapRecorder.to_path(whole) as rec:
        simulate(load_scenario("paper-emu-nonsymmetric", ["duration_s=3"]), rec.write)
    msgs = list(read_log(whole))
    first, rest = msgs[: len(msgs) * 6 // 10], msgs[len(msgs) * 4 // 10:]
    run = tmp_path / "run.mcap"
    with McapRecorder.to_path(run) as rec:
        for m in first:
            rec.write(m.topic, m.msg, m.log_time_ns / 1e9)
    run.write_bytes(run.read_bytes()[: run.stat().st_size * 9 // 10])  # torn: no summary, no footer
    with McapRecorder.to_path(tmp_path / "run.seg1.mcap") as rec:
        for m in rest:
            rec.write(m.topic, m.msg, m.log_time_ns / 1e9)
    one = tmp_path / "one.mcap"
    r = cli("merge", str(run), "--out", str(one))
    assert r.returncode == 0, r.stderr
    assert "from 2 file(s)" in r.stdout and not list(tmp_path.glob(".*.part"))
    with one.open("rb") as f:
        reader = make_reader(f)
        assert reader.get_summary() is not None  # complete: summary and footer
        got = [(ch.topic, m.log_time, m.publish_time, m.data) for _s, ch, m in reader.iter_messages(log_time_order=True)]
    with whole.open("rb") as f:
        expect = [(ch.topic, m.log_time, m.publish_time, m.data) for _s, ch, m in make_reader(f).iter_messages(log_time_order=True)]
    assert sorted(got) == sorted(expect) and len(got) == len(expect)


@pytest.mark.procs
def test_merge_refuses_to_write_over_the_log_it_reads(tmp_path):
    run = tmp_path / "run.mcap"
    with McapRecorder.to_path(run) as rec:
        simulate(load_scenario("paper-emu-nonsymmetric", ["duration_s=1"]), rec.write)
    r = cli("merge", str(run), "--out", str(run))
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "is a segment of the log itself" in r.stderr
    r = cli("merge", str(tmp_path / "nothing.mcap"))
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "Traceback" not in r.stderr, r.stderr


def test_a_torn_file_is_finished_with_the_messages_it_held_and_a_whole_one_left_alone(tmp_path):
    from mcap.reader import make_reader

    from coopcruise.bus.log.recorder import finish_torn, read_log

    whole, cut = _cut(tmp_path, 0.6)
    held = [(m.topic, m.log_time_ns, m.publish_time_ns, m.msg) for m in
            read_log(cut, on_truncated=lambda detail: None)]
    before = whole.read_bytes()
    assert finish_torn(whole) is None and whole.read_bytes() == before
    assert finish_torn(cut) == len(held) > 0
    with cut.open("rb") as f:
        reader = make_reader(f)
        assert reader.get_summary() is not None
        got = [(ch.topic, m.log_time, m.publish_time, m.data) for _s, ch, m in reader.iter_messages(log_time_order=True)]
    assert [(t, lt, pt) for t, lt, pt, _ in got] == [(t, lt, pt) for t, lt, pt, _ in held]
    with whole.open("rb") as f:  # byte for byte what the whole file holds up to the cut
        first = [(ch.topic, m.data) for _s, ch, m in make_reader(f).iter_messages(log_time_order=True)][: len(got)]
    assert [(t, d) for t, _, _, d in got] == first


@pytest.mark.procs
def test_a_log_written_over_one_with_segments_is_read_as_the_new_run_alone(tmp_path):
    """A restarted recorder's segments belong to the log they continue: `simulate --out`
    and `merge --out` over such a log leave none of them to be read with the new one."""
    from coopcruise.tools.runlog import read_run

    old = tmp_path / "old.mcap"
    with McapRecorder.to_path(old) as rec:
        simulate(load_scenario("paper-emu-nonsymmetric", ["duration_s=3"]), rec.write, run_id="earlier")
    log = tmp_path / "run.mcap"
    log.write_bytes(old.read_bytes())
    (tmp_path / "run.seg1.mcap").write_bytes(old.read_bytes())  # the earlier run's, continued
    fresh = tmp_path / "fresh.mcap"
    for out in (log, fresh):
        r = cli("simulate", "paper-emu-nonsymmetric", "--set", "duration_s=1", "--quiet", "--out", str(out))
        assert r.returncode == 0, r.stderr
    assert not (tmp_path / "run.seg1.mcap").exists()
    msgs, meta, _ = read_run(log)
    assert {m.msg.header.run_id for m in msgs} == {meta.header.run_id} != {"earlier"}
    assert len(msgs) == len(read_run(fresh)[0])

    (tmp_path / "one.seg1.mcap").write_bytes(old.read_bytes())
    r = cli("merge", str(log), "--out", str(tmp_path / "one.mcap"))
    assert r.returncode == 0, r.stderr
    assert read_run(tmp_path / "one.mcap")[0] == msgs


def test_reading_a_log_pauses_the_collector_and_leaves_it_as_it_was(tmp_path, monkeypatch):
    import gc

    from coopcruise.tools import runlog

    log = tmp_path / "run.mcap"
    with McapRecorder.to_path(log) as rec:
        simulate(load_scenario("paper-emu-nonsymmetric", ["duration_s=1"]), rec.write)
    seen = []
    real = runlog.run_data
    monkeypatch.setattr(runlog, "run_data", lambda *a: (seen.append(gc.isenabled()), real(*a))[1])
    try:
        for enabled in (True, False):
            (gc.enable if enabled else gc.disable)()
            assert runlog.load_run(log).x.shape[0] == 11
            assert gc.isenabled() == enabled
    finally:
        gc.enable()
    assert seen == [False, False]  # no collection while the run's arrays are built
