"""Feedback gains against the control rate (``ppsr_core.control.stability``)."""

from __future__ import annotations

import numpy as np
import pytest

from ppsr_core.control.controllers import DualChannelController
from ppsr_core.control.gains import _LIMITS, Gains
from ppsr_core.control.plant import Plant, PlantConfig
from ppsr_core.control.simulation import simulate
from ppsr_core.control.stability import (
    GAIN_MARGIN,
    carriage_mass,
    check_stable,
    spectral_radius,
    stability_limits,
)
from ppsr_core.errors import InvalidInputError, UnstableGainsError
from ppsr_core.robot import default_robot

FEEDBACK = ("arm_kp", "arm_kd", "actuator_kp", "actuator_kd")
#: The largest feedback gains ``Gains`` accepts.
TOP = Gains(**{name: _LIMITS[name][1] for name in FEEDBACK})


@pytest.fixture(scope="module")
def robot():
    return default_robot()


def test_top_of_range_gains_at_100_hz_are_refused_naming_gain_rate_and_limit(robot) -> None:
    with pytest.raises(UnstableGainsError) as info:
        check_stable(TOP, 100.0, robot=robot)
    err = info.value
    assert isinstance(err, InvalidInputError) and err.code == "unstable_gains"
    d = err.details
    assert d["field"] == "arm_kd" and d["control_rate_hz"] == 100.0
    # Jury, with the margin s on both gains: dt^2 s kp < 4 - 2 dt s kd
    dt, s = 0.01, GAIN_MARGIN
    assert d["limit"] == pytest.approx((4.0 - dt * dt * s * 1e4) / (2.0 * dt * s), rel=1e-9)
    assert "arm_kd" in err.message and "100 Hz" in err.message
    assert f"{d['limit']:.4g}" in err.message


@pytest.mark.parametrize("rate_hz", [200.0, 250.0, 500.0, 1000.0, 2000.0, 10_000.0])
def test_the_defaults_are_accepted_from_200_hz_up(robot, rate_hz) -> None:
    assert check_stable(Gains(), rate_hz, robot=robot) == Gains()


@pytest.mark.parametrize("rate_hz", [50.0, 100.0])
def test_the_default_carriage_damping_is_refused_at_low_rates(robot, rate_hz) -> None:
    # 55 N s/m on the 0.25 kg carriage: dt (kd + c) / m > 2 at 100 Hz even without margin
    with pytest.raises(UnstableGainsError) as info:
        check_stable(Gains(), rate_hz, robot=robot)
    assert info.value.details["field"] == "actuator_kd"


@pytest.mark.parametrize("rate_hz", [50.0, 100.0, 250.0, 500.0])
def test_the_top_of_range_fails_over_the_issues_range_and_passes_at_1_khz(robot, rate_hz) -> None:
    with pytest.raises(UnstableGainsError):
        check_stable(TOP, rate_hz, robot=robot)
    check_stable(TOP, 1000.0, robot=robot)


def test_limits_agree_with_jurys_closed_form(robot) -> None:
    dt = 1.0 / 300.0
    mass = carriage_mass(robot)
    viscous = PlantConfig().viscous_friction[6]
    gains = Gains(arm_kd=100.0, actuator_kd=20.0)
    for loop in stability_limits(gains, 300.0, robot=robot, margin=1.0):
        m, c = (1.0, 0.0) if loop["loop"] == "arm" else (mass, viscous)
        kd = loop["kd"]["value"]
        kp = loop["kp"]["value"]
        assert loop["kd"]["limit_any_kp"] == pytest.approx((2.0 * m / dt - c), rel=1e-6)
        assert loop["kd"]["limit"] == pytest.approx((4.0 - dt * dt * kp / m) * m / (2 * dt) - c)
        assert loop["kp"]["limit"] == pytest.approx((4.0 - 2.0 * dt * (kd + c) / m) * m / dt**2)


def test_spectral_radius_is_that_of_the_continuous_poles_at_a_fast_rate() -> None:
    # e'' + 40 e' + 400 e = 0: a double pole at -20 rad/s -> z = exp(-20 dt)
    assert spectral_radius(400.0, 40.0, 1e-4) == pytest.approx(np.exp(-20 * 1e-4), abs=1e-3)


def _Q_REF(robot) -> np.ndarray:
    return np.append(np.asarray(robot.q_home, dtype=float)[:6], 0.05)


def _limits(robot, gains: Gains, rate_hz: float) -> dict:
    """The carriage loop's limits, without margin, for the mass at the simulated pose."""
    mass = carriage_mass(robot, _Q_REF(robot))
    loops = stability_limits(gains, rate_hz, robot=robot, carriage_mass_kg=mass, margin=1.0)
    return next(x for x in loops if x["joint"] is None)


def _carriage_error_growth(robot, rate_hz: float, kd: float, kp: float = 3000.0) -> float:
    """Run the real controller and plant (no model error, the plant's carriage viscous
    friction, no Coulomb friction or disturbance) from a 1 mm carriage error; return
    max |e| over the last 200 steps / the initial error."""
    config = PlantConfig(
        mass_error_pct=0.0,
        inertia_error_pct=0.0,
        coulomb_friction=0.0,
        disturbance_gravity_fraction=0.0,
        disturbance_amplitude=0.0,
    )
    plant = Plant(robot, config, 1.0 / rate_hz)
    ctrl = DualChannelController(plant.ctrl_model)
    gains = Gains(actuator_kp=kp, actuator_kd=kd)
    q_ref = _Q_REF(robot)
    q, v = q_ref.copy(), np.zeros(7)
    q[6] += 1e-3
    zero = np.zeros(7)
    # the carriage's own weight along its axis, fed forward so the PD holds the set point
    u = zero.copy()
    u[6] = float(robot.rnea(q_ref, zero, zero)[6])
    errs = []
    for _ in range(1000):
        tau = ctrl.command(q, v, q_ref, zero, zero, u, gains)
        q, v, _ = plant.step(q, v, tau, zero)
        errs.append(abs(q[6] - q_ref[6]))
        if not np.isfinite(q).all() or errs[-1] > 1.0:
            return np.inf
    return max(errs[-200:]) / 1e-3


@pytest.mark.parametrize("rate_hz", [100.0, 250.0])
def test_the_carriage_kd_boundary_agrees_with_the_simulated_loop(robot, rate_hz) -> None:
    gains = Gains(actuator_kp=3000.0)
    carriage = _limits(robot, gains, rate_hz)
    limit = carriage["kd"]["limit"]
    assert _carriage_error_growth(robot, rate_hz, 0.97 * limit) < 1.0  # decays
    assert _carriage_error_growth(robot, rate_hz, 1.03 * limit) > 10.0  # grows


def test_the_carriage_kp_boundary_agrees_with_the_simulated_loop(robot) -> None:
    rate_hz, kd = 250.0, 50.0
    gains = Gains(actuator_kd=kd)
    carriage = _limits(robot, gains, rate_hz)
    limit = carriage["kp"]["limit"]
    assert _carriage_error_growth(robot, rate_hz, kd, kp=0.97 * limit) < 1.0
    assert _carriage_error_growth(robot, rate_hz, kd, kp=1.03 * limit) > 10.0


def test_simulate_refuses_unstable_gains_before_learning(robot) -> None:
    from ppsr_core.planning import PlanSpec

    spec = PlanSpec.scenario("paper", control_rate_hz=500.0)
    with pytest.raises(UnstableGainsError) as info:
        simulate(spec, iterations=1, gains=TOP, robot=robot)
    assert info.value.details["control_rate_hz"] == 500.0


def test_check_stable_wants_gains_and_a_rate() -> None:
    with pytest.raises(InvalidInputError):
        check_stable({"arm_kp": 1.0}, 1000.0)  # type: ignore[arg-type]
    for bad in (0.0, -1.0, float("nan"), "fast"):
        with pytest.raises(InvalidInputError):
            check_stable(Gains(), bad)  # type: ignore[arg-type]
