"""A run id used again is another run: a recorder continues the log it finds only when
that log is of the run going now (its run/meta is the one the coordinator serves, and it
has no run/end); otherwise it starts a new file. Real logs, a real Zenoh bus in this
process (two sessions on loopback) and the coordinator's own catch-up store."""

import time

import pytest

from coopcruise.bus.log import node as recorder_node
from coopcruise.bus.wire import topics
from coopcruise.bus.zenoh.catchup import CatchUp, fetch
from coopcruise.bus.wire.messages import RunEnd, RunMeta
from coopcruise.bus.log.recorder import McapRecorder, read_log
from coopcruise.scenarios.load import load_scenario
from coopcruise.tools.simulate import simulate

pytestmark = pytest.mark.zenoh

RUN = "compose"  # the compose file's default id


def _logs(folder, stamp="20261221T100000Z"):
    """A finished run's log and a torn one (the first half of another run's file: no
    run/end), both of run id RUN, as the recorder names them in an --out-dir."""
    whole = folder / f"{stamp}-{RUN}.mcap"
    with McapRecorder.to_path(whole) as rec:
        simulate(load_scenario("paper-emu-nonsymmetric", ["duration_s=2"]), rec.write, run_id=RUN)
    torn = folder / f"{stamp[:-2]}59Z-{RUN}.mcap"  # a second later: the newest
    torn.write_bytes(whole.read_bytes()[: whole.stat().st_size // 2])
    return whole, torn


def _serving(coordinator, asker, meta: RunMeta) -> CatchUp:
    """The coordinator's catch-up store serving `meta`, once the asker's queries reach it."""
    store = CatchUp(coordinator, RUN, meta.model_dump_json().encode(), rejoin=False)
    deadline = time.monotonic() + 10
    while fetch(asker, topics.meta(RUN), 0.5) is None:
        assert time.monotonic() < deadline, "the catch-up store never answered"
    return store


def _read(path) -> list:
    return list(read_log(path, on_truncated=lambda detail: None))  # a torn one to its torn end


def _meta(path) -> RunMeta:
    return next(m.msg for m in _read(path) if isinstance(m.msg, RunMeta))


def test_a_finished_run_of_the_same_id_is_never_continued(tmp_path, two_sessions):
    a, b = two_sessions
    whole, torn = _logs(tmp_path)
    torn.unlink()
    assert any(isinstance(m.msg, RunEnd) for m in read_log(whole))
    store = _serving(a, b, _meta(whole))  # even with a coordinator serving that very meta
    try:
        out, earlier = recorder_node._place(b, RUN, None, tmp_path)
    finally:
        store.close()
    assert earlier == [] and out != whole and out.parent == tmp_path and out.name.endswith(f"-{RUN}.mcap")
    assert not out.exists()  # nothing is written before the recorder opens it


def test_a_torn_log_is_continued_only_while_its_run_is_going(tmp_path, two_sessions):
    a, b = two_sessions
    _whole, torn = _logs(tmp_path)
    # no coordinator serves a run: the torn log is an earlier run's, and is left alone
    out, earlier = recorder_node._place(b, RUN, None, tmp_path)
    assert earlier == [] and out not in (torn, _whole)
    # another run of the same id is going (another start): a new file
    other = _meta(torn).model_copy(update={"t0_unix": 1.8e9})
    store = _serving(a, b, other)
    try:
        out, earlier = recorder_node._place(b, RUN, None, tmp_path)
    finally:
        store.close()
    assert earlier == [] and out not in (torn, _whole)
    # its own run is going: the recorder was restarted, and continues it
    store = _serving(a, b, _meta(torn))
    try:
        out, earlier = recorder_node._place(b, RUN, None, tmp_path)
    finally:
        store.close()
    assert out == torn
    assert [m.topic for m in earlier] == [m.topic for m in _read(torn)]


def test_two_runs_in_one_second_get_two_files(tmp_path, two_sessions, monkeypatch):
    _a, b = two_sessions
    monkeypatch.setattr(recorder_node, "utc_stamp", lambda: "20261221T100000Z")
    first, _ = recorder_node._place(b, RUN, None, tmp_path)
    first.write_bytes(b"")  # the first run's recorder has opened it
    second, _ = recorder_node._place(b, RUN, None, tmp_path)
    assert second != first and sorted([second, first]) == [first, second]  # the newest sorts last
