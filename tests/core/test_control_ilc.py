"""Plant, controllers, fused loop and PD-type ILC (control package), on short horizons."""

from __future__ import annotations

import json
import threading
from dataclasses import dataclass

import numpy as np
import pinocchio as pin
import pytest

from ppsr_core.control.gains import Gains
from ppsr_core.control.ilc import (
    DivergenceGuard,
    IterationRecord,
    ilc_update,
    learn,
    reference_iteration,
)
from ppsr_core.control.kinematics import BatchFrameFK
from ppsr_core.control.plant import Plant, PlantConfig
from ppsr_core.errors import CancelledError, DivergenceError, InvalidInputError
from ppsr_core.robot import default_robot


@dataclass(frozen=True)
class SineTrajectory:
    """Smooth sinusoids around q_home (the learner only needs these five arrays)."""

    t: np.ndarray
    q_d: np.ndarray
    qd_d: np.ndarray
    qdd_d: np.ndarray
    tip_d: np.ndarray


def sine_trajectory(duration_s: float = 1.5, rate_hz: float = 1000.0) -> SineTrajectory:
    robot = default_robot()
    t = np.arange(int(round(duration_s * rate_hz)) + 1) / rate_hz
    w = 2.0 * np.pi / 2.0
    amp = np.array([0.06, 0.04, 0.05, 0.05, 0.04, 0.02, 0.01])
    offset = np.array(robot.q_home) + np.array([0, 0, 0, 0, 0, 0, 0.03])
    s, c = np.sin(w * t)[:, None], np.cos(w * t)[:, None]
    q = offset + amp * s
    tip = BatchFrameFK(robot.model, "needle_tip").positions(q)
    return SineTrajectory(t, q, amp * w * c, -amp * w * w * s, tip)


@pytest.fixture(scope="module")
def robot():
    return default_robot()


@pytest.fixture(scope="module")
def traj():
    return sine_trajectory()


def test_batch_fk_matches_pinocchio(robot):
    rng = np.random.default_rng(3)
    q = rng.uniform(robot.lower, robot.upper, size=(100, 7))
    fk = BatchFrameFK(robot.model, "needle_tip")
    assert fk.check_against_pinocchio("needle_tip", q) < 1e-12
    np.testing.assert_allclose(fk.positions(q[5]), robot.tip_position(q[5]), atol=1e-12)
    with pytest.raises(InvalidInputError):
        BatchFrameFK(robot.model, "no_such_frame")


def test_fused_loop_equals_stepwise_controller_and_plant(robot):
    """The hot loop evaluates exactly the documented control laws and plant."""
    short = sine_trajectory(duration_s=0.3)
    plant = Plant(robot, PlantConfig(), dt_s=1e-3)
    gains = Gains()
    rng = np.random.default_rng(0)
    u = rng.normal(scale=[0.5] * 6 + [0.3], size=(short.t.size, 7))
    q_ref, v_ref = reference_iteration(plant, short, u, gains)
    res = learn(short, gains, iterations=1, robot=robot, plant=plant, u_init=u)
    np.testing.assert_allclose(res.q, q_ref, atol=1e-12, rtol=0)
    np.testing.assert_allclose(res.v, v_ref, atol=1e-9, rtol=0)
    # The model error, friction and disturbance are really there: without learning the arm
    # of the ideal plant tracks far better than the default one (the carriage still sags
    # under gravity in both: its PD has G = 0, paper section 5).
    ideal = learn(short, gains, iterations=1, robot=robot, plant=PlantConfig.ideal())
    zero = learn(short, gains, iterations=1, robot=robot, plant=plant)
    assert max(ideal.records[0].joint_error_max_rad) < 0.05 * max(
        zero.records[0].joint_error_max_rad
    )
    assert ideal.records[0].actuator_error_max_mm > 0.3


def test_learning_converges_on_a_short_horizon(robot, traj):
    seen: list[IterationRecord] = []
    res = learn(traj, Gains(), iterations=8, robot=robot, on_iteration=seen.append)
    assert [r.iteration for r in res.records] == list(range(1, 9))
    assert seen == list(res.records)
    first, last = res.records[0], res.records[-1]
    assert first.tip_error_max_mm > 0.1  # the disturbance and model error are felt
    assert last.tip_error_max_mm < first.tip_error_max_mm / 50
    assert last.actuator_error_max_mm < first.actuator_error_max_mm / 50
    assert max(last.joint_error_max_rad) < max(first.joint_error_max_rad) / 10
    for rec in res.records:
        d = rec.to_dict()
        json.dumps(d, allow_nan=False)
        assert len(d["joint_error_max_rad"]) == 6 and len(d["joint_error_rms_rad"]) == 6
        assert d["tip_error_rms_mm"] <= d["tip_error_max_mm"]
    assert res.q.shape == (traj.t.size, 7) and not res.q.flags.writeable
    final = res.final()
    assert len(final["joint_positions_rad"]) == 6
    assert final["expected_actuator_position_m"] == pytest.approx(traj.q_d[-1, 6])
    assert res.stop_reason == "iterations"


def test_tolerance_stops_early(robot, traj):
    res = learn(traj, Gains(), iterations=30, robot=robot, tolerance_mm=0.05)
    assert res.stop_reason == "tolerance"
    assert res.iterations < 30
    assert res.records[-1].tip_error_max_mm <= 0.05


def test_divergence_guard_fires_on_absurd_gains(robot, traj):
    absurd = Gains().replace(arm_ilc_kd=5000.0, arm_ilc_kp=1e5)
    with pytest.raises(DivergenceError) as info:
        learn(traj, absurd, iterations=30, robot=robot)
    details = info.value.details
    assert details["reason"] in {"growing", "error_cap", "joint_limit", "non_finite"}
    assert details["iteration"] <= 30
    json.dumps(details, allow_nan=False)  # never a NaN in what is handed out


def test_paper_literal_arm_ilc_gains_diverge_in_this_formulation(robot, traj):
    """Documented in gains.py: the paper's raw 6-vectors do not map onto these units."""
    literal = Gains().replace(
        arm_kp=20.0,
        arm_kd=5.0,
        arm_ilc_kp=[0.05, 10, 100, 5, 4000, 100],
        arm_ilc_kd=[1.5, 10, 100, 2, 40, 20],
    )
    with pytest.raises(DivergenceError):
        learn(traj, literal, iterations=20, robot=robot)


class _CancelAfter(threading.Event):
    """An event that reports set from its n-th check on (a cancel arriving mid-iteration)."""

    def __init__(self, n: int) -> None:
        super().__init__()
        self.n = n
        self.calls = 0

    def is_set(self) -> bool:
        self.calls += 1
        return self.calls >= self.n or super().is_set()


def test_cancellation_within_an_iteration(robot, traj):
    cancel = _CancelAfter(n=12)  # 1 check before iteration 1, then every 50 steps
    with pytest.raises(CancelledError) as info:
        learn(traj, Gains(), iterations=5, robot=robot, cancel=cancel)
    assert info.value.details["iteration"] == 1
    assert info.value.details["history"] == []
    assert cancel.calls == 12  # stopped at the 11th in-loop check, not at the iteration end


def test_cancellation_between_iterations(robot, traj):
    cancel = threading.Event()

    def stop_after_two(rec: IterationRecord) -> None:
        if rec.iteration == 2:
            cancel.set()

    with pytest.raises(CancelledError) as info:
        learn(traj, Gains(), iterations=5, robot=robot, cancel=cancel, on_iteration=stop_after_two)
    assert [h["iteration"] for h in info.value.details["history"]] == [1, 2]


def test_gains_provider_is_read_every_iteration(robot, traj):
    calls: list[int] = []
    frozen = Gains().replace(
        arm_ilc_kp=0.0, arm_ilc_kd=0.0, actuator_ilc_kp=0.0, actuator_ilc_kd=0.0
    )

    def provider() -> Gains:
        calls.append(1)
        return frozen

    res = learn(traj, iterations=3, robot=robot, gains_provider=provider)
    assert len(calls) >= 6  # feedback before and learning gains after each iteration
    # With zero learning gains nothing is learned: every iteration is the same.
    tips = [r.tip_error_max_mm for r in res.records]
    assert tips[0] == pytest.approx(tips[-1], rel=1e-12)
    assert not np.any(res.u_next)


def test_ilc_update_law_and_q_filter():
    n, dt = 400, 1e-3
    t = np.arange(n) * dt
    e = np.zeros((n, 7))
    e[:, 0] = np.sin(2 * np.pi * t)
    ed = np.zeros((n, 7))
    g = Gains().replace(q_filter_hz=0.0, ilc_lead_steps=0)
    u = ilc_update(np.ones((n, 7)), e, ed, g, dt)
    np.testing.assert_allclose(u[:, 0], 1.0 + 400.0 * e[:, 0])
    g2 = g.replace(ilc_lead_steps=3, arm_ilc_forgetting=0.1)
    u2 = ilc_update(np.ones((n, 7)), e, ed, g2, dt)
    np.testing.assert_allclose(u2[:-3, 0], 0.9 + 400.0 * e[3:, 0])
    # the Q-filter removes a 200 Hz ripple and keeps a 1 Hz wave (zero phase)
    e3 = e.copy()
    e3[:, 1] = np.sin(2 * np.pi * 1.0 * t) + 0.5 * np.sin(2 * np.pi * 200.0 * t)
    u3 = ilc_update(
        np.zeros((n, 7)), e3, ed, Gains().replace(q_filter_hz=20.0, ilc_lead_steps=0), dt
    )
    core = slice(50, n - 50)
    np.testing.assert_allclose(u3[core, 1], 400.0 * np.sin(2 * np.pi * t[core]), atol=4.0)


def test_gains_validation_and_limits():
    g = Gains()
    assert len(g.arm_kp) == 6 and g.replace(arm_kp=100.0).arm_kp == (100.0,) * 6
    assert g.replace(arm_ilc_kd=[1, 2, 3, 4, 5, 6]).arm_ilc_kd == (1.0, 2.0, 3.0, 4.0, 5.0, 6.0)
    limits = Gains.limits()
    assert set(limits) == set(g.to_dict())
    assert limits["arm_kp"]["applies"] == "live"
    assert limits["arm_ilc_kp"]["applies"] == "next_update"
    for bad in (
        {"arm_kp": -1.0},
        {"arm_kp": [1, 2, 3]},
        {"actuator_kd": float("nan")},
        {"q_filter_order": 2.5},
        {"actuator_kp": "x"},
        {"actuator_kp": True},
        {"no_such_gain": 1.0},
    ):
        with pytest.raises(InvalidInputError):
            g.replace(**bad)
    assert Gains.from_dict(g.to_dict()) == g
    with pytest.raises(InvalidInputError):
        DivergenceGuard(factor=0.5)


def test_learn_rejects_bad_input(robot, traj):
    with pytest.raises(InvalidInputError):
        learn(traj, Gains(), iterations=0, robot=robot)
    with pytest.raises(InvalidInputError):
        learn(traj, Gains(), iterations=1, robot=robot, u_init=np.zeros((3, 7)))
    bad = SineTrajectory(traj.t, traj.q_d[:, :6], traj.qd_d, traj.qdd_d, traj.tip_d)
    with pytest.raises(InvalidInputError):
        learn(bad, Gains(), iterations=1, robot=robot)
    with pytest.raises(InvalidInputError):
        PlantConfig(mass_error_pct=80.0)
    with pytest.raises(InvalidInputError):
        PlantConfig(coulomb_velocity=0.0)


def test_plant_disturbance_repeats_and_scales_with_gravity(robot, traj):
    plant = Plant(robot, PlantConfig(disturbance_amplitude=0.0), dt_s=1e-3)
    d = plant.disturbance(traj.t[:5], traj.q_d[:5])
    g = np.array(
        [
            pin.computeGeneralizedGravity(robot.model, robot.model.createData(), q)
            for q in traj.q_d[:5]
        ]
    )
    np.testing.assert_allclose(d, 0.03 * g, rtol=1e-12)
    np.testing.assert_array_equal(plant.disturbance(traj.t[:5], traj.q_d[:5]), d)
