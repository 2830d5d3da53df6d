"""One virtual patient: plan (through a perturbed registration), learn once, then K punctures
per synchronizer on the patient's true anatomy, each with its own breathing realisation.

The patient's true motion points are the scenario's with the lesion travel scaled to
``lesion_amplitude_mm`` and tilted by ``lesion_direction_deg`` about the x axis, and the skin
marker's travel scaled to ``skin_amplitude_mm``. The robot plans on a registration whose CT
marker balls carry Gaussian noise of ``fle_mm`` per axis / sqrt(3) (an FLE of ``fle_mm`` RMS):
the rigid fit of the noisy balls perturbs ``T_robot_ct``, so the planned points are the true
ones moved by that error (:func:`registration_error`); the puncture then runs on the true
anatomy and ``tip_to_focus_mm`` is measured to the true focus. The controllers' model carries
``model_error_pct`` of mass and inertia error (``PlantConfig``, seeded by the patient).
Learning (phase 1) does not depend on the synchronizer nor on the breathing realisation, so it
runs once per patient and every puncture reuses the learned paths (as ``bench/breathing.py``).
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import numpy as np

_ROBOT: list[Any] = []


def _robot() -> Any:
    if not _ROBOT:
        from ppsr_core.robot import default_robot

        _ROBOT.append(default_robot())
    return _ROBOT[0]


def _rot_x(deg: float) -> np.ndarray:
    a = np.deg2rad(deg)
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def true_points(base: Any, params: dict[str, float]) -> Any:
    """The patient's true motion points: the scenario's with the sampled travels (robot frame)."""
    from ppsr_core.physiology import MotionPoints

    fe, fi = np.asarray(base.focus_expiration), np.asarray(base.focus_inhalation)
    se, si = np.asarray(base.skin_marker_expiration), np.asarray(base.skin_marker_inhalation)
    d = fi - fe
    u = _rot_x(params["lesion_direction_deg"]) @ (d / np.linalg.norm(d))
    ds = si - se
    return MotionPoints(
        skin_marker_expiration=se.copy(),
        skin_marker_inhalation=se + 1e-3 * params["skin_amplitude_mm"] * ds / np.linalg.norm(ds),
        focus_expiration=fe.copy(),
        focus_inhalation=fe + 1e-3 * params["lesion_amplitude_mm"] * u,
    )


def registration_error(robot: Any, q: np.ndarray, fle_mm: float, seed: int) -> np.ndarray:
    """The robot-frame error ``E`` of a registration with FLE ``fle_mm``: planned = E @ true.

    The four marker balls seen in CT carry isotropic Gaussian noise (RMS ``fle_mm``); the
    registration's fit of the model to them, ``T_ct_marker' = T_ct_marker D``, maps CT points to
    the robot with ``T_robot_ct' = T_robot_marker D^-1 T_marker_ct``, i.e. every planned robot
    point is ``T_robot_marker D^-1 T_robot_marker^-1`` applied to the true one.
    """
    from ppsr_core.marker import marker_balls
    from ppsr_core.registration import rigid_transform

    model = marker_balls()
    rng = np.random.default_rng([int(seed), 2])
    noisy = model + rng.normal(0.0, 1e-3 * fle_mm / np.sqrt(3.0), size=model.shape)
    D = rigid_transform(model, noisy)
    T_rm = np.asarray(robot.T_robot_marker(q), dtype=float)
    return T_rm @ np.linalg.inv(D) @ np.linalg.inv(T_rm)


def _breathing(task: Any, k: int, base_breathing: Any) -> Any:
    p = task.params
    kind = task.study["breathing"]
    if kind == "regular":
        return base_breathing
    if kind == "traces":
        from ppsr_core.physiology import BreathingTrace, RecordedBreathing

        return RecordedBreathing(BreathingTrace.from_csv(task.traces[k]))
    from ppsr_core.physiology import IrregularBreathing

    return IrregularBreathing(
        seed=int(task.puncture_seeds[k]),
        period_s=p["period_s"],
        period_cv=p["period_cv"],
        amplitude_cv=p["amplitude_cv"],
        drift_mm_per_min=p["drift_mm_per_min"],
        sigh_rate_per_min=p["sigh_rate_per_min"],
        exponent_n=int(base_breathing.exponent_n),
    )


def _base_row(task: Any, k: int, sync: str) -> dict[str, Any]:
    import os

    row: dict[str, Any] = {
        "patient": task.patient,
        "puncture": k,
        "synchronizer": sync,
        "patient_seed": task.patient_seed,
        "puncture_seed": task.puncture_seeds[k],
        "trace": os.path.basename(task.traces[k]) if task.traces[k] else "",
    }
    row.update(task.params)
    return row


def failed_rows(task: Any, reason: str, message: str, attempts: int = 1) -> list[dict[str, Any]]:
    """The rows of a patient that could not be run: outcome ``failed``, the reason said."""
    rows = []
    for k in range(len(task.puncture_seeds)):
        for sync in task.study["synchronizers"]:
            row = _base_row(task, k, sync)
            row.update(
                outcome="failed",
                fault_reason=reason,
                error=message[:500],
                attempts=attempts,
            )
            rows.append(row)
    return rows


def run_patient(task: Any) -> list[dict[str, Any]]:
    """Plan, learn and puncture one patient (module docstring); one row per puncture and
    synchronizer. A patient the domain refuses (unreachable plan, divergent learning, ...)
    gives ``failed`` rows saying why, not an exception."""
    from ppsr_core.control.gains import Gains
    from ppsr_core.control.ilc import learn
    from ppsr_core.control.plant import Plant, PlantConfig
    from ppsr_core.control.puncture import PunctureRun
    from ppsr_core.errors import PPSRError
    from ppsr_core.physiology import BreathingModel, LaserSensor
    from ppsr_core.planning import PlanSpec, build_plan, transform_points

    t0 = time.perf_counter()
    robot = _robot()
    p = task.params
    try:
        base = PlanSpec.scenario(task.study["scenario"])
        breathing = BreathingModel(
            period_s=p["period_s"],
            exponent_n=int(base.breathing.exponent_n),
            phase_rad=float(base.breathing.phase_rad),
        )
        true_spec = base.replace(
            points=true_points(base.points, p),
            breathing=breathing,
            hysteresis_mm=p["hysteresis_mm"],
        )
        # the marker is scanned with the robot at the start of the puncture (its first pose)
        q_reg = np.asarray(build_plan(true_spec, robot).q_d[0], dtype=float)
        E = registration_error(robot, q_reg, p["fle_mm"], task.patient_seed)
        planned_spec = true_spec.replace(points=transform_points(E, true_spec.points))
        plan: Any = build_plan(planned_spec, robot)
        config = PlantConfig(
            mass_error_pct=p["model_error_pct"],
            inertia_error_pct=p["model_error_pct"],
            model_seed=int(task.patient_seed),
        )
        learned = learn(
            plan,
            Gains(),
            int(task.study["iterations"]),
            robot=robot,
            plant=Plant(robot, config, plan.dt_s),
        )
    except PPSRError as exc:
        return failed_rows(task, exc.code, exc.message)
    learn_s = time.perf_counter() - t0
    last = learned.records[-1]
    focus_shift_mm = 1e3 * float(
        np.linalg.norm(
            np.asarray(planned_spec.points.focus_expiration) - true_spec.points.focus_expiration
        )
    )
    phys0 = true_spec.physiology()
    rows = []
    for k, seed in enumerate(task.puncture_seeds):
        physiology = dataclasses.replace(phys0, breathing=_breathing(task, k, breathing))
        for sync in task.study["synchronizers"]:
            t1 = time.perf_counter()
            row = _base_row(task, k, sync)
            row.update(
                registration_error_mm=focus_shift_mm,
                learning_tip_error_mm=float(last.tip_error_max_mm),
                learning_actuator_error_mm=float(last.actuator_error_max_mm),
                learn_wall_s=learn_s,
                attempts=1,
            )
            try:
                sensor = LaserSensor(
                    seed=int(seed), noise_std_mm=p["laser_noise_mm"], latency_s=p["laser_latency_s"]
                )
                res = PunctureRun(
                    plan,
                    learned,
                    robot=robot,
                    plant=Plant(robot, learned.plant_config, plan.dt_s),
                    physiology=physiology,
                    sensor=sensor,
                    gains=learned.gains,
                    synchronizer=sync,
                ).run()
            except PPSRError as exc:
                row.update(outcome="failed", fault_reason=exc.code, error=exc.message[:500])
            else:
                row.update(
                    outcome=res.outcome,
                    fault_reason=res.fault_reason or "",
                    error="",
                    tip_to_focus_mm=res.tip_to_focus_mm,
                    m2_axis_error_max_mm=res.m2_axis_error_max_mm,
                    tip_path_error_max_mm=res.tip_path_error_max_mm,
                    wait_s=res.wait_s,
                )
            row["wall_s"] = time.perf_counter() - t1
            rows.append(row)
    return rows
