"""String stability as CACC work measures it: the leader's reference profile, the
`leader-brake` preset, and the spacing-error norms and their ratios along the string."""

import json
import subprocess
import sys

import numpy as np
import pytest

from coopcruise.scenarios.instants import step_instant
from coopcruise.bus.wire.messages import Header, RunEnd, RunMeta
from coopcruise.bus.log.recorder import McapRecorder
from coopcruise.scenarios.load import ScenarioError, load_scenario
from coopcruise.scenarios.reference import horizon_reference, reference
from coopcruise.tools.emulate import emulate
from coopcruise.tools.metrics import compute_metrics, spacing_errors, string_stability
from coopcruise.tools.rundata import RunData, net_events
from coopcruise.tools.runlog import load_run
from coopcruise.tools.simulate import simulate

from runs import same_run


# -- the reference profile ------------------------------------------------------------

def test_leader_brake_reference_ramps_down_5_mps_over_2_s_and_holds():
    sc = load_scenario("leader-brake")
    assert sc.cruise_speed == 25.0 and all(v.x0 == (0.0, 0.0) for v in sc.vehicles)
    x = reference(sc, np.array([0.0, 5.0, 9.95, 10.0, 11.0, 12.0, 13.0, 20.0, 40.0]))
    assert x[:4].tolist() == [[0.0, 0.0]] * 4  # the cruise slot until the brake
    assert x[4].tolist() == [-1.25, -2.5]  # halfway down the ramp; s = int_10^11 -2.5 (t - 10) dt
    assert x[5].tolist() == [-5.0, -5.0]
    assert x[6:, 1].tolist() == [-5.0] * 3  # cruise - 5 m/s from 12 s on
    assert x[6:, 0].tolist() == [-10.0, -45.0, -145.0]  # s(12) - 5 (t - 12)
    assert reference(sc, 11.0).tolist() == [-1.25, -2.5]  # a scalar time gives one state


def test_the_position_reference_is_the_integral_of_the_speed_reference():
    sc = load_scenario("leader-brake")
    t = np.linspace(0.0, 40.0, 400_001)
    x = reference(sc, t)
    integral = np.concatenate(([0.0], np.cumsum(0.5 * (x[1:, 1] + x[:-1, 1]) * np.diff(t))))
    assert np.max(np.abs(x[:, 0] - integral)) < 1e-6
    k, Np = 95, sc.controller.Np  # the horizon straddles the ramp
    steps = np.array([step_instant(k + 1 + j, sc.dt) for j in range(Np)])  # the horizon's instants
    assert np.array_equal(horizon_reference(sc, k, Np), reference(sc, steps))


def test_a_step_profile_holds_each_value_until_the_next_breakpoint():
    sc = load_scenario("leader-brake", ["leader.interpolation=step", "leader.profile=[[1,2],[3,-1]]"])
    x = reference(sc, np.array([0.5, 1.0, 2.0, 3.0, 4.0]))
    assert x[:, 1].tolist() == [0.0, 2.0, 2.0, -1.0, -1.0]
    assert x[:, 0].tolist() == [0.0, 0.0, 2.0, 4.0, 3.0]
    assert reference(load_scenario("paper-emu-nonsymmetric"), np.arange(3.0)).tolist() == [[0.0, 0.0]] * 3


@pytest.mark.parametrize("override,why", [
    ("leader.profile=[[12,-5],[10,0]]", "leader.profile: breakpoint times must be strictly increasing"),
    ("leader.profile=[[10,0],[10,-5]]", "leader.profile: breakpoint times must be strictly increasing"),
    ("leader.profile=[[-1,0]]", "leader.profile: breakpoint 0 is at a negative time"),
    ("leader.profile=[[10,-30]]", "leader.profile: reference speed -5 m/s at 10 s lies outside"),
    ("leader.profile=[[10,8]]", "leader.profile: reference speed 33 m/s at 10 s lies outside"),
    ("leader.profile=[[10]]", "leader.profile.0"),
    ("leader.interpolation=cubic", "leader.interpolation"),
])
def test_bad_profiles_are_one_line_naming_the_field(override, why):
    with pytest.raises(ScenarioError) as e:
        load_scenario("leader-brake", [override])
    msg = str(e.value)
    assert msg.startswith("preset:leader-brake: ") and why in msg and "\n" not in msg


# -- the metrics on runs built by hand --------------------------------------------------

def _run(sc, s, end="completed"):
    """A RunData with positions `s` (T, N) in the state's units and speeds their
    differences; `end=None` is a run without run/end (interrupted)."""
    T, n = s.shape
    x = np.stack([s, np.gradient(s, sc.dt, axis=0)], axis=2)
    gap = np.full((T, n), np.nan)
    gap[:, 1:] = s[:, :-1] - s[:, 1:] + sc.spacing_m
    nan = np.full((T - 1, n), np.nan)
    blank = np.full((T - 1, n), "", dtype=object)
    head = Header(run_id="hand", sender="test", seq=0, step=0, t=0.0)
    meta = RunMeta(header=head, scenario=sc.model_dump(), seed=0, engine="simulate", clock="virtual", version="0")
    return RunData(
        path="hand", meta=meta, scenario=sc, t=np.arange(T) * sc.dt, x=x, speed=sc.cruise_speed + x[:, :, 1],
        gap=gap, on_fallback=np.zeros((T, n), dtype=bool), plan_t=np.arange(T - 1) * sc.dt, u=nan, psi=nan, beta=nan, status=blank, solve_ms=nan,
        certificate=blank, kkt_residual=nan, late=0,
        end=None if end is None else RunEnd(header=head, reason=end, steps=T - 1),
        tick_error_ms=np.zeros(0), latency_ms=np.zeros(0), net=net_events([]), rejected={},
    )


def _chain(sc, errors):
    """Positions from spacing errors (T, N): s_0 = s_ref - e_0, s_i = s_{i-1} - e_i."""
    s = np.empty_like(errors)
    s[:, 0] = reference(sc, np.arange(len(errors)) * sc.dt)[:, 0] - errors[:, 0]
    for i in range(1, errors.shape[1]):
        s[:, i] = s[:, i - 1] - errors[:, i]
    return s


BUMP = np.array([0.0, 1.0, 2.0, 4.0, -2.0, 1.0, 0.0])  # peak 4, sum of squares 26


def test_norms_and_ratios_on_a_chain_with_known_errors():
    sc = load_scenario("paper-emu-nonsymmetric")
    e = np.zeros((40, 4))
    e[5:12, 0] = 0.25 * BUMP  # the leader against its reference (x_ref = 0)
    e[10:17, 1] = BUMP
    e[12:19, 2] = 0.5 * BUMP
    e[14:21, 3] = 0.25 * BUMP
    run = _run(sc, _chain(sc, e))
    assert np.allclose(spacing_errors(run), e, atol=1e-15)
    assert np.allclose(spacing_errors(run)[:, 1:], run.gap[:, 1:] - sc.spacing_m, atol=1e-12)
    ss = string_stability(run)
    assert ss.peak == pytest.approx([1.0, 4.0, 2.0, 1.0], abs=1e-15)
    assert ss.l2 == pytest.approx(np.sqrt(0.1 * 26) * np.array([0.25, 1.0, 0.5, 0.25]), rel=1e-12)
    assert ss.gain_peak[:2] == (None, None) and ss.gain_l2[:2] == (None, None)  # no ratio to the leader
    assert ss.gain_peak[2:] == pytest.approx([0.5, 0.5], rel=1e-12)
    assert ss.gain_l2[2:] == pytest.approx([0.5, 0.5], rel=1e-12)
    m = compute_metrics(run)
    assert m["string_stable"] is True
    assert m["string_gain_peak_max"] == pytest.approx(0.5) and m["string_gain_l2_max"] == pytest.approx(0.5)
    assert m["spacing_error_peak_m"] == pytest.approx([1.0, 4.0, 2.0, 1.0])
    assert m["string_gain_l2"][:2] == [None, None]
    json.dumps(m, allow_nan=False)  # the figures are plain JSON


def test_the_leaders_error_is_measured_against_its_moving_reference():
    sc = load_scenario("leader-brake")
    e = np.zeros((200, 4))
    e[100:107, 0] = BUMP  # during the brake, the leader 4 m behind its reference at worst
    e[110:117, 1] = 0.5 * BUMP
    e[112:119, 2] = 0.25 * BUMP
    run = _run(sc, _chain(sc, e))
    assert np.allclose(spacing_errors(run), e, atol=1e-12)
    ss = string_stability(run)
    assert ss.peak == pytest.approx([4.0, 2.0, 1.0, 0.0], abs=1e-12)
    assert ss.gain_peak[2] == pytest.approx(0.5) and ss.gain_peak[3] == pytest.approx(0.0, abs=1e-12)
    assert ss.stable is True


def test_a_ratio_of_exactly_one_is_still_string_stable():
    sc = load_scenario("paper-emu-nonsymmetric")
    e = np.zeros((40, 4))
    e[10:17, 1] = BUMP
    e[12:19, 2] = BUMP  # the same error one vehicle on: not amplified
    e[14:21, 3] = BUMP
    ss = string_stability(_run(sc, _chain(sc, e)))
    assert ss.gain_peak[2:] == (1.0, 1.0) and ss.gain_l2[2:] == (1.0, 1.0)
    assert ss.stable is True


def test_a_growing_error_down_the_string_is_not_string_stable():
    sc = load_scenario("paper-emu-nonsymmetric")
    e = np.zeros((40, 4))
    e[10:17, 1] = BUMP
    e[12:19, 2] = 0.5 * BUMP
    e[14:21, 3] = BUMP  # vehicle 3 doubles vehicle 2's error
    m = compute_metrics(_run(sc, _chain(sc, e)))
    assert m["string_stable"] is False
    assert m["string_gain_peak"][2:] == pytest.approx([0.5, 2.0])
    assert m["string_gain_peak_max"] == pytest.approx(2.0) and m["string_gain_l2_max"] == pytest.approx(2.0)


def test_a_lower_peak_that_lasts_longer_is_not_string_stable_in_l2():
    sc = load_scenario("paper-emu-nonsymmetric")
    e = np.zeros((60, 4))
    e[10:17, 1] = BUMP
    e[12:19, 2] = 0.5 * BUMP
    e[14:54, 3] = 1.0  # peak 1 <= 2, but sum of squares 40 > 6.5
    ss = string_stability(_run(sc, _chain(sc, e)))
    assert ss.gain_peak[3] == pytest.approx(0.5)
    assert ss.gain_l2[3] == pytest.approx(np.sqrt(40 / 6.5), rel=1e-12) and ss.gain_l2[3] > 1
    assert ss.stable is False and ss.gain_l2_max == ss.gain_l2[3]


def test_an_error_behind_a_predecessor_without_one_is_not_string_stable():
    sc = load_scenario("paper-emu-nonsymmetric")
    e = np.zeros((40, 4))
    e[10:17, 1] = BUMP
    e[14:21, 3] = 0.25 * BUMP  # vehicle 2 keeps its gap exactly; vehicle 3 does not
    ss = string_stability(_run(sc, _chain(sc, e)))
    assert ss.gain_peak[2] == pytest.approx(0.0) and ss.gain_peak[3] is None  # 1 / 0: undefined
    assert ss.stable is False


def test_no_verdict_on_an_interrupted_run_or_a_string_of_two():
    sc = load_scenario("paper-emu-nonsymmetric")
    e = np.zeros((40, 4))
    e[10:17, 1] = BUMP
    e[12:19, 2] = 2 * BUMP
    m = compute_metrics(_run(sc, _chain(sc, e), end=None))
    assert m["string_stable"] is None and m["string_gain_peak_max"] == pytest.approx(2.0)
    two = load_scenario("paper-emu-nonsymmetric", ["vehicles=[{\"a1\":0,\"a2\":0,\"b1\":1,\"x0\":[0,0]},"
                                                   "{\"a1\":0,\"a2\":0,\"b1\":1,\"x0\":[0,0]}]",
                                                   "graph.edges=[[0,1]]"])
    m = compute_metrics(_run(two, _chain(two, e[:, :2])))
    assert m["string_stable"] is None and m["string_gain_l2_max"] is None
    assert m["spacing_error_peak_m"] == pytest.approx([0.0, 4.0])


def test_a_run_that_never_leaves_its_formation_is_synchronized():
    sc = load_scenario("paper-emu-nonsymmetric")
    m = compute_metrics(_run(sc, np.zeros((40, 4))))
    assert m["synchronized"] is True and m["sync_error_peak"] == 0.0
    assert m["string_stable"] is True and m["string_gain_l2_max"] is None  # 0 / 0 everywhere


# -- whole runs of leader-brake ----------------------------------------------------------

@pytest.fixture(scope="module")
def brake_log(tmp_path_factory):
    path = tmp_path_factory.mktemp("leader-brake") / "bargaining.mcap"
    with McapRecorder.to_path(path) as rec:
        simulate(load_scenario("leader-brake"), rec.write)
    return path


@pytest.mark.procs
@pytest.mark.slow
def test_leader_brake_synchronizes_after_the_brake_and_is_string_stable(brake_log):
    run = load_run(brake_log)
    m = compute_metrics(run)
    assert m["completed"] and m["synchronized"] is True and m["sync_error_initial"] == 0.0
    assert 12.0 < m["agreement_time_s"] < 25.0  # agreed again after the brake
    assert m["min_gap_m"] > 19.0  # a 5 m/s brake costs well under a metre of a 20 m gap
    late = run.t >= 30.0
    assert np.max(np.abs(run.speed[late] - 20.0)) < 0.01  # the whole platoon at cruise - 5 m/s
    e = spacing_errors(run)
    assert np.max(np.abs(e[late])) < run.scenario.controller.agreement_delta
    assert np.allclose(e[:, 1:], run.gap[:, 1:] - run.scenario.spacing_m, atol=1e-9)  # the plant's gap
    assert np.max(np.abs(e[run.t < 6.0])) == 0.0  # in formation until the brake enters the horizon
    assert m["string_stable"] is True and m["string_gain_l2_max"] < 1.0 and m["string_gain_peak_max"] < 1.0
    assert all(p > 0.01 for p in m["spacing_error_peak_m"][1:])  # the brake did reach every follower


@pytest.mark.procs
@pytest.mark.slow
def test_a_plan_carried_on_at_constant_speed_leaves_no_standing_spacing_error(brake_log, tmp_path):
    """SPEC §2: holding a shifted plan's last state predicts a vehicle with a speed
    deviation to stop at the horizon's end, and behind the brake it left a standing spacing
    error of about 7 mm; carried on at constant speed (the default) it leaves none."""
    held = tmp_path / "hold.mcap"
    with McapRecorder.to_path(held) as rec:
        simulate(load_scenario("leader-brake", ["controller.plan_tail=hold"]), rec.write)
    standing = {}
    for name, path in (("constant_speed", brake_log), ("hold", held)):
        run = load_run(path)
        assert run.scenario.controller.plan_tail == name
        standing[name] = np.max(np.abs(spacing_errors(run)[run.t >= 35.0][:, 1:]))  # the last 5 s
    assert standing["hold"] > 3e-3  # millimetres behind the leader, to the end
    assert standing["constant_speed"] < 1e-6


@pytest.mark.procs
@pytest.mark.slow
def test_predecessor_following_without_preview_is_not_string_stable(tmp_path):
    """The linear consensus law feeds back on the predecessor's measured state only: the
    brake's spacing error grows down the string, which the figures must show."""
    path = tmp_path / "linear-consensus.mcap"
    with McapRecorder.to_path(path) as rec:
        simulate(load_scenario("leader-brake", ["controller.kind=linear-consensus"]), rec.write)
    m = compute_metrics(load_run(path))
    assert m["synchronized"] is True and m["string_stable"] is False
    assert m["string_gain_l2_max"] > 1.0
    peaks = m["spacing_error_peak_m"]
    assert peaks[1] < peaks[2] < peaks[3]


@pytest.mark.procs
@pytest.mark.slow
def test_lockstep_emulation_and_replay_follow_the_same_reference(tmp_path):
    """The reference reaches every engine through one function: over the brake, lockstep
    `emulate` equals `simulate` and `replay --check` reproduces every decision."""
    sc = load_scenario("leader-brake", ["duration_s=14"])
    sim = tmp_path / "simulate.mcap"
    with McapRecorder.to_path(sim) as rec:
        simulate(sc, rec.write)
    emu = tmp_path / "lockstep.mcap"
    s = emulate(sc, clock="lockstep", out=emu, timeout=30)
    assert s.reason == "completed" and s.steps == sc.n_steps
    same_run(sim, emu)
    assert np.nanmin(load_run(emu).speed[-1]) < 21.0  # the brake is in the window compared
    r = subprocess.run([sys.executable, "-m", "coopcruise.tools.cli", "replay", str(sim), "--check", "--json"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    assert rep["reproduced"] and rep["first_diff"] is None and rep["decisions"] == 4 * sc.n_steps
