"""The leader's manoeuvres (sine, brake, trace), the named topologies and the safety
figures, against their definitions: the reference's position is the integral of its speed
(checked by quadrature), a topology's edges are the ones its name says (written out here),
a platoon in formation has the headway spacing / speed."""

import numpy as np
import pytest
from scipy.integrate import quad

from coopcruise.bus.log.recorder import McapRecorder, read_log
from coopcruise.bus.wire.messages import PlantState
from coopcruise.scenarios.load import ScenarioError, load_scenario
from coopcruise.scenarios.reference import reference
from coopcruise.tools.metrics import compute_metrics
from coopcruise.tools.runlog import load_run
from coopcruise.tools.simulate import simulate

FREE = '{"a1": 0, "a2": 0, "b1": 1, "x0": [0, 0]}'  # a double integrator in its slot
SINE = ["leader.kind=sine", "leader.profile=[]", "leader.amplitude_mps=2", "leader.frequency_hz=0.3",
        "leader.start_s=1.5"]


def _check_integral(sc, v_ref, times):
    """`s_ref(t)` is the integral of `v_ref` from 0, and `v_ref` is what the manoeuvre says."""
    x = reference(sc, np.asarray(times))
    for t, (s, v) in zip(times, x):
        assert v == pytest.approx(v_ref(t), abs=1e-9)
        assert s == pytest.approx(quad(v_ref, 0, t, limit=200, points=[1.5, 4.0, 10.0])[0], abs=1e-7)


@pytest.mark.parametrize("ramp", [0.0, 1.5])
def test_a_sine_is_its_speed_and_the_integral_of_it(ramp):
    sc = load_scenario("leader-brake", [*SINE, f"leader.ramp_cycles={ramp}"])
    w, tr = 2 * np.pi * 0.3, ramp / 0.3

    def v_ref(t):
        tau = max(0.0, t - 1.5)
        return 2 * min(1.0, tau / tr if tr else 1.0) * np.sin(w * tau)

    _check_integral(sc, v_ref, [0.0, 1.0, 1.5, 2.2, 4.0, 6.6, 13.37, 30.0])


def test_a_brake_decelerates_to_its_target_and_holds_it():
    sc = load_scenario("leader-brake", ["leader.kind=brake", "leader.profile=[]", "leader.decel_mps2=4",
                                        "leader.start_s=4", "leader.target_speed_mps=15"])
    # 25 -> 15 m/s at 4 m/s^2: 2.5 s from t = 4
    _check_integral(sc, lambda t: -4.0 * min(max(t - 4.0, 0.0), 2.5), [0.0, 3.0, 4.0, 5.0, 6.5, 10.0, 20.0])
    stop = load_scenario("leader-brake", ["leader.kind=brake", "leader.profile=[]", "leader.decel_mps2=5"])
    assert reference(stop, np.array([5.0, 9.0]))[:, 1] == pytest.approx([-25.0, -25.0])  # standstill at speed_min


def test_a_trace_is_read_relative_to_its_scenario_and_interpolated(tmp_path):
    (tmp_path / "leader.csv").write_text("t_s,speed_mps\n2,25\n4,21\n7,23\n")
    (tmp_path / "s.toml").write_text(
        'duration_s = 10\n[graph]\ntopology = "pf"\n[leader]\nkind = "trace"\nfile = "leader.csv"\n'
        + "".join('[[vehicles]]\na1 = 0\na2 = 0\nb1 = 1\nx0 = [0, 0]\n' for _ in range(3)))
    sc = load_scenario(str(tmp_path / "s.toml"))
    assert sc.leader.points == ((2.0, 25.0), (4.0, 21.0), (7.0, 23.0))
    _check_integral(sc, lambda t: np.interp(t, [2, 4, 7], [25, 21, 23]) - 25.0, [0.0, 2.0, 3.0, 4.0, 5.5, 7.0, 9.0])


@pytest.mark.parametrize("sets, why", [
    (["leader.kind=brake", "leader.profile=[]", "leader.decel_mps2=40"], "leader.decel_mps2: 40 m/s^2 is beyond the "
     "leader's input bound (|b1| u_max = 30 m/s^2)"),
    (["leader.kind=brake", "leader.profile=[]", "leader.decel_mps2=3", "leader.target_speed_mps=-2"],
     "leader.target_speed_mps"),
    (["leader.kind=brake", "leader.profile=[]", "leader.decel_mps2=3", "leader.duration_s=2",
      "leader.target_speed_mps=20"], "not both"),
    ([*SINE, "leader.amplitude_mps=9"], "leader: reference speed 34 m/s"),
    (["leader.kind=sine", "leader.profile=[]", "leader.amplitude_mps=1"], "positive"),
    (["leader.kind=sine", "leader.amplitude_mps=1", "leader.frequency_hz=1"], "leader.profile: only kind"),
    (["leader.kind=trace", "leader.profile=[]"], "leader.file: a trace needs"),
    (["leader.kind=wobble"], "leader.kind"),
])
def test_a_bad_manoeuvre_is_one_line_saying_which_bound(sets, why):
    with pytest.raises(ScenarioError) as exn:
        load_scenario("leader-brake", sets)
    assert why in str(exn.value) and "\n" not in str(exn.value)


@pytest.mark.parametrize("topology, edges", [
    ("pf", {(0, 1), (1, 2), (2, 3), (3, 4)}),
    ("plf", {(0, 1), (1, 2), (2, 3), (3, 4), (0, 2), (0, 3), (0, 4)}),
    ("bd", {(0, 1), (1, 0), (1, 2), (2, 1), (2, 3), (3, 2), (3, 4), (4, 3)}),
    ("all", {(j, i) for i in range(5) for j in range(5) if i != j}),
])
def test_a_topology_names_its_edges_for_any_number_of_vehicles(topology, edges, capsys):
    import json

    from coopcruise.tools.cli import main

    sets = [f"graph.topology={topology}", "graph.edges=[]", "vehicles=[" + ",".join([FREE] * 5) + "]"]
    sc = load_scenario("leader-brake", sets)
    assert set(sc.graph.edges) == edges and len(sc.graph.edges) == len(edges)
    assert main(["scenario", "leader-brake", *(a for s in sets for a in ("--set", s))]) == 0
    shown = json.loads(capsys.readouterr().out)["graph"]  # what the log's run/meta holds too
    assert shown["topology"] == topology and {tuple(e) for e in shown["edges"]} == edges


def test_a_topology_with_other_edges_is_refused():
    with pytest.raises(ScenarioError, match="graph.edges: not the edges of topology 'bd'"):
        load_scenario("leader-brake", ["graph.topology=bd"])


def test_a_platoon_in_formation_has_the_headway_of_its_spacing_and_no_input(tmp_path):
    """Double integrators in their slots at the cruise speed with a leader that holds it: the
    headway is spacing / speed = 20 / 25 s throughout, nobody closes in, and no input is
    needed (zero jerk and energy)."""
    sc = load_scenario("leader-brake", ["leader.profile=[]", "duration_s=5"])
    log = tmp_path / "f.mcap"
    with McapRecorder.to_path(log) as rec:
        simulate(sc, rec.write)
    m = compute_metrics(load_run(log))
    assert m["time_headway_min_s"] == pytest.approx(0.8)
    assert m["ttc_min_s"] is None and m["collided"] is False and m["collisions"] == []
    assert m["jerk_rms"] == 0.0 and m["input_energy"] == 0.0


def test_a_collision_says_who_and_when_and_the_time_to_collision_is_from_the_states(tmp_path):
    """Vehicle 2 starts 22 m ahead of its slot, 20 m behind vehicle 1's: its gap is 20 - 22 =
    -2 m at t = 0, a collision; the smallest time to collision is read from the logged states
    here (gap over closing speed)."""
    sc = load_scenario("leader-brake", ["vehicles.2.x0=[22, 0]", "vehicles.3.x0=[0, 3]", "duration_s=6",
                                        "faults.on_collision=continue"])
    log = tmp_path / "c.mcap"
    with McapRecorder.to_path(log) as rec:
        simulate(sc, rec.write)
    m = compute_metrics(load_run(log))
    assert m["collided"] is True
    assert m["collisions"][0] == {"vehicle": 2, "t": 0.0, "gap_m": pytest.approx(-2.0)}
    states: dict[int, dict[int, PlantState]] = {}
    for lm in read_log(log):
        if isinstance(lm.msg, PlantState):
            states.setdefault(lm.msg.header.step, {})[lm.msg.vehicle] = lm.msg
    ttc = [st[i].gap / (st[i].speed - st[i - 1].speed) for st in states.values() for i in range(1, 4)
           if st[i].gap > 0 and st[i].speed > st[i - 1].speed]
    assert m["ttc_min_s"] == pytest.approx(min(ttc))


@pytest.mark.parametrize("preset", ["plexe-sinusoidal", "plexe-brake"])
def test_plexes_manoeuvres_are_presets_of_eight_double_integrators(preset):
    sc = load_scenario(preset)
    assert sc.n_vehicles == 8 and all((v.a1, v.a2) == (0.0, 0.0) for v in sc.vehicles)
    assert sc.cruise_speed == pytest.approx(100 / 3.6, abs=0.01) and set(sc.graph.edges) == {(i - 1, i) for i in range(1, 8)}
    if preset == "plexe-sinusoidal":  # 100 km/h +- 10 km/h at 0.2 Hz
        assert (sc.leader.kind, sc.leader.frequency_hz) == ("sine", 0.2)
        assert sc.leader.amplitude_mps == pytest.approx(10 / 3.6, abs=0.01)
    else:
        assert sc.leader.kind == "brake" and reference(sc, np.array([29.0]))[0, 1] == pytest.approx(-sc.cruise_speed)


def test_an_emergency_brake_to_a_standstill_needs_no_fallback(tmp_path):
    """Plexe's brake under the decentralized MPC: every vehicle comes to rest at its speed
    bound (a degenerate vertex of its QP), and every decision is certified optimal, none a
    fallback; nobody collides."""
    sc = load_scenario("plexe-brake", ["controller.kind=decentralized", "duration_s=20"])
    log = tmp_path / "brake.mcap"
    with McapRecorder.to_path(log) as rec:
        simulate(sc, rec.write)
    run = load_run(log)
    m = compute_metrics(run)
    assert np.nanmin(run.speed[-20:]) == 0.0  # at rest, at its bound
    assert m["fallback_steps"] == 0 and m["certified_optimal_steps"] == sc.n_vehicles * sc.n_steps
    assert not m["collided"] and m["min_gap_m"] > 0


def _ticks_and_end(log):
    from coopcruise.bus.wire.messages import RunEnd, Tick

    msgs = [lm.msg for lm in read_log(log)]
    return [m for m in msgs if isinstance(m, Tick)], next(m for m in msgs if isinstance(m, RunEnd))


def test_a_collision_ends_the_run_when_it_happens_saying_who_and_when(tmp_path, capsys):
    """Vehicle 3 starts 8 m/s faster than its slot, 20 m behind vehicle 2: it closes in
    before its controller can stop it, and the run ends at the first state whose gap is
    at most the scenario's safety distance (5 m), with the exit status 1."""
    from coopcruise.tools.cli import main

    log = tmp_path / "hit.mcap"
    sets = ["vehicles.3.x0=[0, 8]", "controller.kind=linear-consensus", "controller.kp=0.01", "controller.kd=0.01",
            "faults.collision_gap_m=5", "duration_s=10"]
    assert main(["simulate", "leader-brake", *(a for s in sets for a in ("--set", s)), "--out", str(log),
                 "--quiet"]) == 1
    said = capsys.readouterr().out
    ticks, end = _ticks_and_end(log)
    states = load_run(log)
    assert end.reason == "collided" and end.steps == len(ticks)
    assert ticks[-1].collided == [3] and all(not t.collided for t in ticks[:-1])
    assert states.gap[-1, 3] <= 5.0 < states.gap[-2, 3]  # the first state within the safety distance
    assert f"vehicle 3 into vehicle 2 at t={end.steps * 0.1:g} s" in end.detail
    m = compute_metrics(states)
    assert m["end_reason"] == "collided" and m["completed"] is False and m["synchronized"] is False
    assert m["collisions"][0]["vehicle"] == 3 and "COLLISION" in said


def test_a_run_told_to_go_on_logs_each_collision_once_and_completes(tmp_path):
    sc = load_scenario("leader-brake", ["vehicles.2.x0=[22, 0]", "duration_s=3", "faults.on_collision=continue"])
    log = tmp_path / "on.mcap"
    with McapRecorder.to_path(log) as rec:
        simulate(sc, rec.write)
    ticks, end = _ticks_and_end(log)
    assert end.reason == "completed" and [t.collided for t in ticks if t.collided] == [[2]]
    assert ticks[0].collided == [2]  # in collision from the start: logged on the first tick


def test_a_platoon_that_starts_in_a_collision_ends_at_once():
    from coopcruise.bus.wire.messages import RunEnd

    got = []
    sc = load_scenario("leader-brake", ["vehicles.2.x0=[22, 0]"])
    summary = simulate(sc, lambda topic, msg: got.append(msg))
    assert summary.reason == "collided" and summary.steps == 0
    end = next(m for m in got if isinstance(m, RunEnd))
    assert "vehicle 2 into vehicle 1 at t=0 s (gap -2 m)" == end.detail
