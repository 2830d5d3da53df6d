"""The ONE supervision session (one robot): learning, then the synchronized puncture paced to
wall-clock time, abort from any workphase, live gains, audit, and non-blocking snapshots.

Both faces of the supervision mode -- the REST routes (``server/api/routes/supervision.py``)
and the Viser dashboard -- drive this same object; neither has logic of its own beyond input
validation.

Workphases (:class:`Workphase`)::

    idle ──start──> learning ──> armed ──> waiting_trigger ──> inserting ──> holding ──> done
                       │            └──────────────┴──────abort─────┴───────────┘
                       │                           │       │
                       │              deferred <───┘       │
                       └──abort──> aborted <── retracting <┘        (any) ──> fault (reason)

``deferred``: the synchronizer found no moment to insert safely in the time allowed; the needle
never moved. ``start`` is accepted in idle, aborted, done, deferred and fault (a new run),
refused otherwise with
:class:`~ppsr_core.errors.WorkphaseConflictError`. ``abort`` is accepted in every workphase:
during learning it cancels the learning (-> aborted); from armed to holding the core
``PunctureRun`` retracts the needle to zero depth at its safe speed while the arm keeps tracking
the skin marker (-> retracting -> aborted, the arm then holds); otherwise it is a harmless no-op
that says so. Interlocks (needle never before trigger + delay, never past the planned depth or
the stroke, speed limits, sensor loss -> fault) live in the core run; the session surfaces them
(workphase ``fault`` with ``reason``).

A crash: a run in flight when the process dies (SIGKILL, power loss) cannot record its own end.
The next session on the same store finds it in the audit log (the last
``supervision.workphase`` entry is not idle/aborted/done/fault, and no
``supervision.recovered`` entry follows it) and appends ``supervision.recovered`` (actor
``system``, before = that last workphase, after = ``failed``, details: the run and plan ids,
the last audited simulated time and depth, whether the needle may still be inserted) before it
writes anything else; :func:`record_interrupted_run`, :attr:`SupervisionSession.recovered`. The
new process starts idle and its first message names the interrupted run.

Threads and timing:

* caller threads (route workers, GUI callbacks) run :meth:`SupervisionSession.start`,
  :meth:`~SupervisionSession.abort`, :meth:`~SupervisionSession.update_gains`; they are
  serialised by one command lock, held for bookkeeping only, never while the control loop runs;
* one worker thread per run: learning as fast as the machine allows (progress published after
  every iteration, cancellable within ``ilc.CHECK_EVERY`` steps), then the puncture paced to the
  wall clock by sleep-until-deadline ticks of ``1 / publish_hz`` (speed factor 0.1..20: each tick
  advances the simulation by ``speed / publish_hz`` seconds); a :class:`SessionState` is
  published on every tick (>= 60 Hz of wall time) and IMMEDIATELY on every workphase change.
  A command wakes the sleeping worker at once (abort latency is one control step plus the
  publish, not a tick). When the machine cannot keep up with the speed factor, the simulation
  falls behind instead of bursting (``SessionState.realtime_factor`` says how fast it runs);
* one audit writer thread: workphase changes are queued by the worker and written by it, so the
  control loop never waits on SQLite; commands are written before their call returns.

Publishing: the current snapshot :attr:`SupervisionSession.state` is an immutable
:class:`SessionState` replaced atomically; reading it never blocks. :meth:`subscribe` gives a
bounded :class:`Subscription` that drops its oldest snapshot when the consumer is slow, so the
producer never waits on a consumer.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import enum
import gc
import json
import logging
import math
import queue
import threading
import time
import uuid
from collections import deque
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from functools import cached_property
from types import MappingProxyType
from typing import Any, Protocol

import numpy as np

from ppsr_core.control.gains import Gains
from ppsr_core.control.simulation import BREATHING_KINDS
from ppsr_core.control.simulation import SYNCHRONIZERS as _CORE_SYNCHRONIZERS
from ppsr_core.errors import (
    CancelledError,
    InvalidInputError,
    PPSRError,
    WorkphaseConflictError,
)
from server.store import NotFoundError
from server.traces import summary_of

__all__ = [
    "ABORTABLE",
    "AbortSignal",
    "LEARNED_PATH_MAX_POINTS",
    "LearnedPath",
    "MOVING",
    "STARTABLE",
    "PlanProviderLike",
    "RECOVERED_ACTION",
    "SYNCHRONIZERS",
    "SessionState",
    "Subscription",
    "SupervisionSession",
    "Workphase",
    "record_interrupted_run",
]

logger = logging.getLogger("ppsr.session")


class Workphase(enum.StrEnum):
    """Workphases of the supervision session (the core run's, plus idle and learning)."""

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


#: Workphases in which ``start`` is accepted.
STARTABLE: frozenset[Workphase] = frozenset(
    {Workphase.IDLE, Workphase.ABORTED, Workphase.DONE, Workphase.DEFERRED, Workphase.FAULT}
)
#: Workphases in which something moves (the dashboard enables Abort in these).
MOVING: frozenset[Workphase] = frozenset(
    {
        Workphase.LEARNING,
        Workphase.ARMED,
        Workphase.WAITING_TRIGGER,
        Workphase.INSERTING,
        Workphase.HOLDING,
        Workphase.RETRACTING,
    }
)
#: Workphases in which ``abort`` acts (elsewhere it is a no-op that says so).
ABORTABLE: frozenset[Workphase] = MOVING - {Workphase.RETRACTING}
#: Puncture workphases that ``abort`` turns into a retraction.
_PUNCTURE_ABORTABLE = frozenset(
    {Workphase.ARMED, Workphase.WAITING_TRIGGER, Workphase.INSERTING, Workphase.HOLDING}
)
#: Workphases a run ends in (its worker thread then exits).
_FINAL = frozenset({Workphase.ABORTED, Workphase.DONE, Workphase.DEFERRED, Workphase.FAULT})

#: Breathing of the patient during the puncture (``"trace"``: a recorded ``BreathingTrace``).
BREATHING_MODES: tuple[str, ...] = BREATHING_KINDS
#: The puncture's synchronizers; the first is the default.
SYNCHRONIZERS: tuple[str, ...] = _CORE_SYNCHRONIZERS
SPEED_RANGE: tuple[float, float] = (0.1, 20.0)
ITERATIONS_RANGE: tuple[int, int] = (1, 200)
MAX_SEED = 2**31 - 1


class PlanProviderLike(Protocol):
    """What the session needs from ``server.plans.PlanProvider``."""

    def get(self, plan_id: str) -> tuple[Any, Any]:
        """``(Plan, PlanSpec)`` of a stored plan; KeyError (or NotFoundError) when unknown."""
        ...


# --- immutable snapshot ---------------------------------------------------------------------


def _freeze(obj: Any) -> Any:
    """Deep read-only copy: dicts -> MappingProxyType, lists/arrays -> tuples, numpy -> Python."""
    if isinstance(obj, Mapping):
        return MappingProxyType({str(k): _freeze(v) for k, v in obj.items()})
    if isinstance(obj, np.ndarray):
        return tuple(_freeze(v) for v in obj.tolist())
    if isinstance(obj, list | tuple):
        return tuple(_freeze(v) for v in obj)
    if isinstance(obj, np.floating):
        return float(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj


def _thaw(obj: Any) -> Any:
    """JSON-ready copy of a frozen value (non-finite floats become None)."""
    if isinstance(obj, Mapping):
        return {k: _thaw(v) for k, v in obj.items()}
    if isinstance(obj, tuple | list):
        return [_thaw(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def _vec(values: Any, n: int) -> tuple[float, ...]:
    arr = np.asarray(values, dtype=float).reshape(-1)
    if arr.shape != (n,):
        raise InvalidInputError(f"expected {n} values, got shape {np.shape(values)}")
    return tuple(float(x) for x in arr)


def _finite_errors(errors: Mapping[str, Any]) -> MappingProxyType:
    """Errors with every non-finite number dropped (they must never reach the wire)."""
    out: dict[str, Any] = {}
    for key, value in errors.items():
        if isinstance(value, list | tuple | np.ndarray):
            seq = [float(v) for v in np.asarray(value, dtype=float).reshape(-1)]
            if all(math.isfinite(v) for v in seq):
                out[key] = tuple(seq)
        elif isinstance(value, int | float | np.floating | np.integer) and not isinstance(
            value, bool
        ):
            if math.isfinite(float(value)):
                out[key] = float(value)
    return MappingProxyType(out)


_ZERO3 = (0.0, 0.0, 0.0)
#: Bound on the points of :attr:`LearnedPath.tip_path` (the last iteration, strided).
LEARNED_PATH_MAX_POINTS = 1000


@dataclass(frozen=True)
class LearnedPath:
    """The tip path the ILC learned in a run: FK of the last iteration's joints.

    Published once per run, after learning, as :attr:`SupervisionSession.learned_path` (not
    inside every :class:`SessionState`: it is large and never changes during the run).

    Attributes:
        run_id: The run that learned it.
        plan_id: The plan it was learned over.
        iterations: Learning iterations run.
        t_s: Sample instants of the kept points, shape (M,) [s] (read-only).
        tip_path: Needle tip of the last iteration at those instants, shape (M, 3) [m],
            robot frame (read-only), M <= :data:`LEARNED_PATH_MAX_POINTS`; the first and
            the last sample are always kept.
    """

    run_id: str
    plan_id: str
    iterations: int
    t_s: np.ndarray
    tip_path: np.ndarray

    @classmethod
    def from_learning(
        cls,
        run_id: str,
        plan_id: str,
        learned: Any,
        model: Any,
        *,
        max_points: int = LEARNED_PATH_MAX_POINTS,
    ) -> LearnedPath:
        """Forward kinematics of ``learned.q`` (N, 7), strided to at most ``max_points``.

        Args:
            run_id: The run's id.
            plan_id: The plan's id.
            learned: A ``LearningResult`` (``t`` (N,), ``q`` (N, 7), ``iterations``).
            model: The pinocchio model of the robot (``robot.model``).
            max_points: Bound on the kept points, >= 2.

        Raises:
            InvalidInputError: ``learned.q`` is not (N, 7) with N >= 2, or not finite.
        """
        from ppsr_core.control.kinematics import BatchFrameFK

        if isinstance(max_points, bool) or not isinstance(max_points, int) or max_points < 2:
            raise InvalidInputError(f"max_points must be an int >= 2, got {max_points!r}")
        q = np.asarray(learned.q, dtype=np.float64)
        t = np.asarray(learned.t, dtype=np.float64).reshape(-1)
        if q.ndim != 2 or q.shape[1] != 7 or q.shape[0] < 2 or t.shape != (q.shape[0],):
            raise InvalidInputError(
                f"learned q must be (N, 7) with N >= 2 matching t, got {q.shape} / {t.shape}"
            )
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(t))):
            raise InvalidInputError("learned q and t must be finite")
        n = q.shape[0]
        stride = max(1, math.ceil((n - 1) / (max_points - 1)))
        idx = np.arange(0, n, stride)
        if idx[-1] != n - 1:
            idx = np.append(idx[: max_points - 1], n - 1)
        tip = BatchFrameFK(model, "needle_tip").positions(q[idx])
        t_kept = t[idx].copy()
        tip = np.array(tip, dtype=np.float64)
        t_kept.setflags(write=False)
        tip.setflags(write=False)
        return cls(str(run_id), str(plan_id), int(learned.iterations), t_kept, tip)


@dataclass(frozen=True)
class SessionState:
    """An immutable snapshot of the supervision session, replaced atomically on every publish.

    Attributes:
        seq: Publish counter, strictly increasing.
        t_s: Simulation time on the planning clock [s] (0 while learning).
        wall_time_s: ``time.time()`` of the publish [s].
        workphase: A :class:`Workphase` value.
        plan_id: Plan of the current/last run, or None.
        run_id: Id of the current/last run, or None.
        iteration: Learning iterations finished so far.
        iterations_total: Learning iterations asked for.
        q: Joint positions, 7 values: 6 arm joints [rad] + carriage [m].
        tip: Needle tip, robot frame, 3 values [m].
        skin_marker: Skin marker M2, robot frame, 3 values [m].
        focus: Focus (lesion), robot frame, 3 values [m].
        depth_m: Carriage position (needle travel out of the guide) [m].
        errors: What is meaningful in the workphase, all finite: ``tip_to_focus_mm``,
            ``actuator_error_mm``, ``tip_error_mm``, ``joint_error_rad`` (6), ... (read-only).
        gains: The current gains (``Gains.to_dict()``, read-only).
        history: One read-only record per finished learning iteration (as the ``iterations``
            items of ``ppsr simulate --json``).
        reason: Why the run faulted or was aborted, else None.
        message: The last human-readable event.
        speed: Wall-clock speed factor of the puncture (asked for).
        realtime_factor: Simulated seconds per wall second actually achieved over the last
            half second of the puncture (below ``speed`` when the machine cannot keep up);
            None before the puncture of the current run.
        synchronizer: The synchronizer of the current/last run (``SYNCHRONIZERS``), or None.
        sync_state: The synchronizer's state during the puncture (``PunctureRun.status()``),
            else None.
        breathing_fraction: The synchronizer's estimate of where the patient is in the
            breathing cycle, else None (finite only).
        period_estimate_s: The synchronizer's estimate of the breathing period [s], else None
            (finite only).
    """

    seq: int
    t_s: float
    wall_time_s: float
    workphase: str
    plan_id: str | None
    run_id: str | None
    iteration: int
    iterations_total: int
    q: tuple[float, ...]
    tip: tuple[float, ...]
    skin_marker: tuple[float, ...]
    focus: tuple[float, ...]
    depth_m: float
    errors: Mapping[str, Any] = field(default_factory=lambda: MappingProxyType({}))
    gains: Mapping[str, Any] = field(default_factory=lambda: MappingProxyType({}))
    history: tuple[Mapping[str, Any], ...] = ()
    reason: str | None = None
    message: str = ""
    speed: float = 1.0
    realtime_factor: float | None = None
    synchronizer: str | None = None
    sync_state: str | None = None
    breathing_fraction: float | None = None
    period_estimate_s: float | None = None

    @classmethod
    def initial(cls, q: Iterable[float], tip: Iterable[float], gains: Gains) -> SessionState:
        """The idle snapshot before any run: the robot at ``q`` with its tip at ``tip``."""
        return cls(
            seq=0,
            t_s=0.0,
            wall_time_s=time.time(),
            workphase=Workphase.IDLE.value,
            plan_id=None,
            run_id=None,
            iteration=0,
            iterations_total=0,
            q=_vec(q, 7),
            tip=_vec(tip, 3),
            skin_marker=_ZERO3,
            focus=_ZERO3,
            depth_m=0.0,
            gains=_freeze(gains.to_dict()),
            message="idle: no run yet",
        )

    def to_dict(self, *, history: bool = True) -> dict[str, Any]:
        """JSON-ready dict of every field (``history=False`` leaves the history out and gives
        ``history_length`` and ``last_record`` instead)."""
        out = {
            "seq": self.seq,
            "t_s": self.t_s,
            "wall_time_s": self.wall_time_s,
            "workphase": self.workphase,
            "plan_id": self.plan_id,
            "run_id": self.run_id,
            "iteration": self.iteration,
            "iterations_total": self.iterations_total,
            "q": list(self.q),
            "tip": list(self.tip),
            "skin_marker": list(self.skin_marker),
            "focus": list(self.focus),
            "depth_m": self.depth_m,
            "errors": _thaw(self.errors),
            "gains": _thaw(self.gains),
            "reason": self.reason,
            "message": self.message,
            "speed": self.speed,
            "realtime_factor": self.realtime_factor,
            "synchronizer": self.synchronizer,
            "sync_state": self.sync_state,
            "breathing_fraction": self.breathing_fraction,
            "period_estimate_s": self.period_estimate_s,
        }
        if history:
            out["history"] = _thaw(self.history)
        else:
            out["history_length"] = len(self.history)
            out["last_record"] = _thaw(self.history[-1]) if self.history else None
        return out

    def stream_frame(self) -> dict[str, Any]:
        """The websocket frame: what a headless client animates (no gains, no history)."""
        return {
            "type": "state",
            "seq": self.seq,
            "t_s": self.t_s,
            "wall_time_s": self.wall_time_s,
            "workphase": self.workphase,
            "q": list(self.q),
            "tip": list(self.tip),
            "skin_marker": list(self.skin_marker),
            "focus": list(self.focus),
            "depth_m": self.depth_m,
            "errors": _thaw(self.errors),
            "iteration": self.iteration,
            "iterations_total": self.iterations_total,
            "plan_id": self.plan_id,
            "run_id": self.run_id,
            "reason": self.reason,
            "realtime_factor": self.realtime_factor,
            "sync_state": self.sync_state,
            "breathing_fraction": self.breathing_fraction,
            "period_estimate_s": self.period_estimate_s,
        }

    @cached_property
    def frame_json(self) -> str:
        """:meth:`stream_frame` as JSON, computed once per snapshot and shared by every client."""
        return json.dumps(self.stream_frame(), allow_nan=False, separators=(",", ":"))


# --- subscriptions --------------------------------------------------------------------------


class Subscription:
    """A bounded feed of published snapshots for one consumer.

    The producer appends under a short lock and never waits: when ``maxsize`` snapshots are
    pending, the oldest is dropped (counted in :attr:`dropped`). Thread consumers call
    :meth:`get`; asyncio consumers ``await`` :meth:`aget` (woken through the loop's
    ``call_soon_threadsafe``, never by polling).

    Use as a context manager, or call :meth:`close` when done.
    """

    def __init__(self, maxsize: int, on_close: Callable[[Subscription], None]) -> None:
        if isinstance(maxsize, bool) or not isinstance(maxsize, int) or maxsize < 1:
            raise InvalidInputError(f"maxsize must be a positive integer, got {maxsize!r}")
        self._buf: deque[SessionState] = deque(maxlen=maxsize)
        self._cond = threading.Condition(threading.Lock())
        self._closed = False
        self._on_close = on_close
        self._async_waiter: tuple[asyncio.AbstractEventLoop, asyncio.Event] | None = None
        #: Snapshots dropped because the consumer was slow.
        self.dropped = 0
        #: Snapshots delivered to this subscription (including dropped ones).
        self.published = 0

    @property
    def closed(self) -> bool:
        """True after :meth:`close` (or the session's close)."""
        return self._closed

    @property
    def pending(self) -> int:
        """Snapshots waiting to be read."""
        return len(self._buf)

    def _push(self, state: SessionState) -> None:
        waiter = None
        with self._cond:
            if self._closed:
                return
            if len(self._buf) == self._buf.maxlen:
                self.dropped += 1
            self._buf.append(state)
            self.published += 1
            self._cond.notify()
            waiter, self._async_waiter = self._async_waiter, None
        if waiter is not None:
            _wake(waiter)

    def get(self, timeout: float | None = None) -> SessionState | None:
        """The oldest pending snapshot, waiting up to ``timeout`` seconds (None: forever).

        Returns:
            The snapshot, or None on timeout or once closed.
        """
        with self._cond:
            if not self._cond.wait_for(lambda: self._buf or self._closed, timeout):
                return None
            return self._buf.popleft() if self._buf else None

    def drain(self) -> list[SessionState]:
        """Every pending snapshot, oldest first, without waiting."""
        with self._cond:
            items = list(self._buf)
            self._buf.clear()
            return items

    async def aget(self, timeout: float | None = None) -> SessionState | None:
        """Like :meth:`get`, for asyncio code: awaits without blocking the event loop."""
        loop = asyncio.get_running_loop()
        deadline = None if timeout is None else loop.time() + timeout
        while True:
            with self._cond:
                if self._buf:
                    return self._buf.popleft()
                if self._closed:
                    return None
                event = asyncio.Event()
                self._async_waiter = (loop, event)
            remaining = None if deadline is None else deadline - loop.time()
            if remaining is not None and remaining <= 0:
                with self._cond:
                    self._async_waiter = None
                    return self._buf.popleft() if self._buf else None
            try:
                await asyncio.wait_for(event.wait(), remaining)
            except TimeoutError:
                with self._cond:
                    self._async_waiter = None
                    return self._buf.popleft() if self._buf else None

    def close(self) -> None:
        """Stop receiving snapshots (idempotent); wakes any waiting :meth:`get`/:meth:`aget`."""
        with self._cond:
            if self._closed:
                return
            self._closed = True
            self._cond.notify_all()
            waiter, self._async_waiter = self._async_waiter, None
        if waiter is not None:
            _wake(waiter)
        self._on_close(self)

    def __enter__(self) -> Subscription:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _wake(waiter: tuple[asyncio.AbstractEventLoop, asyncio.Event]) -> None:
    loop, event = waiter
    with contextlib.suppress(RuntimeError):  # the loop was closed meanwhile
        loop.call_soon_threadsafe(event.set)


# --- audit writer ---------------------------------------------------------------------------


class _AuditWriter:
    """Writes audit entries from a queue on its own thread, so the control loop never waits on
    SQLite. :meth:`flush` waits until everything queued so far is written."""

    def __init__(self, store: Any) -> None:
        self._store = store
        self._queue: queue.SimpleQueue[dict[str, Any] | threading.Event | None] = (
            queue.SimpleQueue()
        )
        self._thread = threading.Thread(target=self._loop, name="ppsr-audit", daemon=True)
        self._thread.start()
        self.failures = 0

    def put(self, **entry: Any) -> None:
        self._queue.put(entry)

    def flush(self, timeout: float = 5.0) -> bool:
        if not self._thread.is_alive():
            return False
        done = threading.Event()
        self._queue.put(done)
        return done.wait(timeout)

    def close(self, timeout: float = 5.0) -> None:
        if self._thread.is_alive():
            self._queue.put(None)
            self._thread.join(timeout)

    def _loop(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            if isinstance(item, threading.Event):
                item.set()
                continue
            try:
                self._store.append_audit(**item)
            except Exception:  # the log must never take the control loop down
                self.failures += 1
                logger.exception("audit entry could not be written: %s", item.get("action"))


# --- one run --------------------------------------------------------------------------------


@dataclass
class _Run:
    """Bookkeeping of one run (mutable; owned by the session, read by its worker)."""

    run_id: str
    plan_id: str
    plan: Any
    spec: Any
    actor: str
    iterations: int
    speed: float
    breathing: str
    seed: int
    robot: Any
    synchronizer: str = SYNCHRONIZERS[0]
    trace: Any = None
    """The recorded ``BreathingTrace`` of ``breathing == "trace"``, else None."""
    cancel: threading.Event = field(default_factory=threading.Event)
    wake: threading.Event = field(default_factory=threading.Event)
    finished: threading.Event = field(default_factory=threading.Event)
    abort_actor: str | None = None
    abort_requested_at: float | None = None
    closing: bool = False
    thread: threading.Thread | None = None
    workphase: str = Workphase.IDLE.value
    """The run's own last published workphase (the session's may belong to a newer run)."""


@dataclass(frozen=True)
class AbortSignal:
    """What :meth:`SupervisionSession.signal_abort` did: the workphase it found, when, and the
    run it told to abort (None: nothing was running)."""

    workphase: str
    requested_at: float
    run: _Run | None = field(default=None, repr=False)


# --- the session ----------------------------------------------------------------------------


class SupervisionSession:
    """The one supervision session of the robot (module docstring for the state machine).

    Args:
        store: The :class:`~server.store.Store` (only ``append_audit`` is used).
        plans: ``plans.get(plan_id) -> (Plan, PlanSpec)`` (``server.plans.PlanProvider``).
        robot: The ``PPSRRobot``; each run works on its own ``robot.copy()``.
        audit_actor_default: Actor of the entries the session writes on its own (workphase
            changes the run makes by itself: trigger, done, fault, ...).
        publish_hz: Snapshot rate of the paced puncture [Hz of wall time], >= 60.
        plant: ``PlantConfig`` of the simulated plant (None: the control default).
        puncture_config: ``PunctureConfig`` of phase 2 (hold time, retract speed, sensor-loss
            limits; None: the control default).
        sync_config: ``SyncConfig`` of the synchronizer (None: the control default).
        sensor_factory: ``seed -> LaserSensor`` for phase 2 (None: ``LaserSensor(seed=seed)``);
            fault-injection tests hand in sensors with dropouts here.
        ack_timeout_s: How long a command waits for the worker to act on it [s].
        join_timeout_s: How long :meth:`close` waits for the worker thread [s].

    Thread-safety: every public method may be called from any thread.
    """

    def __init__(
        self,
        *,
        store: Any,
        plans: PlanProviderLike,
        robot: Any,
        audit_actor_default: str = "system",
        publish_hz: float = 100.0,
        plant: Any = None,
        puncture_config: Any = None,
        sync_config: Any = None,
        sensor_factory: Callable[[int], Any] | None = None,
        ack_timeout_s: float = 2.0,
        join_timeout_s: float = 5.0,
    ) -> None:
        if not (isinstance(publish_hz, int | float) and 60.0 <= publish_hz <= 1000.0):
            raise InvalidInputError(f"publish_hz must lie in [60, 1000], got {publish_hz!r}")
        self._store = store
        self._plans = plans
        self._robot = robot
        self._system = str(audit_actor_default)
        self._publish_hz = float(publish_hz)
        self._plant = plant
        self._puncture_config = puncture_config
        self._sync_config = sync_config
        self._sensor_factory = sensor_factory
        self._ack_timeout_s = float(ack_timeout_s)
        self._join_timeout_s = float(join_timeout_s)

        self._gains = Gains()
        self._cmd_lock = threading.RLock()
        self._signal_lock = threading.Lock()
        self._pub_lock = threading.Lock()
        self._phase_cond = threading.Condition(threading.Lock())
        self._subs: tuple[Subscription, ...] = ()
        self._subs_lock = threading.Lock()
        self._run: _Run | None = None
        self._learned_path: LearnedPath | None = None
        self._closed = False
        #: The ``supervision.recovered`` entry written at start-up for a run a crash
        #: interrupted (:func:`record_interrupted_run`), else None.
        self.recovered = record_interrupted_run(store, actor=self._system)
        self._audit = _AuditWriter(store)

        q0 = np.asarray(getattr(robot, "q_home", np.zeros(7)), dtype=float)
        try:
            tip0 = robot.tip_position(q0)
        except Exception:  # a robot without FK still gets a session
            tip0 = np.zeros(3)
        self._state = SessionState.initial(q0, tip0, self._gains)
        if self.recovered is not None:
            d = self.recovered.details
            self._state = dataclasses.replace(
                self._state,
                message=f"idle: the previous run {d.get('run_id')} was interrupted in "
                f"{d.get('last_workphase')} (the server stopped); see the audit log",
            )

    # --- reading ------------------------------------------------------------------------------

    @property
    def state(self) -> SessionState:
        """The latest snapshot (lock-free: one attribute read of an immutable object)."""
        return self._state

    @property
    def learned_path(self) -> LearnedPath | None:
        """The learned tip path of the latest run that finished learning, or None.

        Replaced atomically once per run, after learning and before the run arms (so a
        snapshot in ``armed`` or later finds its run's path here); compare its ``run_id`` with
        :attr:`SessionState.run_id`. Lock-free, read-only arrays.
        """
        return self._learned_path

    @property
    def gains(self) -> Gains:
        """The current gains."""
        return self._gains

    @property
    def workphase(self) -> Workphase:
        """The current workphase."""
        return Workphase(self._state.workphase)

    @property
    def closed(self) -> bool:
        """True after :meth:`close`."""
        return self._closed

    def subscribe(self, maxsize: int = 256) -> Subscription:
        """A bounded, thread-safe feed of every snapshot published from now on.

        Args:
            maxsize: Snapshots kept for a slow consumer before the oldest is dropped.
        """
        sub = Subscription(maxsize, self._unsubscribe)
        with self._subs_lock:
            if self._closed:
                sub._closed = True
                return sub
            self._subs = (*self._subs, sub)
        return sub

    def _unsubscribe(self, sub: Subscription) -> None:
        with self._subs_lock:
            self._subs = tuple(s for s in self._subs if s is not sub)

    def wait_for(
        self, predicate: Callable[[SessionState], bool], timeout: float
    ) -> SessionState | None:
        """Wait until a published snapshot satisfies ``predicate`` (checked on every workphase
        change and every publish); the snapshot, or None on timeout. For tests and tools."""
        deadline = time.monotonic() + timeout
        with self.subscribe(maxsize=4096) as sub:
            state = self._state
            while not predicate(state):
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return None
                got = sub.get(min(remaining, 0.05))
                state = got if got is not None else self._state
            return state

    def flush_audit(self, timeout: float = 5.0) -> bool:
        """Wait until every audit entry queued so far is written; False on timeout."""
        return self._audit.flush(timeout)

    # --- publishing ---------------------------------------------------------------------------

    def _publish(self, **changes: Any) -> SessionState:
        with self._pub_lock:
            old = self._state
            state = dataclasses.replace(old, seq=old.seq + 1, wall_time_s=time.time(), **changes)
            self._state = state
        for sub in self._subs:
            sub._push(state)
        if state.workphase != old.workphase:
            with self._phase_cond:
                self._phase_cond.notify_all()
        return state

    def _change(
        self,
        run: _Run,
        workphase: Workphase,
        *,
        actor: str | None = None,
        cause: str,
        reason: str | None = None,
        message: str | None = None,
        **changes: Any,
    ) -> SessionState:
        """Publish a workphase change at once, then queue its audit entry."""
        before = self._state.workphase
        if message is None:
            message = f"{before} -> {workphase.value}" + (f": {reason}" if reason else "")
        run.workphase = workphase.value  # before the publish: waiters check it on notify
        state = self._publish(workphase=workphase.value, reason=reason, message=message, **changes)
        self._audit.put(
            actor=actor or self._system,
            action="supervision.workphase",
            before=before,
            after=workphase.value,
            details={
                "run_id": run.run_id,
                "plan_id": run.plan_id,
                "cause": cause,
                "reason": reason,
                "t_s": state.t_s,
                "seq": state.seq,
                "depth_m": state.depth_m,
            },
        )
        return state

    def _wait_run(self, run: _Run, predicate: Callable[[str], bool], timeout: float) -> str:
        """Wait until ``run``'s own workphase satisfies ``predicate`` (or it ended); returns it."""
        deadline = time.monotonic() + timeout
        with self._phase_cond:
            while not predicate(run.workphase) and not run.finished.is_set():
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    break
                self._phase_cond.wait(remaining)
            return run.workphase

    # --- commands -----------------------------------------------------------------------------

    def start(
        self,
        plan_id: str,
        actor: str,
        *,
        iterations: int = 20,
        speed: float = 1.0,
        breathing: str | None = None,
        seed: int = 0,
        gains: Mapping[str, Any] | None = None,
        synchronizer: str = SYNCHRONIZERS[0],
        breathing_trace: Any = None,
    ) -> dict[str, Any]:
        """Start a run: learning over the plan, then the synchronized puncture.

        Args:
            plan_id: A stored plan's id.
            actor: Who asks (token name; ``"viewer:<name>"`` from the dashboard).
            iterations: Learning iterations, 1..200.
            speed: Wall-clock speed factor of the puncture, 0.1..20 (2 = twice real time).
            breathing: ``"regular"`` (the plan's model), ``"irregular"`` (seeded) or
                ``"trace"`` (``breathing_trace``); None: ``"trace"`` with a trace, else
                ``"regular"``.
            seed: Seed of the irregular breathing and the sensor noise, >= 0.
            gains: Gain overrides for this and later runs (validated by ``Gains.replace``).
            synchronizer: One of :data:`SYNCHRONIZERS` (``"adaptive"``, ``"fixed"``).
            breathing_trace: A ``ppsr_core.physiology.BreathingTrace`` replayed during the
                puncture (implies ``breathing="trace"``), or None.

        Returns:
            ``{"action": "start", "run_id", "plan_id", "from", "to", ..., "synchronizer",
            "breathing_trace"}`` (the trace as its summary, ``server.traces.trace_summary``).

        Raises:
            InvalidInputError: Bad arguments or gains (422).
            NotFoundError: Unknown plan (404).
            WorkphaseConflictError: The workphase does not allow a start (409).
        """
        try:
            breathing, trace = _check_breathing(breathing, breathing_trace)
            synchronizer = _check_synchronizer(synchronizer)
            return self._start(
                plan_id, actor, iterations, speed, breathing, seed, gains, synchronizer, trace
            )
        except (PPSRError, NotFoundError) as exc:
            self._audit_refusal("supervision.start", actor, exc, plan_id=str(plan_id)[:64])
            raise

    def _audit_refusal(self, action: str, actor: str, exc: Exception, **details: Any) -> None:
        """A refused command is audited too (who tried what, in which workphase, and why)."""
        code = getattr(exc, "code", "not_found")
        self._audit.put(
            actor=actor,
            action=action,
            before=self._state.workphase,
            after=None,
            details={"refused": code, "message": str(exc)[:500], **details},
        )
        self._audit.flush(self._ack_timeout_s)

    def _start(
        self,
        plan_id: str,
        actor: str,
        iterations: int,
        speed: float,
        breathing: str,
        seed: int,
        gains: Mapping[str, Any] | None,
        synchronizer: str,
        trace: Any,
    ) -> dict[str, Any]:
        iterations = _check_int("iterations", iterations, *ITERATIONS_RANGE)
        seed = _check_int("seed", seed, 0, MAX_SEED)
        speed = _check_speed(speed)
        if not isinstance(plan_id, str) or not plan_id:
            raise InvalidInputError("plan_id must be a non-empty string", field="plan_id")
        if gains is not None:
            _apply_gains(self._gains, gains)  # validate before the (slow) plan lookup
        self._check_startable()
        try:
            plan, spec = self._plans.get(plan_id)
        except NotFoundError:
            raise
        except LookupError:
            raise NotFoundError("plan", plan_id) from None
        with self._cmd_lock:
            before = self._check_startable()
            previous = self._run
            if previous is not None and previous.thread is not None:
                previous.thread.join(self._join_timeout_s)  # it has ended; let it return
                if previous.thread.is_alive():
                    raise WorkphaseConflictError(
                        "the previous run is still stopping; try again in a moment",
                        workphase=before.value,
                        allowed=sorted(w.value for w in STARTABLE),
                    )
            if gains is not None:
                self._gains = _apply_gains(self._gains, gains)
            run = _Run(
                run_id=uuid.uuid4().hex,
                plan_id=plan_id,
                plan=plan,
                spec=spec,
                actor=actor,
                iterations=iterations,
                speed=speed,
                breathing=breathing,
                seed=seed,
                robot=self._robot.copy() if hasattr(self._robot, "copy") else self._robot,
                synchronizer=synchronizer,
                trace=trace,
            )
            self._run = run
            feasible = bool(getattr(plan, "feasible", True))
            trace_info = None if trace is None else summary_of(trace)
            details = {
                "run_id": run.run_id,
                "plan_id": plan_id,
                "iterations": iterations,
                "speed": speed,
                "breathing": breathing,
                "seed": seed,
                "synchronizer": synchronizer,
                "breathing_trace": trace_info,
                "plan_feasible": feasible,
                "gains_overrides": None if gains is None else dict(gains),
            }
            self._audit.put(
                actor=actor,
                action="supervision.start",
                before=before.value,
                after=Workphase.LEARNING.value,
                details=details,
            )
            self._change(
                run,
                Workphase.LEARNING,
                actor=actor,
                cause="start",
                message=f"learning: {iterations} iteration(s) over plan {plan_id}",
                plan_id=plan_id,
                run_id=run.run_id,
                iteration=0,
                iterations_total=iterations,
                history=(),
                errors=MappingProxyType({}),
                speed=speed,
                realtime_factor=None,
                synchronizer=synchronizer,
                sync_state=None,
                breathing_fraction=None,
                period_estimate_s=None,
                gains=_freeze(self._gains.to_dict()),
                t_s=0.0,
                **_pose_at_start(plan),
            )
            run.thread = threading.Thread(
                target=self._worker, args=(run,), name=f"ppsr-run-{run.run_id[:8]}", daemon=True
            )
            run.thread.start()
        self._audit.flush(self._ack_timeout_s)
        return {
            "action": "start",
            "run_id": run.run_id,
            "plan_id": plan_id,
            "from": before.value,
            "to": Workphase.LEARNING.value,
            "iterations": iterations,
            "speed": speed,
            "breathing": breathing,
            "seed": seed,
            "synchronizer": synchronizer,
            "breathing_trace": trace_info,
            "plan_feasible": feasible,
            "message": f"learning started: {iterations} iteration(s), then the puncture at "
            f"speed x{speed:g}",
        }

    def _check_startable(self) -> Workphase:
        if self._closed:
            raise WorkphaseConflictError(
                "the supervision session is shut down",
                workphase=self._state.workphase,
                allowed=sorted(w.value for w in STARTABLE),
            )
        current = Workphase(self._state.workphase)
        if current not in STARTABLE:
            raise WorkphaseConflictError(
                f"cannot start in workphase {current.value}: abort the current run first, or "
                "wait until it is done",
                workphase=current.value,
                allowed=sorted(w.value for w in STARTABLE),
            )
        return current

    def signal_abort(self, actor: str) -> AbortSignal:
        """The fast half of :meth:`abort`: tell the running run to abort NOW, without waiting
        and without the command lock (safe on an event loop). Idempotent; :meth:`abort` calls
        it first, and the route calls it on the event loop before handing the rest (waiting
        for the run to act, the audit entry) to a thread."""
        t0 = time.perf_counter()
        state = self._state
        run = self._run
        current = state.workphase
        if (
            run is None
            or run.finished.is_set()
            or run.run_id != state.run_id
            or Workphase(current) not in ABORTABLE
        ):
            return AbortSignal(current, t0, None)
        with self._signal_lock:
            if run.abort_actor is None:
                run.abort_actor = actor
                run.abort_requested_at = t0
        run.cancel.set()
        run.wake.set()
        return AbortSignal(current, t0, run)

    def abort(self, actor: str, *, signal: AbortSignal | None = None) -> dict[str, Any]:
        """Abort from any workphase; says what it did.

        During learning: cancels it (-> aborted). From armed to holding: the needle retracts to
        zero depth at the run's safe speed while the arm tracks the skin marker (-> retracting,
        then aborted). Otherwise (idle, retracting, aborted, done, fault): a no-op that says so.

        Args:
            actor: Who asks (token name; ``"viewer:<name>"`` from the dashboard).
            signal: The result of an earlier :meth:`signal_abort` for this request (None: it
                is signalled here).

        Returns:
            ``{"action": "cancel_learning" | "retract" | "none", "from", "to", "message",
            "run_id", "ack_ms"}`` (``to`` is the run's workphase once it acted on the abort).
        """
        signal = signal if signal is not None else self.signal_abort(actor)
        current = Workphase(signal.workphase)
        run = signal.run
        with self._cmd_lock:
            if run is None:
                why = {
                    Workphase.RETRACTING: "already retracting to zero depth",
                    Workphase.ABORTED: "already aborted; the needle is at zero depth",
                    Workphase.IDLE: "nothing is running",
                    Workphase.DONE: "the run is done; nothing moves",
                    Workphase.DEFERRED: "the run was deferred; the needle never moved",
                    Workphase.FAULT: "the run ended in fault; nothing moves",
                }.get(current, "nothing to abort")
                result = {
                    "action": "none",
                    "from": current.value,
                    "to": current.value,
                    "run_id": self._state.run_id,
                    "message": f"abort ignored: {why}",
                }
            else:
                if current == Workphase.LEARNING:
                    action = "cancel_learning"
                    reached = self._wait_run(
                        run, lambda wp: wp != Workphase.LEARNING.value, self._ack_timeout_s
                    )
                else:
                    action = "retract"
                    reached = self._wait_run(
                        run,
                        lambda wp: Workphase(wp) not in _PUNCTURE_ABORTABLE,
                        self._ack_timeout_s,
                    )
                if action == "retract" and reached == Workphase.RETRACTING.value:
                    message = "retracting the needle to zero depth; the arm tracks the skin marker"
                elif reached == Workphase.ABORTED.value:
                    message = "aborted; the needle is at zero depth"
                else:
                    message = f"abort requested; workphase is now {reached}"
                result = {
                    "action": action,
                    "from": current.value,
                    "to": reached,
                    "run_id": run.run_id,
                    "message": message,
                }
            result["ack_ms"] = 1e3 * (time.perf_counter() - signal.requested_at)
            self._audit.put(
                actor=actor,
                action="supervision.abort",
                before=result["from"],
                after=result["to"],
                details={k: v for k, v in result.items() if k not in ("from", "to")},
            )
        self._audit.flush(self._ack_timeout_s)
        return result

    def update_gains(self, patch: Mapping[str, Any], actor: str) -> dict[str, Any]:
        """Change some gains (validated by ``Gains.replace``).

        Feedback gains (``Gains.LIVE``) are read at every control step of the puncture and
        before every learning iteration; learning gains (``Gains.NEXT_UPDATE``) take effect at
        the next ILC update, i.e. from the next iteration.

        Returns:
            ``{"gains": {...}, "applied_live": [...], "from_next_iteration": [...],
            "workphase", "message"}``.

        Raises:
            InvalidInputError: Not a mapping, empty, unknown names or out of range (422).
        """
        try:
            if not isinstance(patch, Mapping) or not patch:
                raise InvalidInputError("give at least one gain to change, as name -> value")
            after = _apply_gains(self._gains, patch)
        except InvalidInputError as exc:
            names = sorted(str(k) for k in patch)[:32] if isinstance(patch, Mapping) else []
            self._audit_refusal("supervision.gains", actor, exc, names=names)
            raise
        with self._cmd_lock:
            before = self._gains
            after = _apply_gains(before, patch)
            self._gains = after
            names = sorted(patch)
            live = [n for n in names if n in Gains.LIVE]
            later = [n for n in names if n not in Gains.LIVE]
            workphase = self._state.workphase
            if workphase == Workphase.LEARNING.value:
                note = (
                    "learning: feedback gains apply from the next iteration (an iteration runs "
                    "with one set), learning gains at the next ILC update"
                )
            elif Workphase(workphase) in MOVING:
                note = (
                    "puncture: feedback gains apply at the next control step; learning gains "
                    "from the next run's learning"
                )
            else:
                note = "stored: they apply from the next start"
            self._publish(
                gains=_freeze(after.to_dict()), message=f"gains changed: {', '.join(names)}"
            )
            before_d, after_d = before.to_dict(), after.to_dict()
            self._audit.put(
                actor=actor,
                action="supervision.gains",
                before=json.dumps({n: before_d[n] for n in names}, allow_nan=False),
                after=json.dumps({n: after_d[n] for n in names}, allow_nan=False),
                details={
                    "workphase": workphase,
                    "applied_live": live,
                    "from_next_iteration": later,
                    "run_id": self._state.run_id,
                },
            )
        self._audit.flush(self._ack_timeout_s)
        return {
            "gains": after.to_dict(),
            "applied_live": live,
            "from_next_iteration": later,
            "workphase": workphase,
            "message": note,
        }

    def close(self) -> None:
        """Stop the worker thread (bounded by ``join_timeout_s``), write the pending audit
        entries and close every subscription. Idempotent; used at app shutdown."""
        with self._cmd_lock:
            if self._closed:
                return
            self._closed = True
            run = self._run
            if run is not None and not run.finished.is_set():
                run.closing = True
                run.cancel.set()
                run.wake.set()
        if run is not None and run.thread is not None:
            run.thread.join(self._join_timeout_s)
            if run.thread.is_alive():
                logger.error("supervision worker did not stop within %.1f s", self._join_timeout_s)
        self._audit.close(self._join_timeout_s)
        with self._subs_lock:
            subs, self._subs = self._subs, ()
        for sub in subs:
            sub.close()

    # --- the worker ---------------------------------------------------------------------------

    def _worker(self, run: _Run) -> None:
        try:
            learned = self._learn(run)
            if learned is not None:
                self._puncture(run, learned)
        except PPSRError as exc:
            self._fault(run, exc.message, code=exc.code)
        except Exception as exc:  # a bug must end in fault with a reason, never a dead thread
            logger.exception("supervision run %s failed", run.run_id)
            self._fault(run, f"internal error: {type(exc).__name__}: {exc}", code="internal")
        finally:
            run.finished.set()
            with self._phase_cond:
                self._phase_cond.notify_all()

    def _fault(self, run: _Run, reason: str, *, code: str) -> None:
        if Workphase(self._state.workphase) in _FINAL and self._state.run_id == run.run_id:
            return
        self._change(run, Workphase.FAULT, cause=code, reason=reason)

    def _end_on_cancel(self, run: _Run, where: str) -> None:
        if run.abort_actor is not None:
            self._change(
                run,
                Workphase.ABORTED,
                actor=run.abort_actor,
                cause="abort",
                reason=f"aborted by {run.abort_actor} during {where}",
            )
        else:
            self._change(
                run, Workphase.ABORTED, cause="shutdown", reason=f"server shutdown during {where}"
            )

    def _learn(self, run: _Run) -> Any:
        from ppsr_core.control.ilc import learn

        history: list[Mapping[str, Any]] = []

        def on_iteration(record: Any) -> None:
            d = record.to_dict()
            history.append(_freeze(d))
            self._publish(
                iteration=int(d["iteration"]),
                history=tuple(history),
                errors=_finite_errors(
                    {
                        "tip_error_mm": d["tip_error_max_mm"],
                        "actuator_error_mm": d["actuator_error_max_mm"],
                        "joint_error_rad": d["joint_error_max_rad"],
                    }
                ),
                message=(
                    f"iteration {d['iteration']}/{run.iterations}: tip error "
                    f"{d['tip_error_max_mm']:.3f} mm, actuator error "
                    f"{d['actuator_error_max_mm']:.3f} mm"
                ),
            )

        try:
            return learn(
                run.plan,
                iterations=run.iterations,
                robot=run.robot,
                plant=self._plant,
                on_iteration=on_iteration,
                cancel=run.cancel,
                gains_provider=lambda: self._gains,
            )
        except CancelledError:
            self._end_on_cancel(run, "learning")
            return None

    def _puncture(self, run: _Run, learned: Any) -> None:
        """Phase 2: the core ``PunctureRun`` stepped in wall-clock ticks (module docstring)."""
        from ppsr_core.control.puncture import PunctureRun
        from ppsr_core.control.simulation import patient_physiology

        if run.closing or run.abort_actor is not None:  # asked while the last iteration ended
            self._end_on_cancel(run, "learning")
            return
        model = getattr(run.robot, "model", None)
        if model is not None:
            try:
                self._learned_path = LearnedPath.from_learning(
                    run.run_id, run.plan_id, learned, model
                )
            except PPSRError as exc:  # the path is for display; the run goes on without it
                logger.warning("run %s: learned path not published: %s", run.run_id, exc)
        puncture = PunctureRun(
            run.plan,
            learned,
            robot=run.robot,
            physiology=patient_physiology(run.plan, run.breathing, run.seed, trace=run.trace),
            sensor=(self._sensor_factory or _default_sensor)(run.seed),
            gains=lambda: self._gains,
            sync=self._sync_config,
            config=self._puncture_config,
            synchronizer=run.synchronizer,
        )
        # Collect the learning's garbage now, while nothing moves: a full collection (~50 ms
        # here) during the paced puncture would delay an abort by as much.
        gc.collect()
        if run.closing or run.abort_actor is not None:  # asked while phase 2 was being set up
            self._end_on_cancel(run, "learning")
            return
        tracker = _PunctureView(run.plan, puncture)
        self._change(
            run,
            Workphase(puncture.phase),
            cause="learned",
            message=f"armed after {learned.iterations} iteration(s): waiting for the breathing "
            "wave peak",
            **tracker.snapshot(),
        )
        self._paced_loop(run, puncture, tracker)

    def _paced_loop(self, run: _Run, puncture: Any, tracker: _PunctureView) -> None:
        """Step the puncture in wall-clock ticks until it ends (module docstring)."""
        period = 1.0 / self._publish_hz
        dt = float(puncture.dt_s)
        speed = run.speed
        abort_sent = False
        phase = puncture.phase
        sim_target = puncture.t_s
        next_tick = time.perf_counter() + period
        pace_wall, pace_sim, pace = time.perf_counter(), puncture.t_s, float(speed)
        while True:
            if run.wake.is_set():
                run.wake.clear()
                if run.closing:
                    self._finish_on_close(run, puncture, tracker)
                    return
                if run.abort_actor is not None and not abort_sent:
                    abort_sent = True
                    puncture.abort(f"by {run.abort_actor}")
                    phase = self._step_and_report(run, puncture, tracker, phase, abort_sent)
                    if puncture.done:
                        return
            sim_target += period * speed
            while puncture.t_s + 0.5 * dt < sim_target and not puncture.done:
                phase = self._step_and_report(run, puncture, tracker, phase, abort_sent)
                # Offer the GIL after every step: a request or a stream frame waiting for it
                # gets it within one control step instead of the interpreter's 5 ms switch
                # interval (a few microseconds per step when nobody waits).
                time.sleep(0)
                if run.wake.is_set():
                    break
                if time.perf_counter() >= next_tick:  # publish on time even when behind
                    break
            if puncture.done:
                return
            # Behind schedule: catch up by at most one tick's worth, else fall behind (a slow
            # machine slows the puncture down; it never bursts through it).
            sim_target = min(sim_target, puncture.t_s + period * speed)
            now = time.perf_counter()
            if now - pace_wall >= _PACE_WINDOW_S:
                pace = (puncture.t_s - pace_sim) / (now - pace_wall)
                pace_wall, pace_sim = now, puncture.t_s
            self._publish(realtime_factor=pace, **tracker.snapshot())
            now = time.perf_counter()
            if now < next_tick:
                run.wake.wait(next_tick - now)
                next_tick += period
            else:
                # Behind: still release the GIL for a moment every tick, so the API, the
                # stream and the viewer stay responsive while the simulation runs flat out.
                run.wake.wait(_MIN_IDLE_S)
                next_tick = time.perf_counter() + period

    def _step_and_report(
        self, run: _Run, puncture: Any, tracker: _PunctureView, phase: str, abort_sent: bool
    ) -> str:
        """One control step; a workphase change is published at once (and audited)."""
        new = puncture.step(1)
        if new == phase:
            return phase
        cause, actor, reason = _cause(phase, new, puncture, run if abort_sent else None)
        message = _MESSAGES.get(new, new)
        if new == Workphase.HOLDING.value and puncture.tip_to_focus_mm is not None:
            message += f" (tip to focus {puncture.tip_to_focus_mm:.2f} mm)"
        if reason:
            message += f": {reason}"
        self._change(
            run,
            Workphase(new),
            actor=actor,
            cause=cause,
            reason=reason,
            message=message,
            **tracker.snapshot(),
        )
        return new

    def _finish_on_close(self, run: _Run, puncture: Any, tracker: _PunctureView) -> None:
        """Server shutdown mid-puncture: retract at the run's safe speed without pacing
        (bounded in wall time), then record the end."""
        puncture.abort("server shutdown")
        deadline = time.perf_counter() + 0.5 * self._join_timeout_s
        while not puncture.done and time.perf_counter() < deadline:
            puncture.step(50)
        final = Workphase(puncture.phase) if puncture.done else Workphase.ABORTED
        reason = "server shutdown" + ("" if puncture.done else " (retraction cut short)")
        self._change(run, final, cause="shutdown", reason=reason, **tracker.snapshot())


#: Least idle time per tick of the paced puncture when it runs behind schedule [s].
_MIN_IDLE_S = 0.001
#: Window over which ``realtime_factor`` is measured [s of wall time].
_PACE_WINDOW_S = 0.5

_MESSAGES = {
    "waiting_trigger": "waiting for the breathing wave peak (trigger)",
    "inserting": "triggered on the wave peak: inserting after the delay",
    "holding": "insertion complete: holding the tip on the focus",
    "done": "done",
    "deferred": "deferred: no safe moment to insert in the time allowed; the needle never moved",
    "retracting": "retracting the needle to zero depth; the arm tracks the skin marker",
    "aborted": "aborted: needle at zero depth, the arm holds",
    "fault": "fault",
}


def _cause(
    old: str, new: str, puncture: Any, aborted_by: _Run | None
) -> tuple[str, str | None, str | None]:
    """``(cause, actor, reason)`` of a core workphase change (actor None: the system)."""
    fault = puncture.fault_reason
    abort_actor = aborted_by.abort_actor if aborted_by is not None else None
    if new == "retracting":
        if abort_actor is not None and (fault or "").startswith("abort"):
            return "abort", abort_actor, f"aborted by {abort_actor} while {old}"
        return f"fault:{fault}", None, f"{fault}: retracting before the fault stop"
    if new == "aborted":
        who = abort_actor or "system"
        return (
            ("retracted" if old == "retracting" else "abort"),
            abort_actor,
            (f"aborted by {who} while {old}" if old != "retracting" else f"aborted by {who}"),
        )
    if new == "fault":
        return f"fault:{fault}", None, str(fault or "fault")
    if new == "deferred":
        return "deferred", None, str(fault) if fault else None
    return (
        {
            "waiting_trigger": "armed",
            "inserting": "trigger",
            "holding": "insertion_complete",
            "done": "hold_complete",
        }.get(new, new),
        None,
        None,
    )


class _PunctureView:
    """Snapshot fields of a running ``PunctureRun`` (robot frame, SI; errors all finite)."""

    def __init__(self, plan: Any, puncture: Any) -> None:
        self._plan = plan
        self._run = puncture
        self._dt = float(plan.dt_s)
        self._n = int(plan.n_samples)

    def snapshot(self) -> dict[str, Any]:
        run = self._run
        status = run.status()
        t = float(run.t_s)
        ts = np.array([t])
        q = np.asarray(run.q, dtype=float)
        tip = np.asarray(status["tip_m"], dtype=float)
        errors: dict[str, Any] = {"tip_to_focus_mm": status["tip_to_focus_now_mm"]}
        if status.get("tip_to_focus_mm") is not None:
            errors["tip_to_focus_final_mm"] = status["tip_to_focus_mm"]
        if status.get("m2_axis_error_mm") is not None:
            errors["m2_axis_error_mm"] = status["m2_axis_error_mm"]
        if status.get("depth_ref_m") is not None:
            errors["actuator_error_mm"] = 1e3 * abs(float(status["depth_ref_m"]) - float(q[6]))
        t_robot = status.get("t_robot_s")
        if t_robot is not None and 0.0 <= t_robot <= self._plan.duration_s:
            i = min(int(round(t_robot / self._dt)), self._n - 1)
            errors["tip_error_mm"] = 1e3 * float(np.linalg.norm(tip - self._plan.tip_d[i]))
            errors["joint_error_rad"] = np.abs(self._plan.q_d[i, :6] - q[:6])
            if "actuator_error_mm" not in errors:
                errors["actuator_error_mm"] = 1e3 * abs(float(self._plan.q_d[i, 6] - q[6]))
        out: dict[str, Any] = {
            "t_s": t,
            "q": _vec(q, 7),
            "tip": _vec(tip, 3),
            "skin_marker": _vec(run.physiology.skin_marker(ts)[0], 3),
            "focus": _vec(run.physiology.focus(ts)[0], 3),
            "depth_m": float(q[6]),
            "errors": _finite_errors(errors),
        }
        if "sync_state" in status:
            state = status["sync_state"]
            out["sync_state"] = None if state is None else str(state)
        for key in _SYNC_NUMBERS:
            if key in status:
                out[key] = _finite_or_none(status[key])
        return out


#: Numbers of ``PunctureRun.status()`` copied into the snapshot as they are (finite or None).
_SYNC_NUMBERS = ("breathing_fraction", "period_estimate_s")


def _finite_or_none(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, int | float | np.floating | np.integer):
        return None
    f = float(value)
    return f if math.isfinite(f) else None


# --- crash recovery -------------------------------------------------------------------------

#: Audit action of a supervision run found interrupted at start-up.
RECOVERED_ACTION = "supervision.recovered"
_ENDED = frozenset({Workphase.IDLE.value, *(w.value for w in _FINAL)})
_NEEDLE_OUT = frozenset(
    {Workphase.INSERTING.value, Workphase.HOLDING.value, Workphase.RETRACTING.value}
)


def record_interrupted_run(store: Any, actor: str = "system") -> Any:
    """Record, once, a supervision run that the previous process left in flight.

    Reads the audit log newest first: when the latest ``supervision.workphase`` entry is not
    idle/aborted/done/fault and no ``supervision.recovered`` entry came after it, the run never
    recorded its end (the process died), and a ``supervision.recovered`` entry is appended:
    before = that workphase, after = ``failed``, details ``run_id``, ``plan_id``,
    ``last_workphase``, ``last_t_s``, ``last_depth_m`` (as audited at that last change: the
    depth at the crash itself is unknown), ``needle_may_be_inserted``, ``last_entry_id``,
    ``reason``. Entries still queued in the audit writer when the process died are lost, so
    the last workphase may lag the real one by a few milliseconds.

    Args:
        store: The :class:`~server.store.Store` (``list_audit``, ``append_audit``).
        actor: Actor of the entry.

    Returns:
        The appended ``AuditEntry``, or None (nothing was interrupted, or the log could not be
        read: logged, never raised, so a damaged log never stops the server from starting).
    """
    try:
        offset = 0
        while True:
            page = store.list_audit(action="supervision", limit=200, offset=offset)
            for entry in page.items:
                if entry.action == RECOVERED_ACTION:
                    return None
                if entry.action != "supervision.workphase":
                    continue
                if entry.after in _ENDED:
                    return None
                details = entry.details or {}
                return store.append_audit(
                    actor=actor,
                    action=RECOVERED_ACTION,
                    before=entry.after,
                    after="failed",
                    details={
                        "run_id": details.get("run_id"),
                        "plan_id": details.get("plan_id"),
                        "last_workphase": entry.after,
                        "last_t_s": details.get("t_s"),
                        "last_depth_m": details.get("depth_m"),
                        "needle_may_be_inserted": entry.after in _NEEDLE_OUT,
                        "last_entry_id": entry.id,
                        "last_at": entry.at,
                        "reason": "server restarted while the supervision run was in flight",
                    },
                )
            offset += len(page.items)
            if not page.items or offset >= page.total:
                return None
    except Exception:
        logger.exception("could not check the audit log for an interrupted supervision run")
        return None


# --- helpers --------------------------------------------------------------------------------


def _default_sensor(seed: int) -> Any:
    from ppsr_core.physiology.sensor import LaserSensor

    return LaserSensor(seed=seed)


def _check_int(name: str, value: Any, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise InvalidInputError(f"{name} must be an integer, got {value!r}", field=name)
    if not lo <= int(value) <= hi:
        raise InvalidInputError(
            f"{name} must lie in [{lo}, {hi}], got {value}", field=name, min=lo, max=hi
        )
    return int(value)


def _check_breathing(breathing: Any, trace: Any) -> tuple[str, Any]:
    """``(breathing, trace)`` resolved: a trace implies ``"trace"``; ``"trace"`` needs one."""
    if trace is not None:
        if breathing not in (None, "trace"):
            raise InvalidInputError(
                f"breathing {breathing!r} cannot be combined with a breathing trace",
                field="breathing",
            )
        from ppsr_core.physiology import BreathingTrace

        if not isinstance(trace, BreathingTrace):
            raise InvalidInputError(
                f"breathing_trace must be a BreathingTrace, got {type(trace).__name__}",
                field="breathing_trace",
            )
        return "trace", trace
    breathing = "regular" if breathing is None else breathing
    if breathing not in BREATHING_MODES:
        raise InvalidInputError(
            f"breathing must be one of {', '.join(BREATHING_MODES)}, got {breathing!r}",
            field="breathing",
            allowed=list(BREATHING_MODES),
        )
    if breathing == "trace":
        raise InvalidInputError('breathing "trace" needs a breathing trace', field="breathing")
    return breathing, None


def _check_synchronizer(value: Any) -> str:
    if value not in SYNCHRONIZERS:
        raise InvalidInputError(
            f"synchronizer must be one of {', '.join(SYNCHRONIZERS)}, got {value!r}",
            field="synchronizer",
            allowed=list(SYNCHRONIZERS),
        )
    return str(value)


def _check_speed(value: Any) -> float:
    lo, hi = SPEED_RANGE
    if isinstance(value, bool) or not isinstance(value, int | float | np.floating):
        raise InvalidInputError(f"speed must be a number, got {value!r}", field="speed")
    f = float(value)
    if not (math.isfinite(f) and lo <= f <= hi):
        raise InvalidInputError(
            f"speed must lie in [{lo:g}, {hi:g}], got {value}", field="speed", min=lo, max=hi
        )
    return f


def _apply_gains(gains: Gains, patch: Mapping[str, Any]) -> Gains:
    if not isinstance(patch, Mapping):
        raise InvalidInputError("gains must be a mapping of names to values")
    return gains.replace(**{str(k): v for k, v in patch.items()})


def _pose_at_start(plan: Any) -> dict[str, Any]:
    """The snapshot fields of the plan's initial pose (the robot waits there while learning)."""
    q = np.asarray(plan.q_d[0], dtype=float)
    return {
        "q": _vec(q, 7),
        "tip": _vec(plan.tip_d[0], 3),
        "skin_marker": _vec(plan.skin_marker[0], 3),
        "focus": _vec(plan.focus[0], 3),
        "depth_m": float(q[6]),
    }
