"""`coopcruise bench soak`: a real-time run reported as what a long run must not do. The
CI's short version of the hour in docs/benchmarks.md."""

import json

import pytest

from coopcruise.bus.log.recorder import read_segments
from coopcruise.bus.wire.messages import NetEvent, Plan
from coopcruise.scenarios.load import load_scenario
from coopcruise.tools.cli import main
from coopcruise.tools.emulate import emulate
from coopcruise.tools.soak import NETWORK, lost

pytestmark = [pytest.mark.slow, pytest.mark.procs]


def test_a_short_soak_loses_nothing_and_reports_every_nodes_memory(tmp_path, capsys):
    log = tmp_path / "soak.mcap"
    assert main(["bench", "soak", "--duration", "20", "--json", "--quiet", "--log", str(log)]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["end_reason"] == "completed" and r["duration_s"] == 20
    assert r["lost_in_log"] == 0 and r["lost_at_receivers"] == 0
    names = {"plant", "recorder", "coordinator", *(f"agent/{i}" for i in range(4))}
    assert set(r["memory_mb"]) == names and all(0 < a and 0 < b for a, b in r["memory_mb"].values())
    assert log.exists() and r["messages_rejected"] == 0


def test_what_a_bus_would_lose_is_counted(tmp_path):
    """A lockstep run's log, whole: nothing lost; without one plan (the recorder missed it)
    one is lost in the log; without one network event about a plan, one is lost in the
    log (the event itself) and one at the receivers (nothing says its receiver had it)."""
    sc = load_scenario("paper-emu-nonsymmetric", [*NETWORK, "duration_s=3"])
    out = emulate(sc, clock="lockstep", out=tmp_path / "ls.mcap", timeout=30).out
    msgs = list(read_segments(out))
    assert lost(sc, msgs) == (0, 0)
    plan = next(k for k, m in enumerate(msgs) if isinstance(m.msg, Plan) and m.msg.header.step == 10)
    assert lost(sc, msgs[:plan] + msgs[plan + 1:]) == (1, 0)
    event = next(k for k, m in enumerate(msgs) if isinstance(m.msg, NetEvent) and m.msg.topic.endswith("/plan"))
    assert lost(sc, msgs[:event] + msgs[event + 1:]) == (1, 1)
