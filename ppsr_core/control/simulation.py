"""The dual-channel run: phase 1 (learning) then phase 2 (synchronized puncture).

``simulate(...)`` builds the plan if given a scenario name or a PlanSpec, learns both
channels by PD-type ILC over it (each iteration from the plan's initial state), then runs the
synchronized puncture on a breathing patient (regular, or ``IrregularBreathing(seed)``) with
the respiration-adaptive synchronizer (``ppsr_core.control.adaptive``, the default) or the
paper's fixed-timer synchronizer (the baseline), and returns a :class:`SimulationResult` whose
``to_dict()`` is the ``ppsr simulate --json`` contract.
"""

from __future__ import annotations

import dataclasses
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from ppsr_core.control.adaptive import AdaptiveConfig
from ppsr_core.control.gains import Gains
from ppsr_core.control.ilc import IterationRecord, LearningResult, learn
from ppsr_core.control.plant import Plant, PlantConfig
from ppsr_core.control.puncture import SYNCHRONIZERS, PunctureConfig, PunctureResult, PunctureRun
from ppsr_core.control.stability import check_stable
from ppsr_core.control.synchronizer import SyncConfig
from ppsr_core.errors import InvalidInputError

#: The patient's breathing in phase 2: the plan's model, the seeded realistic generator, or a
#: recorded trace.
BREATHING_KINDS = ("regular", "irregular", "trace")
__all__ = ["BREATHING_KINDS", "SYNCHRONIZERS", "SimulationResult", "patient_physiology", "simulate"]


@dataclass(frozen=True)
class SimulationResult:
    """Both phases of one simulated puncture.

    Attributes:
        scenario: The plan's name.
        breathing: ``"regular"`` or ``"irregular"``; ``seed`` its seed.
        plan: The ``planning.Plan``.
        learning: Phase 1.
        puncture: Phase 2.
        wall_s: Total wall time [s].
    """

    scenario: str
    breathing: str
    seed: int
    plan: Any
    learning: LearningResult
    puncture: PunctureResult
    wall_s: float

    def to_dict(self) -> dict[str, Any]:
        """The ``ppsr simulate --json`` object (JSON-ready, no NaN)."""
        final = self.learning.final()
        final["tip_to_focus_mm"] = self.puncture.tip_to_focus_mm
        return {
            "scenario": self.scenario,
            "breathing": self.breathing,
            "synchronizer": self.puncture.synchronizer,
            "seed": self.seed,
            "iterations": self.learning.history(),
            "final": final,
            "learning": {
                "iterations": self.learning.iterations,
                "stop_reason": self.learning.stop_reason,
                "wall_s": self.learning.wall_s,
                "gains": self.learning.gains.to_dict(),
                "plant": self.learning.plant_config.to_dict(),
            },
            "puncture": self.puncture.to_dict(),
            "plan": {
                "feasible": bool(self.plan.feasible),
                "duration_s": float(self.plan.duration_s),
                "n_samples": int(self.plan.n_samples),
                "insertion_start_s": float(self.plan.insertion_start_s),
            },
            "wall_s": self.wall_s,
        }


def patient_physiology(
    plan: Any, breathing: str = "regular", seed: int = 0, trace: Any = None
) -> Any:
    """The actual patient of phase 2: the plan's physiology, its breathing replaced.

    Args:
        plan: The ``planning.Plan``.
        breathing: ``"regular"`` (the plan's model), ``"irregular"`` (the seeded realistic
            generator) or ``"trace"`` (a recorded trace; implied when ``trace`` is given).
        seed: Seed of the irregular breathing.
        trace: A ``physiology.BreathingTrace``: its median end-exhale / end-inhale levels map
            to the expiration / inhalation scans.
    """
    if trace is not None and breathing in ("regular", "trace"):
        breathing = "trace"
    if breathing not in BREATHING_KINDS:
        raise InvalidInputError(
            f"breathing must be one of {', '.join(BREATHING_KINDS)}, got {breathing!r}",
            field="breathing",
        )
    phys = plan.spec.physiology()
    if breathing == "regular":
        return phys
    if breathing == "trace":
        from ppsr_core.physiology import BreathingTrace, RecordedBreathing

        if not isinstance(trace, BreathingTrace):
            raise InvalidInputError(
                "breathing 'trace' needs a breathing trace", field="breathing_trace"
            )
        return dataclasses.replace(phys, breathing=RecordedBreathing(trace))
    if trace is not None:
        raise InvalidInputError(
            f"a breathing trace cannot be combined with breathing {breathing!r}",
            field="breathing_trace",
        )
    from ppsr_core.physiology import IrregularBreathing

    b = plan.spec.breathing
    irregular = IrregularBreathing(
        seed=int(seed), period_s=float(b.period_s), exponent_n=int(b.exponent_n)
    )
    return dataclasses.replace(phys, breathing=irregular)


def _as_plan(spec_or_plan: Any, robot: Any) -> Any:
    from ppsr_core.planning import PlanSpec, build_plan

    if isinstance(spec_or_plan, str):
        return build_plan(PlanSpec.scenario(spec_or_plan), robot)
    if isinstance(spec_or_plan, PlanSpec):
        return build_plan(spec_or_plan, robot)
    if hasattr(spec_or_plan, "q_d") and hasattr(spec_or_plan, "spec"):
        return spec_or_plan
    raise InvalidInputError("simulate needs a scenario name, a PlanSpec or a Plan")


def simulate(
    spec_or_plan: Any,
    iterations: int = 20,
    gains: Gains | None = None,
    breathing: str = "regular",
    seed: int = 0,
    *,
    robot: Any = None,
    plant: PlantConfig | None = None,
    sync: SyncConfig | None = None,
    puncture: PunctureConfig | None = None,
    sensor: Any = None,
    learned: LearningResult | None = None,
    on_iteration: Callable[[IterationRecord], None] | None = None,
    cancel: threading.Event | None = None,
    tolerance_mm: float | None = None,
    synchronizer: str = "adaptive",
    breathing_trace: Any = None,
    adaptive: AdaptiveConfig | None = None,
) -> SimulationResult:
    """Learn (phase 1) and puncture (phase 2).

    Args:
        spec_or_plan: ``"paper"`` / ``"clinical"``, a PlanSpec or a built Plan.
        iterations: ILC iterations of phase 1.
        gains: Gains (default ``Gains()``).
        breathing: ``"regular"`` or ``"irregular"`` (``IrregularBreathing(seed)``) in phase 2.
        seed: Seed of the irregular breathing and of the laser's noise.
        robot: The true robot (default ``default_robot()``).
        plant: Plant configuration (default ``PlantConfig()``).
        sync: Synchronizer timing rules.
        puncture: Phase-2 safety/pacing options.
        sensor: A LaserSensor (default ``LaserSensor(seed=seed)``).
        learned: Reuse a phase-1 result (then ``iterations`` is ignored).
        on_iteration, cancel, tolerance_mm: Passed to :func:`learn`.
        synchronizer: ``"adaptive"`` (default) or ``"fixed"`` (the paper's, the baseline).
        breathing_trace: A ``physiology.BreathingTrace`` (implies ``breathing="trace"``).
        adaptive: Rules of the adaptive synchronizer.

    Returns:
        The SimulationResult.
    """
    t0 = time.perf_counter()
    if robot is None:
        from ppsr_core.robot import default_robot

        robot = default_robot()
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise InvalidInputError(f"seed must be a non-negative integer, got {seed!r}")
    if synchronizer not in SYNCHRONIZERS:
        raise InvalidInputError(
            f"synchronizer must be one of {', '.join(SYNCHRONIZERS)}, got {synchronizer!r}",
            field="synchronizer",
        )
    if breathing_trace is not None and breathing == "regular":
        breathing = "trace"
    plan = _as_plan(spec_or_plan, robot)
    physiology = patient_physiology(plan, breathing, seed, breathing_trace)
    gains = gains or Gains()
    sync_cfg = sync or SyncConfig()
    # the feedback gains at the rate(s) they will run at: learning at the plan's, the
    # puncture at the synchronizer's when it sets its own (refused here, before any work)
    rates = {1.0 / plan.dt_s}
    if sync_cfg.control_rate_hz is not None:
        rates.add(float(sync_cfg.control_rate_hz))
    viscous = plant or (learned.plant_config if learned is not None else PlantConfig())
    for rate in sorted(rates):
        check_stable(
            learned.gains if learned is not None else gains,
            rate,
            robot=robot,
            carriage_viscous_n_s_m=viscous.viscous_friction[6],
        )
    if learned is None:
        the_plant = Plant(robot, plant, plan.dt_s)
        learned = learn(
            plan,
            gains,
            iterations,
            robot=robot,
            plant=the_plant,
            on_iteration=on_iteration,
            cancel=cancel,
            tolerance_mm=tolerance_mm,
        )
    else:
        the_plant = Plant(robot, learned.plant_config, plan.dt_s)
    if sensor is None:
        from ppsr_core.physiology.sensor import LaserSensor

        sensor = LaserSensor(seed=seed)
    if (
        sync_cfg.control_rate_hz is not None
        and abs(1.0 / sync_cfg.control_rate_hz - plan.dt_s) > 1e-12
    ):
        the_plant = Plant(robot, learned.plant_config, 1.0 / sync_cfg.control_rate_hz)
    run = PunctureRun(
        plan,
        learned,
        robot=robot,
        plant=the_plant,
        physiology=physiology,
        sensor=sensor,
        gains=learned.gains,
        sync=sync_cfg,
        config=puncture,
        synchronizer=synchronizer,
        adaptive=adaptive,
    )
    result = run.run()
    return SimulationResult(
        scenario=str(plan.spec.name),
        breathing=breathing,
        seed=int(seed),
        plan=plan,
        learning=learned,
        puncture=result,
        wall_s=time.perf_counter() - t0,
    )
