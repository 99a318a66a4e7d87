"""Faults the run survives: a controller that goes silent gets the plant's fallback input
(logged on its state); a plant that dies is noticed by the agents, which stop, and named
by the launcher with its exit status, the log readable up to the failure."""

import os
import signal
import threading
import time

import pytest

from coopcruise.bus.wire.messages import Bye, Command, Plan, PlantState, Tick
from coopcruise.bus.log.recorder import McapRecorder, read_log
from coopcruise.scenarios.load import load_scenario
from coopcruise.tools.emulate import EmulationError, emulate
from coopcruise.tools.metrics import compute_metrics
from coopcruise.tools.runlog import load_run
from coopcruise.tools.simulate import simulate

from procs import run_id as unique_run_id, wait_for_node


SILENT_FROM = 30


def _silenced(tmp_path, fallback):
    """A run in which vehicle 2's controller stops at step SILENT_FROM (it sends nothing more)."""
    # coasting, vehicle 2 (open-loop unstable) runs into vehicle 1: the run goes on past it
    sc = load_scenario("paper-emu-nonsymmetric", ["duration_s=6", f"faults.fallback={fallback}",
                                                   "faults.brake_decel=2.5", "faults.on_collision=continue"])

    def hook(agent):
        if agent.i == 2:
            step = agent.step
            agent.step = lambda *a, **k: [] if agent.pending is not None and \
                agent.pending.msg.header.step >= SILENT_FROM else step(*a, **k)

    log = tmp_path / f"{fallback}.mcap"
    with McapRecorder.to_path(log) as rec:
        simulate(sc, rec.write, agent_hook=hook)
    states = [lm.msg for lm in read_log(log) if isinstance(lm.msg, PlantState) and lm.msg.vehicle == 2]
    last_u = [lm.msg.u for lm in read_log(log) if isinstance(lm.msg, Command) and lm.msg.vehicle == 2][-1]
    return sc, states, last_u


CUT_OFF = [  # vehicle 2's commands lost from 2.0 s to 5.5 s (by send time), on ideal links; the
    # open-loop unstable vehicle drifts meanwhile: the run goes on past collisions and divergence
    "duration_s=8", "network.v2v.delay_ms=0", "network.v2v.jitter_ms=0", "faults.on_collision=continue",
    "divergence_bound=1e300", 'network.blackouts=[{"start_s": 2.0, "end_s": 5.5, "sender": 2, "receiver": "plant"}]',
    "faults.uncontrolled_s=3"]


def test_a_vehicle_without_its_controller_for_longer_than_the_scenario_allows_ends_the_run(tmp_path, capsys):
    """By the definitions: the last command of vehicle 2 that reaches the plant is step 19's
    (sent at 1.9 s); the plant keeps it through periods 19 to 21 and applies the fallback
    from period 19 + faults.fallback_after_periods = 22. With faults.uncontrolled_s = 3 s,
    30 periods, the 31st on the fallback, period 52, ends the run at its tick: t = 5.3 s,
    53 steps, `uncontrolled`, its tick naming vehicle 2; the command says so and exits 1."""
    from coopcruise.bus.wire.messages import RunEnd
    from coopcruise.tools.cli import main

    log = tmp_path / "cut.mcap"
    assert main(["simulate", "paper-emu-nonsymmetric", *(a for s in CUT_OFF for a in ("--set", s)),
                 "--out", str(log)]) == 1
    said = capsys.readouterr().out
    assert "UNCONTROLLED: vehicle 2" in said
    msgs = [lm.msg for lm in read_log(log)]
    end = next(m for m in msgs if isinstance(m, RunEnd))
    assert (end.reason, end.steps) == ("uncontrolled", 53)
    assert "vehicle 2 on the hold fallback for 3.1 s at t=5.3 s" in end.detail
    ticks = [m for m in msgs if isinstance(m, Tick) and m.uncontrolled]
    assert [(t.header.step, t.uncontrolled) for t in ticks] == [(52, [2])]
    on = [m.header.step for m in msgs if isinstance(m, PlantState) and m.vehicle == 2 and m.fallback]
    assert on == list(range(23, 54))  # the states after periods 22 to 52
    m = compute_metrics(load_run(log))  # from the states' fallback flags, not the ticks
    assert m["end_reason"] == "uncontrolled" and m["uncontrolled"] == [{"vehicle": 2, "t": 5.3}]
    assert m["completed"] is False and m["synchronized"] is False


def test_with_on_uncontrolled_continue_the_run_goes_on_and_logs_it_once_per_loss(tmp_path):
    """The same cut-off, the run let go on: it completes; vehicle 2 is named once, at
    period 52, and not again once its commands reach the plant after the blackout."""
    sc = load_scenario("paper-emu-nonsymmetric", [*CUT_OFF, "faults.on_uncontrolled=continue"])
    log = tmp_path / "on.mcap"
    with McapRecorder.to_path(log) as rec:
        summary = simulate(sc, rec.write)
    msgs = [lm.msg for lm in read_log(log)]
    assert summary.reason == "completed"
    assert [(t.header.step, t.uncontrolled) for t in msgs if isinstance(t, Tick) and t.uncontrolled] == [(52, [2])]
    back = [m.header.step for m in msgs if isinstance(m, PlantState) and m.vehicle == 2 and m.fallback]
    assert back == list(range(23, 56))  # periods 22 to 54: the command of step 55 (5.5 s) reaches it


@pytest.mark.parametrize("fallback", ["hold", "coast", "brake"])
def test_a_silent_controller_gets_the_fallback_input_after_the_set_periods(tmp_path, fallback):
    sc, states, last_u = _silenced(tmp_path, fallback)
    after = sc.faults.fallback_after_periods
    by_step = {s.header.step: s for s in states}
    # the state of step k reports the period [k-1, k): its command was for step k-1
    assert all(by_step[k].fallback is None for k in range(1, SILENT_FROM + after))
    on = [by_step[k] for k in range(SILENT_FROM + after, sc.n_steps + 1)]
    assert on and all(s.fallback == fallback for s in on)
    b1 = sc.vehicles[2].b1
    expected = {"hold": last_u, "coast": 0.0, "brake": -2.5 / b1}[fallback]
    assert all(s.u_applied == expected for s in on)


def test_the_fallback_is_on_the_state_of_that_vehicle_only(tmp_path):
    sc = load_scenario("paper-emu-nonsymmetric", ["duration_s=6"])
    log = tmp_path / "ok.mcap"
    with McapRecorder.to_path(log) as rec:
        simulate(sc, rec.write)
    assert not any(lm.msg.fallback for lm in read_log(log) if isinstance(lm.msg, PlantState))


@pytest.mark.procs
@pytest.mark.slow
@pytest.mark.parametrize("clock", ["realtime", "lockstep"])
def test_a_dead_plant_is_noticed_named_and_the_log_kept(tmp_path, clock):
    """The plant SIGKILLed some steps in: the launcher names it with its exit status, and
    the log is readable up to the failure. In real time the agents notice the silence and
    stop by themselves; in lockstep they wait on the barrier, and the launcher stops them."""
    sc = load_scenario("paper-emu-nonsymmetric", ["duration_s=30" if clock == "realtime" else "duration_s=600"])
    run_id = unique_run_id("plantdies" + clock)
    out = tmp_path / "run.mcap"

    def kill_some_steps_in():
        pid = wait_for_node(run_id, "plant")[0]
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            if out.exists() and out.stat().st_size > 500_000:  # some steps in (some 30)
                break
            time.sleep(0.02)
        os.kill(pid, signal.SIGKILL)

    t = threading.Thread(target=kill_some_steps_in)
    t.start()
    with pytest.raises(EmulationError, match=r"plant exited with status -9"):
        emulate(sc, clock=clock, out=out, run_id=run_id, timeout=20)
    t.join()
    msgs = list(read_log(out))  # whole: the recorder finished it on the coordinator's word
    states = [lm.msg for lm in msgs if isinstance(lm.msg, PlantState)]
    assert 10 < max(s.header.step for s in states) < sc.n_steps
    # and the log says the run failed, and why, where a stopped one says interrupted
    said = [lm.msg.reason for lm in msgs if isinstance(lm.msg, Bye) and lm.msg.header.sender == "coordinator"]
    assert said and "plant exited with status -9" in said[-1], said
    assert compute_metrics(load_run(out))["end_reason"] == "failed"
    if clock == "realtime":  # the agents stopped on the coordinator's word
        logs = out.with_suffix(".logs")
        for i in range(sc.n_vehicles):
            said = (logs / f"agent-{i}.log").read_text()
            assert "the coordinator gave up" in said, said


def _stop_plant_some_steps_in(run_id: str, out, seconds: float | None) -> threading.Thread:
    """SIGSTOP the run's plant once its log has some steps, and SIGCONT it `seconds` later
    (None: never; the launcher ends it). To its agents, the bus has gone quiet."""
    def stop():
        pid = wait_for_node(run_id, "plant")[0]
        while not out.exists() or out.stat().st_size < 200_000:
            time.sleep(0.02)
        os.kill(pid, signal.SIGSTOP)
        if seconds is not None:
            time.sleep(seconds)
            os.kill(pid, signal.SIGCONT)

    t = threading.Thread(target=stop)
    t.start()
    return t


@pytest.mark.procs
@pytest.mark.slow
def test_an_agent_cut_off_from_the_states_waits_and_goes_on_when_they_come_back(tmp_path):
    """The plant stopped for 1.8 s in a real-time run: every agent hears no state for more
    than faults.plant_silence_periods (1 s), is cut off, and waits; when the states come
    back it goes on in the run (an agent that took the silence for the plant's death used
    to stop, and its vehicle drifted on the fallback). The run completes, every agent
    deciding again after the gap. (The plant, woken, runs the periods it missed at once,
    with the inputs it held: the open-loop unstable vehicles may touch meanwhile, so the
    run goes on past a collision.)"""
    sc = load_scenario("paper-emu-nonsymmetric", ["duration_s=20", "faults.on_collision=continue",
                                                   "divergence_bound=1e300"])
    run_id = unique_run_id("cutoff")
    out = tmp_path / "run.mcap"
    t = _stop_plant_some_steps_in(run_id, out, 1.8)
    s = emulate(sc, clock="realtime", out=out, run_id=run_id, timeout=30)
    t.join()
    assert s.reason == "completed" and s.restarts == {}
    msgs = [lm.msg for lm in read_log(out)]
    steps = sorted({m.header.step for m in msgs if isinstance(m, PlantState)})
    for i in range(sc.n_vehicles):
        planned = sorted(m.header.step for m in msgs if isinstance(m, Plan) and m.vehicle == i)
        assert planned[-1] >= steps[-1] - 3, (i, planned[-5:])  # deciding to the end
    assert not any(m.fallback for m in msgs if isinstance(m, PlantState) and m.header.step > steps[-1] - 10)
    assert not any(m.uncontrolled for m in msgs if isinstance(m, Tick))


@pytest.mark.procs
@pytest.mark.slow
def test_an_agent_cut_off_for_longer_than_faults_allow_gives_up_with_status_1(tmp_path):
    """The plant stopped for good: after faults.bus_lost_s (2 s here) of silence an agent
    gives up and exits with status 1, so a restart policy applies; the launcher names it."""
    sc = load_scenario("paper-emu-nonsymmetric", ["duration_s=60", "faults.bus_lost_s=2"])
    run_id = unique_run_id("givesup")
    out = tmp_path / "run.mcap"
    t = _stop_plant_some_steps_in(run_id, out, None)
    with pytest.raises(EmulationError, match=r"agent/\d exited with status 1"):
        emulate(sc, clock="realtime", out=out, run_id=run_id, timeout=20)
    t.join()
    logs = out.with_suffix(".logs")
    said = "".join((logs / f"agent-{i}.log").read_text() for i in range(sc.n_vehicles))
    assert "no state for 2 s (faults.bus_lost_s)" in said and "giving up" in said


@pytest.mark.procs
@pytest.mark.slow
def test_a_killed_agent_is_restarted_rejoins_and_the_platoon_still_synchronizes(tmp_path):
    """Agent 1 hung, then SIGKILLed, a few seconds into a real-time run with --restart 1: the plant
    holds its fallback over the gap, its partners bargain without it once its plan is
    stale, the restarted agent goes on from its last plan (its sequence numbers and beta)
    and bargains again, and the platoon synchronizes. (Vehicle 1, whose open-loop modes grow
    2.7x in 2 s of coasting. Vehicle 2's grow 100x: hung 1.5 s it came back, hung 2 s it
    could not be brought back within its input bound, so a slow restart made it diverge.)"""
    sc = load_scenario("paper-emu-nonsymmetric", ["duration_s=40", "faults.fallback=coast",
                                                   "controller.max_plan_age_steps=4"])
    run_id = unique_run_id("agentdies")
    out = tmp_path / "run.mcap"

    def kill_agent_1():
        pid = wait_for_node(run_id, "agent/1")[0]
        while not out.exists() or out.stat().st_size < 800_000:  # a few seconds into the run
            time.sleep(0.02)
        # it hangs for a second first: a restart forked warm is back within steps, before
        # its partners would count its plan stale
        os.kill(pid, signal.SIGSTOP)
        time.sleep(1.0)
        os.kill(pid, signal.SIGKILL)

    t = threading.Thread(target=kill_agent_1)
    t.start()
    s = emulate(sc, clock="realtime", out=out, run_id=run_id, timeout=30, restart=1)
    t.join()
    assert s.reason == "completed" and s.restarts == {"agent/1": 1}
    msgs = list(read_log(out))
    plan_steps = sorted(lm.msg.header.step for lm in msgs if lm.topic.endswith("/vehicle/1/plan"))
    gaps = [b - a for a, b in zip(plan_steps, plan_steps[1:]) if b - a > 1]
    assert len(gaps) == 1 and gaps[0] > 5, gaps  # one gap: the restart
    seqs = [lm.msg.header.seq for lm in msgs if lm.topic.endswith("/vehicle/1/plan")]
    assert seqs == list(range(len(seqs)))  # the restarted agent went on from its predecessor's numbers
    coasting = [lm.msg for lm in msgs if isinstance(lm.msg, PlantState) and lm.msg.vehicle == 1 and lm.msg.fallback]
    assert coasting and all(m.fallback == "coast" and m.u_applied == 0.0 for m in coasting)
    partners = [lm.msg for lm in msgs if isinstance(lm.msg, Plan) and lm.msg.vehicle != 1]
    dropped = sorted({p.header.step for p in partners if p.left_out == [1]})  # bargained without the dead agent
    assert dropped and all(p.left_out == [] for p in partners if p.header.step > dropped[-1] + 1)
    after = [lm.msg for lm in msgs if lm.topic.endswith("/vehicle/1/plan") and lm.msg.header.step > plan_steps[-1] - 50]
    assert any(p.status == "agreed" for p in after)  # it bargains again
    from coopcruise.tools.metrics import compute_metrics
    from coopcruise.tools.runlog import load_run

    assert compute_metrics(load_run(out))["synchronized"] is True


@pytest.mark.procs
@pytest.mark.slow
def test_lockstep_goes_on_without_a_dead_agent_until_its_vehicle_is_uncontrolled(tmp_path, monkeypatch):
    """Agent 2 exits as window 30 begins (COOPCRUISE_EXIT_AT, as if killed) and, restarted,
    exits again as its first window back begins: with its one restart spent, the plant
    declares it dead once its window has waited faults.lockstep_dead_s, logs it on the tick
    and in run/end, applies its fallback, and the run goes on without it; once the
    fallback has lasted longer than faults.uncontrolled_s (10 s, the default: 101
    periods), the run ends `uncontrolled`, never `completed` in silence. The paper's
    vehicles are open-loop unstable, so without its controller vehicle 2 drifts off: the
    divergence bound is lifted, and the run goes on past the collisions."""
    monkeypatch.setenv("COOPCRUISE_EXIT_AT", "agent/2@30,agent/2@31")
    sc = load_scenario("paper-emu-nonsymmetric", ["duration_s=60", "divergence_bound=1e300", "faults.lockstep_dead_s=2",
                                                   "faults.fallback=coast", "faults.on_collision=continue"])
    out = tmp_path / "run.mcap"
    s = emulate(sc, clock="lockstep", out=out, run_id=unique_run_id("lockstepdeath"), timeout=30, restart=1)
    from coopcruise.bus.wire.messages import RunEnd

    msgs = list(read_log(out))
    lost = [lm.msg for lm in msgs if isinstance(lm.msg, Tick) and lm.msg.lost]
    assert [(t.header.step, t.lost) for t in lost] == [(30, [2]), (31, [2])]  # back for 31, and dead in it
    end = next(lm.msg for lm in msgs if isinstance(lm.msg, RunEnd))
    assert s.reason == end.reason == "uncontrolled" and end.lost == [2] and s.restarts == {"agent/2": 1}
    coasting = [lm.msg for lm in msgs if isinstance(lm.msg, PlantState) and lm.msg.vehicle == 2 and lm.msg.fallback]
    assert coasting and all(m.fallback == "coast" for m in coasting)
    first = min(m.header.step for m in coasting)  # the state after its first period on the fallback
    assert first > 31 and end.steps == s.steps == first + 100
    assert [lm.msg.uncontrolled for lm in msgs if isinstance(lm.msg, Tick) and lm.msg.uncontrolled] == [[2]]


@pytest.mark.procs
@pytest.mark.slow
def test_a_restarted_lockstep_agent_is_back_at_the_next_window_and_the_run_repeats(tmp_path, monkeypatch):
    """Agent 1 exits as window 30 begins (COOPCRUISE_EXIT_AT, as if killed) and `--restart 1`
    starts it again. The plant goes on without it for window 30 alone: the tick says so, and
    vehicle 1 keeps its last input (late). It is back for window 31 with its predecessor's
    memory (every decision replays, its first after the restart included) and sequence
    numbers; the run completes with no vehicle lost. A second run killed at the same
    window has the same numbers, message for message."""
    from digest_runs import digest

    from coopcruise.bus.wire.messages import RunEnd
    from coopcruise.tools.replay import check

    monkeypatch.setenv("COOPCRUISE_EXIT_AT", "agent/1@30")
    sc = load_scenario("paper-emu-nonsymmetric", ["duration_s=6", "faults.lockstep_dead_s=5"])
    digests = []
    for n in range(2):
        out = tmp_path / f"run{n}.mcap"
        run_id = unique_run_id("rejoin")
        s = emulate(sc, clock="lockstep", out=out, run_id=run_id, timeout=30, restart=1)
        assert s.reason == "completed" and s.restarts == {"agent/1": 1}
        msgs = list(read_log(out))
        ticks = [(m.msg.header.step, m.msg.late, m.msg.lost) for m in msgs
                 if isinstance(m.msg, Tick) and (m.msg.late or m.msg.lost)]
        assert ticks == [(30, [1], [1])]
        plans = [m.msg for m in msgs if isinstance(m.msg, Plan) and m.msg.vehicle == 1]
        assert [p.header.step for p in plans] == [*range(30), *range(31, 60)]
        assert [p.header.seq for p in plans] == list(range(59))
        assert next(m.msg for m in msgs if isinstance(m.msg, RunEnd)).lost == []
        assert check(sc, run_id, msgs).reproduced
        digests.append(digest(out))
    assert digests[0] == digests[1]


@pytest.mark.procs
@pytest.mark.slow
def test_a_node_refusing_its_input_is_not_launched_again(tmp_path):
    """A keys folder without the plant's credentials: the plant exits with status 2 at
    once, and the launcher says so after one attempt, not three."""
    from coopcruise.bus.zenoh.access import roles, write_keys

    keys = write_keys(tmp_path / "keys", roles(4))
    (keys / "plant.json").unlink()
    sc = load_scenario("paper-emu-nonsymmetric", ["duration_s=2"])
    out = tmp_path / "run.mcap"
    with pytest.raises(EmulationError, match=r"plant exited with status 2: .*no credentials for plant") as err:
        emulate(sc, clock="lockstep", out=out, timeout=20, keys=keys)
    assert "attempts" not in str(err.value) and "logs in" not in str(err.value)  # (the command says where)
    assert err.value.logs == out.with_suffix(".logs") / "attempt-1"
    assert (out.with_suffix(".logs") / "attempt-1").is_dir() and not (out.with_suffix(".logs") / "attempt-2").exists()


def _kill_recorder_midway(run_id, out, size=250_000):
    """SIGKILL the run's recorder once its file has grown past `size` bytes (some steps in),
    after it hung for half a second: what reached it meanwhile dies with it, so the caches
    have messages to give back even when the restart (forked warm) is quick."""
    pid = wait_for_node(run_id, "recorder")[0]
    deadline = time.monotonic() + 60
    while (not out.exists() or out.stat().st_size < size) and time.monotonic() < deadline:
        time.sleep(0.02)
    os.kill(pid, signal.SIGSTOP)
    time.sleep(0.5)
    os.kill(pid, signal.SIGKILL)


def _run_killing_the_recorder(tmp_path, clock, *overrides):
    """A run of paper-emu-nonsymmetric with --restart 1 whose recorder is SIGKILLed some
    steps in; it completes with the recorder restarted once. Returns the log's path."""
    sc = load_scenario("paper-emu-nonsymmetric", list(overrides))
    run_id, out = unique_run_id("recorderdies" + clock), tmp_path / "run.mcap"
    t = threading.Thread(target=_kill_recorder_midway, args=(run_id, out))
    t.start()
    s = emulate(sc, clock=clock, out=out, run_id=run_id, timeout=30, restart=1)
    t.join()
    assert s.reason == "completed" and s.restarts == {"recorder": 1}
    assert s.run_data().x.shape[0] == sc.n_steps + 1  # the summary's run is read from every segment
    from mcap.reader import make_reader

    from coopcruise.bus.log.recorder import segments

    for f in segments(out):  # the killed recorder's file too: the restarted one finished it
        with f.open("rb") as stream:
            assert make_reader(stream).get_summary() is not None, f
    return out


def _every_message_once(out):
    """The run's segments read as one: every topic a node said it sent (its bye) holds
    exactly the seqs 0..last, each once; and neither segment alone does. (A node's first
    hellos go out before its links exist, so a hello topic may start later: from its
    first recorded hello on, none is missing.)"""
    from coopcruise.bus.wire.messages import Bye
    from coopcruise.bus.log.recorder import segments
    from coopcruise.tools.runlog import read_run

    files = segments(out)
    assert len(files) == 2 and files[1].name == "run.seg1.mcap"
    msgs, _meta, _sc = read_run(out)
    byes = [m.msg for m in msgs if isinstance(m.msg, Bye)]
    assert {b.header.sender for b in byes} >= {"coordinator", "plant", "agent/0", "agent/3"}
    by_topic: dict[str, list[int]] = {}
    for m in msgs:
        by_topic.setdefault(m.topic, []).append(m.msg.header.seq)
    expected = {t: s for b in byes for t, s in b.sent.items()}
    for topic, last in expected.items():
        if topic.endswith("/clock/go"):  # lockstep's windows ride on the states; only the last is a message
            assert by_topic[topic] == [last]
            continue
        first = min(by_topic[topic]) if topic.endswith("/hello") else 0
        assert sorted(by_topic[topic]) == list(range(first, last + 1)), topic
    per_file = [{(m.topic, m.msg.header.seq) for m in read_log(f, on_truncated=lambda d: None)} for f in files]
    assert per_file[0] and per_file[1] and not per_file[0] & per_file[1]  # the segments hold each message once
    total = sum(len(by_topic[t]) for t in expected)
    assert all(len({k for k in got if k[0] in expected}) < total for got in per_file)
    return msgs


@pytest.mark.procs
@pytest.mark.slow
def test_a_killed_recorder_is_restarted_and_its_segments_hold_every_message_realtime(tmp_path):
    """The recorder SIGKILLed mid-run (its file torn, its last chunk never written) with
    --restart 1: the run goes on, the restarted recorder continues into run.seg1.mcap
    from the publishers' caches (zenoh.ext), and the two segments together hold every
    message every node sent, once: those the dead recorder had not written, those sent
    while no recorder was up, and the rest. metrics reads them as one run."""
    out = _run_killing_the_recorder(tmp_path, "realtime", "duration_s=20")
    msgs = _every_message_once(out)
    recovered = [m for m in msgs if m.log_time_ns == m.publish_time_ns and isinstance(m.msg, PlantState)]
    assert recovered  # logged at their send time: they came from a cache, not the live stream
    from coopcruise.tools.metrics import compute_metrics
    from coopcruise.tools.runlog import load_run

    assert compute_metrics(load_run(out))["synchronized"] is True


@pytest.mark.procs
@pytest.mark.slow
def test_a_killed_recorder_in_lockstep_loses_nothing_and_the_run_equals_simulate(tmp_path):
    """The same in lockstep: the merged segments are the very run simulate gives. With v2v
    delay, so that the agents' network events ride on their commands (and a restarted
    recorder must find them in the commands' caches)."""
    from runs import run_log, same_run

    net = ("network.v2v.delay_ms=100", "network.v2v.jitter_ms=20")
    out = _run_killing_the_recorder(tmp_path, "lockstep", "duration_s=30", *net)
    _every_message_once(out)
    same_run(run_log("paper-emu-nonsymmetric", "duration_s=30", *net), out)


def test_plans_and_states_overtaken_by_newer_ones_are_counted_as_the_network_reordered_them(tmp_path):
    """With jitter larger than the period, the network reorders messages: every plan that
    arrives after a newer one of its sender is counted as stale, exactly as many as the
    logged deliveries (send time plus the model's draw) put behind a newer one."""
    from coopcruise.bus.wire.messages import STALE_PLAN
    from coopcruise.bus.wire.messages import NetEvent

    sc = load_scenario("paper-emu-nonsymmetric", ["duration_s=8", "network.v2v.delay_ms=150",
                                                   "network.v2v.jitter_ms=140", "network.v2v.loss=0.1"])
    agents = {}
    log = tmp_path / "r.mcap"
    with McapRecorder.to_path(log) as rec:
        simulate(sc, rec.write, agent_hook=lambda a: agents.setdefault(a.i, a))
    events = [lm.msg for lm in read_log(log) if isinstance(lm.msg, NetEvent) and lm.msg.topic.endswith("/plan")
              and not lm.msg.dropped]
    expected: dict[int, int] = {}
    for (recv, sender) in {(e.receiver, e.msg_sender) for e in events}:
        got = sorted((e.header.t + e.delay_ms / 1e3, e.header.step) for e in events
                     if e.receiver == recv and e.msg_sender == sender)
        newest, stale = -1, 0
        for _at, step in got:
            stale += step < newest
            newest = max(newest, step)
        i = int(recv.rsplit("/", 1)[1])
        expected[i] = expected.get(i, 0) + stale
    assert sum(expected.values()) > 10  # the grid does reorder
    for i, a in agents.items():
        assert a.ignored.get(STALE_PLAN, 0) == expected.get(i, 0)
