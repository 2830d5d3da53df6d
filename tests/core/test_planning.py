"""Two-scan puncture planning: timing, geometry, continuity, feasibility and typed errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ppsr_core.errors import (
    DepthBeyondStrokeError,
    InvalidInputError,
    InvalidPlanError,
    PlanningError,
    UnreachableError,
)
from ppsr_core.jsonable import to_jsonable
from ppsr_core.physiology import BreathingModel, HeartbeatModel, MotionPoints
from ppsr_core.planning import (
    MAX_INTERPOLATION_ERROR_RAD,
    InsertionRamp,
    PlanSpec,
    build_plan,
    carriage_profile,
    plan_spec_from_ct,
)
from ppsr_core.planning.spec import POINT_FIELDS

T = 4.0


@pytest.fixture(scope="module")
def robot():
    from ppsr_core.robot import default_robot

    return default_robot()


@pytest.fixture(scope="module")
def paper_plan(robot):
    return build_plan(PlanSpec.scenario("paper"), robot)


@pytest.fixture(scope="module")
def clinical_plan(robot):
    return build_plan(PlanSpec.scenario("clinical"), robot)


def _idx(plan, t_s: float) -> int:
    i = int(round(t_s * plan.spec.control_rate_hz))
    assert plan.t[i] == pytest.approx(t_s, abs=1e-12)
    return i


# --- insertion ramp -----------------------------------------------------------------------


def test_ramp_is_c2_and_linear_in_the_middle():
    ramp = InsertionRamp(2.0, 8.0, 0.25)
    t = np.arange(0, 10001) / 1000.0
    s, sd, sdd = ramp.evaluate(t)
    assert s[t <= 2.0].max() == 0.0 and s[t >= 8.0].min() == 1.0
    assert np.all(np.diff(s) >= -1e-15)
    np.testing.assert_allclose(np.gradient(s, t)[1:-1], sd[1:-1], atol=1e-5)
    np.testing.assert_allclose(np.gradient(sd, t)[1:-1], sdd[1:-1], atol=2e-3)
    # continuous acceleration: no jump larger than what 1 ms of jerk allows
    assert np.abs(np.diff(sdd)).max() < 0.02
    middle = (t > 2.25 + 1e-9) & (t < 7.75 - 1e-9)
    np.testing.assert_allclose(sd[middle], 1.0 / (6.0 - 0.25), rtol=1e-12)
    assert np.all(sdd[middle] == 0.0)


def test_carriage_profile_derivatives():
    ramp = InsertionRamp(1.0, 3.0, 0.2)
    t = np.arange(0, 4001) / 1000.0
    d = 0.1 + 0.01 * np.sin(2 * t)
    dd = 0.02 * np.cos(2 * t)
    ddd = -0.04 * np.sin(2 * t)
    p, pd, pdd = carriage_profile(ramp, t, 0.03, d, dd, ddd)
    np.testing.assert_allclose(p[-1], 0.03 + d[-1])
    np.testing.assert_allclose(np.gradient(p, t)[1:-1], pd[1:-1], atol=5e-6)
    np.testing.assert_allclose(np.gradient(pd, t)[1:-1], pdd[1:-1], atol=1e-3)


@pytest.mark.parametrize(
    "args", [(-1.0, 2.0, 0.1), (2.0, 2.0, 0.1), (0.0, 1.0, 0.6), (0.0, float("nan"), 0.1)]
)
def test_ramp_rejects_bad_times(args):
    with pytest.raises(InvalidInputError):
        InsertionRamp(*args)


# --- spec validation ----------------------------------------------------------------------


def test_paper_spec_timing():
    spec = PlanSpec.scenario("paper")
    assert spec.period_s == T and spec.cycles == 2 and spec.duration_s == 8.0
    assert spec.trigger_delay_s == 2.0 and spec.delay_samples == 2000
    assert spec.insertion_start_s == 2.0 and spec.insertion_end_s == 8.0
    assert spec.n_samples == 8001 and spec.t_phys_offset_s == 2.0
    np.testing.assert_array_equal(spec.points.skin_marker_expiration, [0.25, 0.26, 0.30])
    np.testing.assert_array_equal(spec.points.focus_inhalation, [0.20, 0.20, 0.10])


@pytest.mark.parametrize("cycles", [3, 0, -2, 1])
def test_bad_cycle_counts(cycles):
    with pytest.raises(InvalidPlanError) as ei:
        PlanSpec.scenario("paper", cycles=cycles)
    assert isinstance(ei.value, PlanningError) and isinstance(ei.value, InvalidInputError)
    assert ei.value.details["field"] == "cycles"


def test_cycles_below_configured_minimum():
    with pytest.raises(InvalidPlanError, match="cycles must be even and >= 4"):
        PlanSpec.scenario("paper", cycles=2, min_cycles=4)
    assert PlanSpec.scenario("paper", cycles=4, min_cycles=4).duration_s == 16.0
    with pytest.raises(InvalidPlanError):
        PlanSpec.scenario("paper", min_cycles=3)
    with pytest.raises(InvalidPlanError):
        PlanSpec.scenario("paper", cycles=2.0)


@pytest.mark.parametrize("period", [0.0, -4.0, float("inf")])
def test_non_positive_period(period):
    with pytest.raises(InvalidInputError):
        PlanSpec.scenario("paper", breathing=BreathingModel(period_s=period))


@pytest.mark.parametrize("standoff", [0.0, -0.01, float("nan"), True])
def test_bad_standoff(standoff):
    with pytest.raises(InvalidPlanError) as ei:
        PlanSpec.scenario("paper", standoff_m=standoff)
    assert ei.value.details["field"] == "standoff_m"


@pytest.mark.parametrize(
    "kwargs",
    [
        {"control_rate_hz": 0.0},
        {"control_rate_hz": 333.3},  # 8 s * 333.3 Hz is not a whole number of samples
        {"trigger_delay_s": -0.5},
        {"trigger_delay_s": 8.0},
        {"insertion_cycles": 2.0},  # from T' = 2 s, 2 cycles end at 10 s > 8 s
        {"insertion_cycles": 0.0},
        {"blend_s": 4.0},
        {"ik_rate_hz": 5000.0},
        {"skin_heartbeat_fraction": 1.5},
        {"q_seed": [0.0] * 6},
        {"name": ""},
    ],
)
def test_bad_spec_fields(kwargs):
    with pytest.raises(InvalidInputError):
        PlanSpec.scenario("paper", **kwargs)


def test_unknown_scenario():
    with pytest.raises(InvalidInputError, match="unknown scenario"):
        PlanSpec.scenario("pig")


def test_replace_keeps_explicit_and_follows_default_timing():
    spec = PlanSpec.scenario("paper")
    longer = spec.replace(cycles=4)
    assert longer.trigger_delay_s == 2.0 and longer.insertion_end_s == 16.0
    slow = spec.replace(breathing=BreathingModel(period_s=5.0))
    assert slow.trigger_delay_s == 2.5 and slow.insertion_end_s == 10.0
    custom = PlanSpec.scenario("paper", trigger_delay_s=1.0, insertion_cycles=1.0)
    moved = custom.replace(cycles=4)
    assert moved.trigger_delay_s == 1.0 and moved.insertion_end_s == 5.0
    with pytest.raises(InvalidPlanError):
        spec.replace(cycles=5)


# --- the paper plan -----------------------------------------------------------------------


def test_plan_shapes_and_read_only(paper_plan):
    p = paper_plan
    n = 8001
    assert p.t.shape == (n,) and p.q_d.shape == (n, 7) and p.qd_d.shape == (n, 7)
    assert p.qdd_d.shape == (n, 7) and p.tip_d.shape == (n, 3) and p.depth_d.shape == (n,)
    assert p.skin_marker.shape == (n, 3) and p.focus.shape == (n, 3)
    np.testing.assert_allclose(np.diff(p.t), 1e-3, atol=1e-12)
    for a in (p.t, p.q_d, p.qd_d, p.qdd_d, p.tip_d, p.skin_marker, p.focus, p.depth_d):
        assert not a.flags.writeable
        assert np.all(np.isfinite(a))
    np.testing.assert_array_equal(p.q_d[:, 6], p.depth_d)


def test_plan_hits_ct_points_at_the_right_instants(paper_plan, robot):
    p = paper_plan
    pts = p.spec.points
    for t_s, phase in ((0.0, "inhalation"), (2.0, "expiration"), (4.0, "inhalation"),
                       (6.0, "expiration"), (8.0, "inhalation")):  # fmt: skip
        i = _idx(p, t_s)
        m2 = getattr(pts, f"skin_marker_{phase}")
        foc = getattr(pts, f"focus_{phase}")
        np.testing.assert_allclose(p.skin_marker[i], m2, atol=1e-12)
        np.testing.assert_allclose(p.focus[i], foc, atol=1e-12)
        # the arm puts the guide standoff before M2, aimed at the focus
        origin, axis = robot.needle_axis(p.q_d[i])
        u = (foc - m2) / np.linalg.norm(foc - m2)
        np.testing.assert_allclose(origin, m2 - p.spec.standoff_m * u, atol=1e-6)
        np.testing.assert_allclose(axis, u, atol=1e-6)


def test_depth_profile(paper_plan):
    p = paper_plan
    k = _idx(p, 2.0)
    assert np.all(p.depth_d[: k + 1] == 0.0) and np.all(p.qd_d[: k + 1, 6] == 0.0)
    assert np.all(p.depth_d[k + 1 :] > 0.0)
    end_depth = np.linalg.norm(p.focus[-1] - p.skin_marker[-1]) + p.spec.standoff_m
    assert p.depth_d[-1] == pytest.approx(end_depth, abs=1e-12)
    np.testing.assert_allclose(p.tip_d[-1], p.focus[-1], atol=1e-6)
    assert p.insertion_start_s == 2.0 and p.insertion_end_s == 8.0


def test_tip_on_needle_axis_at_every_sample(paper_plan, robot):
    p = paper_plan
    rel = p.focus - p.skin_marker
    u = rel / np.linalg.norm(rel, axis=1)[:, None]
    expected = p.skin_marker + (p.depth_d - p.spec.standoff_m)[:, None] * u
    np.testing.assert_allclose(p.tip_d, expected, atol=5e-6)
    # and from the arm's own axis (FK) at a subset of samples
    for i in range(0, p.n_samples, 97):
        origin, axis = robot.needle_axis(p.q_d[i])
        off = p.tip_d[i] - origin
        assert np.linalg.norm(off - (off @ axis) * axis) < 1e-9
        assert off @ axis == pytest.approx(p.depth_d[i], abs=1e-9)


def test_arm_continuous_and_derivatives_consistent(paper_plan):
    p = paper_plan
    dt = p.dt_s
    step = np.abs(np.diff(p.q_d[:, :6], axis=0)).max(axis=0)
    peak_v = np.abs(p.qd_d[:, :6]).max(axis=0)
    assert np.all(step <= peak_v * dt * 1.001 + 1e-12)
    assert step.max() < 3.2 * dt  # no branch flip: at most the joint speed limit per sample
    fd_v = (p.q_d[2:] - p.q_d[:-2]) / (2 * dt)
    fd_a = (p.qd_d[2:] - p.qd_d[:-2]) / (2 * dt)
    np.testing.assert_allclose(fd_v, p.qd_d[1:-1], atol=5e-5)
    np.testing.assert_allclose(fd_a, p.qdd_d[1:-1], atol=5e-3)
    # the arm repeats every period (no heartbeat)
    k = _idx(p, T)
    np.testing.assert_allclose(p.q_d[k:, :6], p.q_d[: p.n_samples - k, :6], atol=1e-12)


def test_interpolation_matches_direct_ik(paper_plan, robot):
    p = paper_plan
    rng = np.random.default_rng(7)
    t = rng.uniform(0.0, p.duration_s, size=5)
    q_sp, _, _ = p.arm_reference(t)
    t_phys = t + p.spec.t_phys_offset_s
    phys = p.spec.physiology()
    for j in range(t.size):
        q_init = np.append(q_sp[j], 0.0)
        q_ik = robot.solve_guide_ik(
            phys.skin_marker(t_phys[j]), phys.focus(t_phys[j]), p.spec.standoff_m, q_init
        )
        assert np.max(np.abs(q_ik[:6] - q_sp[j])) < MAX_INTERPOLATION_ERROR_RAD
    assert p.feasibility["interpolation_error_rad"] < MAX_INTERPOLATION_ERROR_RAD


def test_feasibility_report(paper_plan, robot):
    f = paper_plan.feasibility
    checks = (
        "reachable",
        "joint_limits_ok",
        "joint_speed_ok",
        "joint_acceleration_ok",
        "depth_within_stroke",
        "carriage_speed_ok",
        "carriage_acceleration_ok",
        "interpolation_ok",
    )
    assert f["feasible"] == all(f[c] for c in checks)
    assert paper_plan.feasible is f["feasible"]
    q = paper_plan.q_d
    margin = np.minimum(q[:, :6].min(0) - robot.lower[:6], robot.upper[:6] - q[:, :6].max(0))
    np.testing.assert_allclose(f["joint_limit_margin_rad"], margin)
    np.testing.assert_allclose(f["peak_joint_speed_rad_s"], np.abs(paper_plan.qd_d[:, :6]).max(0))
    assert f["peak_carriage_speed_m_s"] == pytest.approx(np.abs(paper_plan.qd_d[:, 6]).max())
    assert f["carriage_speed_ok"] == (f["peak_carriage_speed_m_s"] <= robot.velocity_limit[6])
    assert f["max_carriage_position_m"] == pytest.approx(paper_plan.depth_d.max())
    assert f["depth_within_stroke"] and f["stroke_m"] == pytest.approx(robot.stroke_m)
    assert f["reachable"] and f["joint_limits_ok"]


def test_summary_and_trajectory(paper_plan):
    s = paper_plan.summary()
    for key in (
        "points_robot_m",
        "depth_range_m",
        "feasible",
        "feasibility",
        "duration_s",
        "cycles",
        "period_s",
        "control_rate_hz",
        "n_samples",
        "standoff_m",
        "insertion_start_s",
        "scenario",
    ):
        assert key in s
    assert "tre_at_focus_mm" not in s
    assert s["scenario"] == "paper" and s["n_samples"] == 8001 and s["cycles"] == 2
    assert s["points_robot_m"]["skin_marker"]["expiration"] == [0.25, 0.26, 0.30]
    assert s["points_robot_m"]["focus"]["inhalation"] == [0.20, 0.20, 0.10]
    d = np.linalg.norm(paper_plan.focus - paper_plan.skin_marker, axis=1)
    assert s["depth_range_m"] == pytest.approx([d.min(), d.max()])
    json.dumps(to_jsonable(s), allow_nan=False)
    tr = paper_plan.trajectory(stride=10)
    assert set(tr) == {"t_s", "q_d", "qd_d", "p_d", "tip_d", "skin_marker", "focus"}
    assert len(tr["t_s"]) == 801 and tr["t_s"][-1] == 8.0
    assert len(paper_plan.trajectory(stride=3)["t_s"]) == 2668  # last sample appended
    assert np.array(tr["q_d"]).shape == (801, 7)
    with pytest.raises(InvalidInputError):
        paper_plan.trajectory(stride=0)


def test_arm_reference_hold_is_periodic(paper_plan):
    q_a, qd_a, _ = paper_plan.arm_reference(np.array([1.234]))
    q_b, qd_b, _ = paper_plan.arm_reference(np.array([1.234 + 3 * T]))
    np.testing.assert_allclose(q_a, q_b, atol=1e-12)
    np.testing.assert_allclose(qd_a, qd_b, atol=1e-12)


def test_with_hold_keeps_the_insertion_and_holds_on_the_focus(paper_plan, robot):
    held = paper_plan.with_hold(2, robot)
    n = paper_plan.n_samples
    assert held.duration_s == 16.0 and held.insertion_end_s == 8.0
    np.testing.assert_allclose(held.q_d[:n], paper_plan.q_d, atol=1e-9)
    np.testing.assert_allclose(held.tip_d[n:], held.focus[n:], atol=5e-6)
    d = np.linalg.norm(held.focus[n:] - held.skin_marker[n:], axis=1)
    np.testing.assert_allclose(held.depth_d[n:], held.spec.standoff_m + d, atol=1e-12)
    with pytest.raises(InvalidInputError):
        paper_plan.with_hold(3, robot)


# --- the clinical plan --------------------------------------------------------------------


def test_clinical_plan(clinical_plan, robot):
    p = clinical_plan
    s = p.summary()
    assert s["cycles"] == 4 and s["duration_s"] == 16.0 and s["n_samples"] == 16001
    assert 0.080 <= s["depth_range_m"][0] <= s["depth_range_m"][1] <= 0.100
    focus_motion = np.ptp(p.focus, axis=0)
    assert 0.014 <= focus_motion[1] <= 0.017  # ~15 mm cranio-caudal
    skin_motion = np.ptp(p.skin_marker, axis=0)
    assert 0.005 <= skin_motion[2] <= 0.008  # ~6 mm anterior-posterior
    assert p.feasible, p.feasibility
    assert s["heartbeat"]["rate_bpm"] == 70.0
    np.testing.assert_allclose(p.tip_d[-1], p.focus[-1], atol=1e-6)
    fd_v = (p.q_d[2:] - p.q_d[:-2]) / (2 * p.dt_s)
    np.testing.assert_allclose(fd_v, p.qd_d[1:-1], atol=5e-5)
    # the heartbeat makes the points (and the arm) not repeat every breathing period
    k = _idx(p, T)
    assert np.abs(p.focus[k:] - p.focus[:-k]).max() > 1e-4
    with pytest.raises(InvalidInputError):
        p.arm_reference(np.array([17.0]))


# --- typed errors -------------------------------------------------------------------------


def test_unreachable_carries_point_and_time(robot):
    pts = MotionPoints(
        skin_marker_expiration=np.array([1.5, 1.5, 0.30]),
        skin_marker_inhalation=np.array([1.5, 1.5, 0.31]),
        focus_expiration=np.array([1.5, 1.5, 0.20]),
        focus_inhalation=np.array([1.5, 1.5, 0.21]),
    )
    with pytest.raises(UnreachableError) as ei:
        build_plan(PlanSpec(points=pts), robot)
    d = ei.value.details
    assert d["reason"] in ("distance", "joint_limit", "singularity", "no_convergence")
    assert d["t_plan_s"] == 0.0 and d["breathing_fraction"] == pytest.approx(1.0)
    np.testing.assert_allclose(d["entry_point_m"], [1.5, 1.5, 0.31])
    assert "t_plan" in ei.value.message


def test_depth_beyond_stroke(robot):
    pts = MotionPoints(
        skin_marker_expiration=np.array([0.25, 0.26, 0.30]),
        skin_marker_inhalation=np.array([0.26, 0.27, 0.29]),
        focus_expiration=np.array([0.25, 0.26, 0.0]),
        focus_inhalation=np.array([0.26, 0.27, -0.01]),
    )
    with pytest.raises(DepthBeyondStrokeError) as ei:
        build_plan(PlanSpec(points=pts), robot)
    assert ei.value.details["required_m"] > ei.value.details["stroke_m"]


def test_focus_on_the_skin_point(robot):
    pts = MotionPoints(
        skin_marker_expiration=np.array([0.25, 0.26, 0.30]),
        skin_marker_inhalation=np.array([0.26, 0.27, 0.29]),
        focus_expiration=np.array([0.25, 0.26, 0.30]),
        focus_inhalation=np.array([0.26, 0.27, 0.20]),
    )
    with pytest.raises(PlanningError, match="no needle axis"):
        build_plan(PlanSpec(points=pts), robot)


# --- CT input -----------------------------------------------------------------------------


def _random_transform(seed: int) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=seed).as_matrix()
    T[:3, 3] = rng.uniform(-0.5, 0.5, 3)
    return T


def _to_ct(points: MotionPoints, T_robot_ct: np.ndarray, scale: float = 1.0) -> MotionPoints:
    T_ct_robot = np.linalg.inv(T_robot_ct)
    return MotionPoints(
        **{
            f: (T_ct_robot[:3, :3] @ getattr(points, f) + T_ct_robot[:3, 3]) * scale
            for f in POINT_FIELDS
        }
    )


def _assert_same_points(a: MotionPoints, b: MotionPoints, atol: float) -> None:
    for f in POINT_FIELDS:
        np.testing.assert_allclose(getattr(a, f), getattr(b, f), atol=atol)


@pytest.mark.parametrize("units,scale", [("m", 1.0), ("mm", 1e3)])
def test_ct_input_with_known_transform(units, scale):
    robot_spec = PlanSpec.scenario("paper")
    T = _random_transform(3)
    ct = _to_ct(robot_spec.points, T, scale)
    spec = plan_spec_from_ct(ct, T_robot_ct=T, units=units, name="ct")
    _assert_same_points(spec.points, robot_spec.points, 1e-12)
    np.testing.assert_allclose(spec.T_robot_ct, T)


def test_ct_input_rejects_bad_transforms():
    ct = PlanSpec.scenario("paper").points
    bad = np.eye(4)
    bad[0, 0] = -1.0  # a reflection
    with pytest.raises(InvalidInputError):
        plan_spec_from_ct(ct, T_robot_ct=bad)
    with pytest.raises(InvalidInputError):
        plan_spec_from_ct(ct, T_robot_ct=np.eye(3))
    with pytest.raises(InvalidInputError):
        plan_spec_from_ct(ct)
    with pytest.raises(InvalidInputError):
        plan_spec_from_ct(ct, T_robot_ct=np.eye(4), units="cm")


def test_ct_input_via_registration_reports_tre(robot):
    from ppsr_core.marker import MARKER_BALLS_M
    from ppsr_core.registration import register

    q = np.array(robot.q_home, dtype=float)
    T_marker_ct = _random_transform(11)
    T_ct_marker = np.linalg.inv(T_marker_ct)
    balls_ct = MARKER_BALLS_M @ T_ct_marker[:3, :3].T + T_ct_marker[:3, 3]
    reg = register(balls_ct[[2, 0, 3, 1]])
    T_robot_ct = robot.T_robot_marker(q) @ T_marker_ct
    robot_spec = PlanSpec.scenario("paper")
    ct = _to_ct(robot_spec.points, T_robot_ct)
    spec = plan_spec_from_ct(
        ct, registration=reg, joint_positions_rad=q[:6], robot=robot, name="reg"
    )
    _assert_same_points(spec.points, robot_spec.points, 1e-9)
    plan = build_plan(spec.replace(control_rate_hz=200.0), robot)
    s = plan.summary()
    expected = max(reg.tre_mm(ct.focus_expiration), reg.tre_mm(ct.focus_inhalation))
    assert s["tre_at_focus_mm"] == pytest.approx(expected)
    assert s["tre_at_focus_mm"] > reg.fle_mm / 2  # ~FLE/sqrt(N) at the centroid, more away
    assert "points_ct_m" in s and "T_robot_ct" in s


def test_heartbeat_spec_fields():
    spec = PlanSpec.scenario("paper", heartbeat=HeartbeatModel.pig(amplitude_mm=0.5))
    phys = spec.physiology()
    assert phys.heartbeat.rate_bpm == 96.0
    assert phys.skin_heartbeat_fraction == spec.skin_heartbeat_fraction


# --- size and range bounds ---------------------------------------------------------------------


def test_plan_length_and_rate_are_bounded():
    from ppsr_core.planning.spec import CONTROL_RATE_RANGE_HZ, MAX_CYCLES, MAX_SAMPLES

    assert (MAX_CYCLES, CONTROL_RATE_RANGE_HZ, MAX_SAMPLES) == (200, (50.0, 10_000.0), 2_000_001)
    assert PlanSpec.scenario("paper", cycles=MAX_CYCLES).n_samples == 800_001
    with pytest.raises(InvalidPlanError, match="cycles must be at most 200, got 202") as ei:
        PlanSpec.scenario("paper", cycles=202)
    assert ei.value.details["max_cycles"] == 200
    with pytest.raises(InvalidPlanError, match=r"cycles must be at most 200, got ~2\^16609"):
        PlanSpec.scenario("paper", cycles=10**5000)  # too many digits to print (or to JSON)
    for rate in (49.9, 10_000.5, 20_000.0, 1e-300):
        with pytest.raises(InvalidPlanError, match=r"control_rate_hz must be in \[50, 10000\]"):
            PlanSpec.scenario("paper", control_rate_hz=rate)
    # Too many samples is said as such (not "cycles must be at most 200"), whatever the cause.
    for kw, shown in (
        ({"cycles": 2 * 10**6}, "8000000001"),
        ({"control_rate_hz": 1e300}, "8e+300"),
        ({"control_rate_hz": 1e308}, "over 1e308"),  # overflows to inf: not printed as such
    ):
        with pytest.raises(InvalidPlanError) as ei:
            PlanSpec.scenario("paper", **kw)
        assert f"the plan would have {shown} control samples" in ei.value.message
        json.dumps(ei.value.to_dict(), allow_nan=False)
    assert PlanSpec.scenario("paper", control_rate_hz=10_000.0).n_samples == 80_001
    # The sample cap binds before the cycle and rate caps do: 200 cycles of 4 s at 2.5 kHz fit
    # exactly, at 5 kHz they do not.
    assert PlanSpec.scenario("paper", cycles=200, control_rate_hz=2500.0).n_samples == MAX_SAMPLES
    with pytest.raises(InvalidPlanError, match="4000001 control samples") as ei:
        PlanSpec.scenario("paper", cycles=200, control_rate_hz=5000.0)
    assert ei.value.details == {
        "field": "cycles",
        "n_samples": 4_000_001,
        "max_samples": MAX_SAMPLES,
    }


def _paper_points(**changes) -> MotionPoints:
    paper = PlanSpec.scenario("paper").points
    return MotionPoints(**{f: changes.get(f, getattr(paper, f)) for f in POINT_FIELDS})


def test_points_beyond_100_m_are_out_of_range():
    from ppsr_core.planning.spec import MAX_COORDINATE_M

    assert MAX_COORDINATE_M == 100.0
    at_limit = _paper_points(focus_inhalation=np.array([0.3, -100.0, 0.1]))
    assert PlanSpec(points=at_limit).points is at_limit  # validated, not planned
    for bad in ([0.3, -100.001, 0.1], [1e300, 0.0, 0.0], [0.0, 0.0, -1.7e308]):
        with pytest.raises(InvalidPlanError, match="points.focus_inhalation is out of range"):
            PlanSpec(points=_paper_points(focus_inhalation=np.array(bad)))
    with pytest.raises(InvalidPlanError) as ei:
        PlanSpec(points=_paper_points(skin_marker_expiration=np.array([0.3, 0.2, 250.0])))
    assert "z = 250 m" in ei.value.message and "wrong units?" in ei.value.message
    assert ei.value.details["axis"] == 2 and ei.value.details["limit"] == 100.0


def test_ct_points_are_bounded_after_unit_conversion():
    paper = PlanSpec.scenario("paper").points
    in_mm = MotionPoints(**{f: getattr(paper, f) * 1e3 for f in POINT_FIELDS})
    spec = plan_spec_from_ct(in_mm, T_robot_ct=np.eye(4), units="mm")  # ~300 mm: accepted
    np.testing.assert_allclose(spec.points.focus_expiration, paper.focus_expiration)
    far = MotionPoints(
        **{f: getattr(in_mm, f) for f in POINT_FIELDS if f != "focus_expiration"},
        focus_expiration=np.array([0.0, 100_500.0, 0.0]),
    )
    with pytest.raises(InvalidPlanError, match="points_ct.focus_expiration is out of range") as ei:
        plan_spec_from_ct(far, T_robot_ct=np.eye(4), units="mm")
    assert "y = 100500 mm" in ei.value.message and ei.value.details["limit"] == 100_000.0
    # CT points in range, mapped by a far translation: the robot-frame points are refused.
    T = np.eye(4)
    T[:3, 3] = [0.0, 0.0, 1e6]
    with pytest.raises(InvalidPlanError, match="points.skin_marker_expiration is out of range"):
        plan_spec_from_ct(paper, T_robot_ct=T)


def test_plan_request_names_the_out_of_range_scan_point():
    from ppsr_core.planning import spec_from_request

    paper = PlanSpec.scenario("paper").points
    scans = {
        phase: {
            "focus": (getattr(paper, f"focus_{phase}") * 1e3).tolist(),
            "skin_marker": (getattr(paper, f"skin_marker_{phase}") * 1e3).tolist(),
        }
        for phase in ("expiration", "inhalation")
    }
    doc = {"frame": "robot", "units": "mm", "scans": scans}
    assert spec_from_request(doc).points.focus_expiration == pytest.approx(paper.focus_expiration)
    doc["units"] = "m"  # millimetres declared as metres: ~300 m
    with pytest.raises(InvalidPlanError, match=r"scans\.expiration\.focus is out of range"):
        spec_from_request(doc)
    doc["units"] = "mm"
    scans["inhalation"]["skin_marker"] = [0.0, 0.0, -2e5]
    with pytest.raises(InvalidPlanError, match=r"scans\.inhalation\.skin_marker .* -200000 mm"):
        spec_from_request(doc)


def test_depth_beyond_stroke_message_stays_short(robot):
    with pytest.raises(DepthBeyondStrokeError) as ei:
        build_plan(PlanSpec.scenario("paper", standoff_m=1e300), robot)
    msg = ei.value.message
    assert "standoff 1e+303 mm" in msg and "stroke is 250.0 mm" in msg, msg
    assert len(msg) < 150 and not any(len(w) > 12 for w in msg.split()), msg
