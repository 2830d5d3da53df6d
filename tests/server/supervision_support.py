"""What the supervision tests share (``test_session.py``, ``test_controller.py``): one built
short plan behind a PlanProvider-like ``get``, and the session options that make a run take a
couple of seconds.

The plan is the clinical scenario over 2 cycles (8 s of plan) without heartbeat; the puncture
triggers on the first detected wave peak (``SyncConfig(lock_peaks=0)``), holds 1 s and
retracts at 50 mm/s.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ppsr_core.control.puncture import ZERO_DEPTH_M, PunctureConfig
from ppsr_core.control.synchronizer import SyncConfig
from ppsr_core.planning import Plan, PlanSpec, build_plan, scenarios
from ppsr_core.robot import default_robot
from server.store import Store
from server.supervision import SupervisionSession

__all__ = ["FINAL", "PLAN_ID", "ZERO_DEPTH_M", "OnePlan", "make_session", "short_plan_built"]

PLAN_ID = "short"
FINAL = {"done", "deferred", "aborted", "fault"}


class OnePlan:
    """A PlanProvider over one built plan (``get`` as ``server.plans.PlanProvider``)."""

    def __init__(self, plan: Plan, spec: PlanSpec) -> None:
        self._built = {PLAN_ID: (plan, spec)}

    def get(self, plan_id: str) -> tuple[Plan, PlanSpec]:
        try:
            return self._built[plan_id]
        except KeyError:
            raise KeyError(plan_id) from None


def short_plan_built() -> tuple[Plan, PlanSpec]:
    spec = scenarios.scenario("clinical", cycles=2, heartbeat=None)
    return build_plan(spec), spec


def make_session(
    store: Store, short_plan: tuple[Plan, PlanSpec], **kwargs: Any
) -> SupervisionSession:
    """A session on ``short_plan`` with the fast puncture options (``kwargs`` override them)."""
    options = {
        "puncture_config": PunctureConfig(hold_s=1.0, retract_speed_m_s=0.05),
        "sync_config": SyncConfig(lock_peaks=0),
        **kwargs,
    }
    return SupervisionSession(
        store=store, plans=OnePlan(*short_plan), robot=default_robot(), **options
    )


def clinical_scans_ct(T_robot_ct: np.ndarray) -> dict:
    """The clinical scenario's robot-frame points as CT coordinates (LPS, m), through a
    registration's ``T_robot_ct``: the ``scans`` of a ``POST /plans`` (the server e2e and
    OpenIGTLink tests)."""
    T_ct_robot = np.linalg.inv(T_robot_ct)
    pts = scenarios.clinical_points()

    def ct(p: Any) -> list[float]:
        return (T_ct_robot @ np.append(p, 1.0))[:3].tolist()

    return {
        "expiration": {
            "focus": ct(pts.focus_expiration),
            "skin_marker": ct(pts.skin_marker_expiration),
        },
        "inhalation": {
            "focus": ct(pts.focus_inhalation),
            "skin_marker": ct(pts.skin_marker_inhalation),
        },
    }
