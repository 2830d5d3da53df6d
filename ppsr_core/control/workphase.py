"""The one workphase machine: the names, the groups and the transitions between them.

A supervised run goes ``idle -> learning -> armed -> waiting_trigger -> inserting -> holding
-> done``; ``PunctureRun`` (phase 2) starts at ``armed``, the supervision session adds
``idle`` and ``learning`` before it. Every ``PunctureRun`` phase change goes through
:func:`check_transition`; the session and the dashboard take their names and groups from here.

=================  ===================================================================
from               to
=================  ===================================================================
idle               learning
learning           armed; aborted, fault
armed              waiting_trigger; aborted, fault
waiting_trigger    inserting, deferred (no safe insertion in the time allowed),
                   retracting (abort or fault with the carriage off zero); aborted, fault
inserting          holding, retracting (abort, sensor loss, joint limit); aborted, fault
holding            done, retracting (abort, joint limit); aborted, fault
retracting         aborted, fault (the end it was retracting for)
done, aborted,     learning (the session's next run)
deferred, fault
=================  ===================================================================

``fault`` is reachable from every phase that moves: a non-finite state or a runaway loop stops
at once. ``aborted`` from a moving phase without ``retracting`` is the supervisor's own stop (a
learning cancelled, a server shutdown whose retraction was cut short); ``PunctureRun`` itself
always retracts first when the needle is out. An observer that samples a run less often than
every step (the session's tick) may see several transitions at once: :func:`reachable` says
whether a sampled change is a path of the table.
"""

from __future__ import annotations

import enum
from collections.abc import Mapping
from types import MappingProxyType

from ppsr_core.errors import IllegalTransitionError

__all__ = [
    "ABORTABLE",
    "FINAL",
    "MOVING",
    "STARTABLE",
    "TRANSITIONS",
    "Workphase",
    "check_transition",
    "reachable",
]


class Workphase(enum.StrEnum):
    """Workphases of a supervised run (``PunctureRun``'s, plus ``idle`` and ``learning``)."""

    IDLE = "idle"
    LEARNING = "learning"
    ARMED = "armed"
    WAITING_TRIGGER = "waiting_trigger"
    INSERTING = "inserting"
    HOLDING = "holding"
    RETRACTING = "retracting"
    ABORTED = "aborted"
    DONE = "done"
    DEFERRED = "deferred"
    FAULT = "fault"


W = Workphase

#: Workphases a run ends in.
FINAL: frozenset[Workphase] = frozenset({W.ABORTED, W.DONE, W.DEFERRED, W.FAULT})
#: Workphases in which a run may start (the session's ``start``; the dashboard's Start button).
STARTABLE: frozenset[Workphase] = frozenset({W.IDLE}) | FINAL
#: Workphases in which something moves (the dashboard enables Abort in these).
MOVING: frozenset[Workphase] = frozenset(
    {W.LEARNING, W.ARMED, W.WAITING_TRIGGER, W.INSERTING, W.HOLDING, W.RETRACTING}
)
#: Workphases an abort acts on (retracting already goes to zero depth).
ABORTABLE: frozenset[Workphase] = MOVING - {W.RETRACTING}

_STOPS = frozenset({W.ABORTED, W.FAULT})

#: workphase -> the workphases it may change to in one step.
TRANSITIONS: Mapping[Workphase, frozenset[Workphase]] = MappingProxyType(
    {
        W.IDLE: frozenset({W.LEARNING}),
        W.LEARNING: frozenset({W.ARMED}) | _STOPS,
        W.ARMED: frozenset({W.WAITING_TRIGGER}) | _STOPS,
        W.WAITING_TRIGGER: frozenset({W.INSERTING, W.DEFERRED, W.RETRACTING}) | _STOPS,
        W.INSERTING: frozenset({W.HOLDING, W.RETRACTING}) | _STOPS,
        W.HOLDING: frozenset({W.DONE, W.RETRACTING}) | _STOPS,
        W.RETRACTING: _STOPS,
        **{final: frozenset({W.LEARNING}) for final in FINAL},
    }
)


def check_transition(before: Workphase | str, after: Workphase | str) -> Workphase:
    """``after`` as a Workphase if the table allows ``before -> after``.

    Raises:
        IllegalTransitionError: the table has no such transition (or a name is unknown).
    """
    a, b = _phase(before), _phase(after)
    allowed = TRANSITIONS[a]
    if b not in allowed:
        raise IllegalTransitionError(
            f"illegal workphase transition {a.value} -> {b.value}; "
            f"{a.value} may go to {', '.join(sorted(w.value for w in allowed))}",
            before=a.value,
            after=b.value,
            allowed=sorted(w.value for w in allowed),
        )
    return b


def reachable(before: Workphase | str, after: Workphase | str) -> bool:
    """True if ``after`` follows ``before`` through one or more transitions of the table."""
    start, goal = _phase(before), _phase(after)
    seen: set[Workphase] = set()
    todo = [start]
    while todo:
        for nxt in TRANSITIONS[todo.pop()]:
            if nxt == goal:
                return True
            if nxt not in seen:
                seen.add(nxt)
                todo.append(nxt)
    return False


def _phase(value: Workphase | str) -> Workphase:
    try:
        return Workphase(value)
    except ValueError:
        raise IllegalTransitionError(
            f"unknown workphase {value!r}; known: {', '.join(w.value for w in Workphase)}",
            workphase=str(value),
        ) from None
