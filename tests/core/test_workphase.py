"""The workphase machine (``ppsr_core.control.workphase``) and the transitions runs take."""

from __future__ import annotations

import numpy as np
import pytest

from ppsr_core.control import puncture as puncture_module
from ppsr_core.control.gains import Gains
from ppsr_core.control.ilc import learn
from ppsr_core.control.puncture import PunctureConfig, PunctureRun
from ppsr_core.control.synchronizer import SyncConfig
from ppsr_core.control.workphase import (
    ABORTABLE,
    FINAL,
    MOVING,
    STARTABLE,
    TRANSITIONS,
    Workphase,
    check_transition,
    reachable,
)
from ppsr_core.errors import IllegalTransitionError
from ppsr_core.physiology import BreathingModel
from ppsr_core.physiology.sensor import LaserSensor
from ppsr_core.planning import PlanSpec, build_plan
from ppsr_core.robot import default_robot

W = Workphase


def test_the_session_uses_the_core_machine() -> None:
    from server import supervision
    from server.supervision import state

    assert supervision.Workphase is state.Workphase is W
    assert (state.FINAL, state.STARTABLE, state.MOVING, state.ABORTABLE) == (
        FINAL,
        STARTABLE,
        MOVING,
        ABORTABLE,
    )


def test_every_workphase_has_a_row_and_is_reachable_from_idle() -> None:
    assert set(TRANSITIONS) == set(W)
    assert all(reachable(W.IDLE, w) for w in W if w != W.IDLE)
    assert all(reachable(w, W.LEARNING) for w in FINAL)  # a new run after any end
    assert all(W.FAULT in TRANSITIONS[w] for w in MOVING)
    assert STARTABLE == FINAL | {W.IDLE} and ABORTABLE == MOVING - {W.RETRACTING}


@pytest.mark.parametrize(
    ("before", "after"),
    [("done", "inserting"), ("idle", "armed"), ("retracting", "inserting"), ("holding", "armed")],
)
def test_an_illegal_transition_raises(before, after) -> None:
    with pytest.raises(IllegalTransitionError) as info:
        check_transition(before, after)
    assert info.value.details["before"] == before and info.value.details["after"] == after
    assert f"{before} -> {after}" in info.value.message


def test_an_unknown_name_raises() -> None:
    with pytest.raises(IllegalTransitionError):
        check_transition("armed", "sleeping")


# --- the transitions PunctureRun takes ------------------------------------------------------

CFG = PunctureConfig(hold_s=0.2, max_wait_s=4.0, retract_speed_m_s=0.12)


@pytest.fixture(scope="module")
def plan():
    spec = PlanSpec.scenario(
        "clinical", breathing=BreathingModel(period_s=2.0), cycles=2, heartbeat=None
    )
    return build_plan(spec, default_robot())


@pytest.fixture(scope="module")
def learned(plan):
    # the learned carriage force holds the carriage at zero depth against its weight, so a
    # retraction can end there
    return learn(plan, Gains(), iterations=2, robot=default_robot())


@pytest.fixture
def taken(monkeypatch) -> set[tuple[str, str]]:
    """Every (before, after) that ``PunctureRun._enter`` is asked for, legal or not."""
    seen: set[tuple[str, str]] = set()
    enter = PunctureRun._enter

    def recording(self: PunctureRun, phase: Workphase) -> None:
        seen.add((str(self.phase), str(phase)))
        enter(self, phase)

    monkeypatch.setattr(puncture_module.PunctureRun, "_enter", recording)
    return seen


def _run(plan, learned, *, abort_when=None, **kwargs) -> PunctureRun:
    run = PunctureRun(
        plan, learned, robot=default_robot(), sync=SyncConfig(lock_peaks=0), config=CFG, **kwargs
    )
    while not run.done and run.t_s < 12.0:
        run.step(10)
        if abort_when is not None and abort_when(run):
            run.abort("test")
            abort_when = None
    return run


def test_every_transition_the_runs_take_is_in_the_table(plan, learned, taken) -> None:
    ends = {
        "done": _run(plan, learned),
        "abort waiting": _run(plan, learned, abort_when=lambda r: r.phase == W.WAITING_TRIGGER),
        "abort inserting": _run(
            plan, learned, abort_when=lambda r: r.phase == W.INSERTING and r.q[6] > 0.01
        ),
        "abort holding": _run(plan, learned, abort_when=lambda r: r.phase == W.HOLDING),
        "dropout inserting": _run(plan, learned, sensor=LaserSensor(dropouts=[(2.6, 60.0)])),
        "dropout waiting": _run(plan, learned, sensor=LaserSensor(dropouts=[(0.2, 60.0)])),
        "no trigger": _run(
            plan, learned, sensor=LaserSensor(noise_std_mm=0.0), physiology=_still(plan)
        ),
    }
    assert {k: str(r.phase) for k, r in ends.items()} == {
        "done": "done",
        "abort waiting": "aborted",
        "abort inserting": "aborted",
        "abort holding": "aborted",
        "dropout inserting": "fault",
        "dropout waiting": "fault",
        "no trigger": "fault",
    }
    assert all(W(b) in TRANSITIONS and W(a) in TRANSITIONS[W(b)] for b, a in taken), taken
    assert {
        ("armed", "waiting_trigger"),
        ("waiting_trigger", "inserting"),
        ("inserting", "holding"),
        ("holding", "done"),
        ("waiting_trigger", "aborted"),
        ("inserting", "retracting"),
        ("holding", "retracting"),
        ("retracting", "aborted"),
        ("retracting", "fault"),
        ("waiting_trigger", "fault"),
    } <= taken
    assert all(np.isfinite(r.q).all() for r in ends.values())


def _still(plan):
    """The plan's patient breathing so slowly that no peak comes in the wait allowed."""
    return plan.spec.physiology().__class__(
        plan.spec.points, breathing=BreathingModel(period_s=30.0)
    )


def test_puncture_run_raises_on_an_illegal_transition(plan) -> None:
    run = PunctureRun(plan, robot=default_robot(), config=CFG)
    with pytest.raises(IllegalTransitionError):
        run._enter(W.DONE)  # armed -> done skips the insertion
    assert run.phase == W.ARMED
