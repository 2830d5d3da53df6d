"""The supervision session's facade: commands (start, abort, gains, close) and the state the
faces read; the run itself executes in the controller process
(:mod:`server.supervision.controller`), whose events this module turns into published
snapshots and audit entries (the server is the store's only writer).

Part of :mod:`server.supervision` (its package docstring has the state machine and timing).
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import logging
import pickle
import threading
import time
import uuid
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any, Protocol

import numpy as np

from ppsr_core import validation
from ppsr_core.control.gains import Gains
from ppsr_core.control.plant import PlantConfig
from ppsr_core.control.puncture import PunctureConfig
from ppsr_core.control.stability import check_stable
from ppsr_core.control.synchronizer import SyncConfig
from ppsr_core.errors import InvalidInputError, PPSRError, WorkphaseConflictError
from ppsr_core.protocols import RobotLike
from server.store import NotFoundError, Store
from server.supervision.audit import AuditWriter, record_interrupted_run, remove_record
from server.supervision.channel import CONTROLLER_TIMEOUT_S, HEARTBEAT_TIMEOUT_S, operator_address
from server.supervision.controller import (
    DEADLINE_FAULT_TICKS,
    ControllerConfig,
    ControllerInfo,
    ControllerLink,
    RunOrder,
)
from server.supervision.operator import OperatorConfig, OperatorEndpoint, OperatorLink
from server.supervision.pubsub import Subscription
from server.supervision.state import (
    ABORTABLE,
    BREATHING_MODES,
    FINAL,
    ITERATIONS_RANGE,
    MAX_SEED,
    MOVING,
    SPEED_RANGE,
    STARTABLE,
    SYNCHRONIZERS,
    LearnedPath,
    SessionState,
    Workphase,
    _freeze,
    _vec,
    abort_acted,
    abort_action,
    abort_answer,
    abort_ignored,
    change_message,
    controller_changes,
)
from server.traces import summary_of

logger = logging.getLogger("ppsr.session")

#: The controller's allowed silence while learning [s] (``SupervisionSession._busy``).
LEARNING_SILENCE_S = 10.0


class PlanProviderLike(Protocol):
    """What the session needs from ``server.plans.PlanProvider``."""

    def get(self, plan_id: str) -> tuple[Any, Any]:
        """``(Plan, PlanSpec)`` of a stored plan; KeyError (or NotFoundError) when unknown."""
        ...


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
    synchronizer: str = SYNCHRONIZERS[0]
    trace: Any = None
    """The recorded ``BreathingTrace`` of ``breathing == "trace"``, else None."""
    finished: threading.Event = field(default_factory=threading.Event)
    """Set when the controller reported the run's end (or the controller was lost)."""
    abort_actor: str | None = None
    abort_requested_at: float | None = None
    abort_timeline: dict[str, float] = field(default_factory=dict)
    """Monotonic stamps of the abort's way to the stream (:meth:`SupervisionSession.note_sent`)."""
    history: list[Mapping[str, Any]] = field(default_factory=list)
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
            It runs in the controller process, so it must be picklable (a module-level
            function or a ``functools.partial``).
        ack_timeout_s: How long a command waits for the controller to act on it [s].
        join_timeout_s: How long :meth:`close` waits for the controller process [s].
        heartbeat_timeout_s: Server silence after which the controller aborts the run [s].
        controller_timeout_s: Controller silence (during a run) after which the server faults
            the run and kills the controller [s].
        deadline_fault_ticks: Late ticks in a row that fault a run paced at speed <= 1
            (0: never).
        realtime: Let the controller ask for ``SCHED_FIFO`` during a puncture paced at
            speed <= 1.
        controller_cpu: The CPU the controller process keeps to (``server/cpus.py``), or None.
        record_dir: Where the controller leaves its dead-man records (None: ``controller/``
            beside the store's database file; no records for an in-memory store).
        start_timeout_s: How long a start waits for a controller that is still starting [s].
        operator: Serve the abort and the stream from an operator process of their own
            (``server.supervision.operator``) on this endpoint, or None (no such process).
        loop: The API's event loop, which then reads the controller's events itself (a frame
            reaches the streams without a thread hand-over; ``ControllerLink``), or None (a
            drain thread reads them). The "ended" handler, which waits for the audit writer,
            runs on the drain thread either way. With a loop, the methods that wait for the
            controller (:meth:`start`, :meth:`abort`, :meth:`wait_for`) must not be called
            on its thread, which would then wait for itself (the routes run them in the
            thread pool); :meth:`close` may.

    Thread-safety: every public method may be called from any thread.
    """

    def __init__(
        self,
        *,
        store: Store,
        plans: PlanProviderLike,
        robot: RobotLike,
        audit_actor_default: str = "system",
        publish_hz: float = 100.0,
        plant: PlantConfig | None = None,
        puncture_config: PunctureConfig | None = None,
        sync_config: SyncConfig | None = None,
        sensor_factory: Callable[[int], Any] | None = None,
        ack_timeout_s: float = 2.0,
        join_timeout_s: float = 5.0,
        heartbeat_timeout_s: float = HEARTBEAT_TIMEOUT_S,
        controller_timeout_s: float = CONTROLLER_TIMEOUT_S,
        deadline_fault_ticks: int = DEADLINE_FAULT_TICKS,
        realtime: bool = True,
        controller_cpu: int | None = None,
        record_dir: str | Path | None = None,
        start_timeout_s: float = 60.0,
        loop: asyncio.AbstractEventLoop | None = None,
        operator: OperatorEndpoint | None = None,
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
        if record_dir is None and store.path is not None:
            record_dir = store.path.parent / "controller"
        self._record_dir = None if record_dir is None else Path(record_dir)
        self.recovered = record_interrupted_run(
            store, actor=self._system, record_dir=self._record_dir
        )
        self._audit = AuditWriter(store)
        self._controller_config = ControllerConfig(
            robot=robot,
            publish_hz=self._publish_hz,
            plant=plant,
            puncture_config=puncture_config,
            sync_config=sync_config,
            sensor_factory=sensor_factory,
            heartbeat_timeout_s=float(heartbeat_timeout_s),
            record_dir=None if self._record_dir is None else str(self._record_dir),
            deadline_fault_ticks=int(deadline_fault_ticks),
            realtime=bool(realtime),
            cpu=None if controller_cpu is None else int(controller_cpu),
            operator_address=None if operator is None else operator_address(uuid.uuid4().hex),
        )
        try:
            pickle.dumps(self._controller_config)
        except (pickle.PicklingError, AttributeError, TypeError) as exc:
            raise InvalidInputError(
                "the robot, configs and sensor_factory go to the controller process and must be "
                f"picklable (a module-level function or functools.partial): {exc}"
            ) from None
        self._controller_timeout_s = float(controller_timeout_s)
        self._start_timeout_s = float(start_timeout_s)
        self._loop = loop
        self._info = ControllerInfo()
        self._link: ControllerLink | None = None

        q0 = np.asarray(robot.q_home, dtype=float)
        tip0 = robot.tip_position(q0)
        self._state = SessionState.initial(q0, tip0, self._gains)
        if self.recovered is not None:
            d = self.recovered.details
            self._state = dataclasses.replace(
                self._state,
                message=f"idle: the previous run {d.get('run_id')} was interrupted in "
                f"{d.get('last_workphase')} (the server stopped); see the audit log",
            )
        self._operator: OperatorLink | None = None
        address = self._controller_config.operator_address
        if operator is not None and address is not None:
            self._operator = OperatorLink(
                OperatorConfig(
                    address=address,
                    tokens=dict(operator.tokens),
                    stream_hz=float(operator.stream_hz),
                    ack_timeout_s=self._ack_timeout_s,
                    controller_cpu=self._controller_config.cpu,
                ),
                operator.listener,
                operator.url,
                snapshot=lambda: self._state,
                on_message=self._on_operator,
            )
        self._spawn()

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

    def _publish(self, _forward: bool = True, **changes: Any) -> SessionState:
        """Publish ``changes``; those the session makes itself (``_forward``: not a relay of
        the controller's, which the operator process gets from the controller) go to the
        operator process too, in publish order."""
        with self._pub_lock:
            old = self._state
            state = dataclasses.replace(old, seq=old.seq + 1, wall_time_s=time.time(), **changes)
            self._state = state
            operator = self._operator
            if _forward and operator is not None:
                operator.forward(changes)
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
        _forward: bool = True,
        **changes: Any,
    ) -> SessionState:
        """Publish a workphase change at once, then queue its audit entry."""
        before = self._state.workphase
        if message is None:
            message = change_message(before, workphase.value, reason)
        run.workphase = workphase.value  # before the publish: waiters check it on notify
        state = self._publish(
            _forward, workphase=workphase.value, reason=reason, message=message, **changes
        )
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
            synchronizer = validation.choice("synchronizer", synchronizer, SYNCHRONIZERS)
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
        lo, hi = ITERATIONS_RANGE
        iterations = validation.integer(
            "iterations", iterations, ge=lo, le=hi, whole_floats=False, key="field"
        )
        seed = validation.integer("seed", seed, ge=0, le=MAX_SEED, whole_floats=False, key="field")
        speed = validation.in_range("speed", speed, *SPEED_RANGE)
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
        # the gains this run would start with, against the rate its loops run at (422 naming
        # the gain, the rate and the limit, before the controller is asked for anything)
        check_stable(_apply_gains(self._gains, gains or {}), spec.control_rate_hz)
        link = self._ready_link()
        with self._cmd_lock:
            before = self._check_startable()
            previous = self._run
            if previous is not None:
                # its final workphase is published; the controller's "ended" follows at once
                if not previous.finished.wait(self._join_timeout_s):
                    raise WorkphaseConflictError(
                        "the previous run is still stopping; try again in a moment",
                        workphase=before.value,
                        allowed=sorted(w.value for w in STARTABLE),
                    )
            if gains is not None:
                self._gains = check_stable(
                    _apply_gains(self._gains, gains), spec.control_rate_hz
                )  # again under the lock: a gains PATCH may have come in between
            else:
                check_stable(self._gains, spec.control_rate_hz)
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
                breathing=breathing,
                seed=seed,
                breathing_signal=None,
                gains=_freeze(self._gains.to_dict()),
                t_s=0.0,
                **_pose_at_start(plan),
            )
            order = RunOrder(
                run_id=run.run_id,
                plan_id=plan_id,
                plan=plan,
                iterations=iterations,
                speed=speed,
                breathing=breathing,
                seed=seed,
                synchronizer=synchronizer,
                trace=trace,
                gains=self._gains,
            )
            if not link.send("start", order):
                self._lost_run(run, f"the controller could not take the run: {link.lost}")
        self._audit.flush(self._ack_timeout_s)
        # the answer says what the audit entry says (the gain overrides stay in the audit)
        answer = {k: v for k, v in details.items() if k != "gains_overrides"}
        return {
            "action": "start",
            "from": before.value,
            "to": Workphase.LEARNING.value,
            **answer,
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
            first = run.abort_actor is None
            if first:
                run.abort_actor = actor
                run.abort_requested_at = t0
                run.abort_timeline = {"handler": time.monotonic()}
        link = self._link
        if first and link is not None:
            link.send("abort", run.run_id, run.abort_actor)
            run.abort_timeline["command_written"] = time.monotonic()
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
                result = abort_ignored(current.value, self._state.run_id)
            else:
                action = abort_action(current.value)
                reached = self._wait_run(
                    run, lambda wp: abort_acted(action, wp), self._ack_timeout_s
                )
                result = abort_answer(action, current.value, reached, run.run_id)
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
            InvalidInputError: Not a mapping, empty, unknown names or out of range (422);
                ``UnstableGainsError`` when a run is in flight and the new set is unstable at
                its plan's control rate (422, naming the gain, the rate and the limit).
        """
        try:
            if not isinstance(patch, Mapping) or not patch:
                raise InvalidInputError("give at least one gain to change, as name -> value")
            after = self._check_run_rate(_apply_gains(self._gains, patch))
        except InvalidInputError as exc:
            names = sorted(str(k) for k in patch)[:32] if isinstance(patch, Mapping) else []
            self._audit_refusal("supervision.gains", actor, exc, names=names)
            raise
        with self._cmd_lock:
            before = self._gains
            try:  # again under the lock: the run (and its rate) may have changed meanwhile
                after = self._check_run_rate(_apply_gains(before, patch))
            except InvalidInputError as exc:
                self._audit_refusal("supervision.gains", actor, exc, names=sorted(patch)[:32])
                raise
            self._gains = after
            if self._link is not None:
                self._link.send("gains", after)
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

    def _check_run_rate(self, gains: Gains) -> Gains:
        """``gains``, refused (``UnstableGainsError``, 422) when a run is in flight and they
        are unstable at its plan's control rate. Without a run the next start checks them."""
        run = self._run
        if run is not None and not run.finished.is_set() and run.spec is not None:
            check_stable(gains, run.spec.control_rate_hz)
        return gains

    def close(self) -> None:
        """Stop the controller (a run in flight retracts and ends; bounded by
        ``join_timeout_s``), write the pending audit entries and close every subscription.
        Idempotent; used at app shutdown."""
        with self._cmd_lock:
            if self._closed:
                return
            self._closed = True
            run, link = self._run, self._link
        if self._operator is not None:
            self._operator.close()
        if link is not None:
            link.close(self._join_timeout_s)
        if run is not None and not run.finished.is_set():
            self._lost_run(run, "server shutdown: the controller did not report the run's end")
        self._audit.close(self._join_timeout_s)
        with self._subs_lock:
            subs, self._subs = self._subs, ()
        for sub in subs:
            sub.close()

    # --- the controller process ---------------------------------------------------------------

    def controller_info(self) -> dict[str, Any]:
        """The controller process now: pid, priority, deadline figures, ... (a copy)."""
        info = self._info
        link = self._link
        info.alive = link is not None and link.alive
        if link is not None:
            info.heartbeat_worst_gap_ms = 1e3 * link.worst_beat_gap_s
        return info.to_dict()

    def _spawn(self) -> ControllerLink:
        """Start a controller process (returns at once; it says ``hello`` when ready)."""
        if self._link is not None:
            self._info.restarts += 1
        link = ControllerLink(
            self._controller_config,
            on_event=self._on_event,
            on_lost=self._on_lost,
            busy=self._busy,
            loop=self._loop,
            off_loop=("ended",),
        )
        self._link = link
        self._info.pid, self._info.ready = link.pid, False
        return link

    def _ready_link(self) -> ControllerLink:
        """The controller, started again if it was lost, once it is ready for a run."""
        with self._cmd_lock:
            link = self._link
            if link is None or link.lost is not None or not link.process.is_alive():
                link = self._spawn()
        if not link.ready.wait(self._start_timeout_s):
            raise WorkphaseConflictError(
                f"the controller process is not ready after {self._start_timeout_s:g} s",
                workphase=self._state.workphase,
                allowed=sorted(w.value for w in STARTABLE),
            )
        return link

    def _busy(self) -> float | None:
        """The controller's allowed silence now: ``controller_timeout_s`` during the paced
        puncture (a frame every tick), :data:`LEARNING_SILENCE_S` while learning (its set-up
        between two cancel checks can take a while), None without a run."""
        run = self._run
        if run is None or run.finished.is_set():
            return None
        if run.workphase == Workphase.LEARNING.value:
            return max(LEARNING_SILENCE_S, self._controller_timeout_s)
        return self._controller_timeout_s

    def _current(self, run_id: str | None) -> _Run | None:
        run = self._run
        if run is None or run.run_id != run_id or run.finished.is_set():
            return None
        return run

    def note_sent(self, state: SessionState, woken: float) -> None:
        """The stream sent ``state`` (woken at monotonic ``woken``): the first ``retracting``
        frame of an abort completes the abort's timeline (``controller_info()["last_abort"]``)."""
        run = self._run
        if state.workphase != Workphase.RETRACTING.value or run is None:
            return
        timeline = run.abort_timeline
        if run.run_id != state.run_id or "published" not in timeline or "ws_sent" in timeline:
            return
        timeline["stream_woken"] = woken
        timeline["ws_sent"] = time.monotonic()
        self._note_abort(timeline)

    def _note_abort(self, timeline: Mapping[str, float]) -> None:
        """``controller.last_abort``: the last abort's way, whichever process took it (an
        abort the operator process took has no ``handler`` stamp here: its timeline comes
        from there)."""
        relative = _relative_ms(timeline)
        if relative:
            self._info.last_abort = relative

    # --- the operator process -----------------------------------------------------------------

    def operator_info(self) -> dict[str, Any] | None:
        """The operator process (``server.supervision.operator``) now, or None without one."""
        operator = self._operator
        return None if operator is None else operator.info.to_dict()

    def _on_operator(self, message: tuple[Any, ...]) -> None:
        """A message of the operator process (on its link's thread)."""
        kind = message[0]
        operator = self._operator
        if kind == "abort":
            _, actor, result = message
            run = self._current(result.get("run_id"))
            if run is not None and result.get("action") != "none":
                with self._signal_lock:
                    if run.abort_actor is None:
                        run.abort_actor = str(actor)
            if operator is not None:
                operator.info.aborts += 1
            self._audit.put(
                actor=str(actor),
                action="supervision.abort",
                before=result["from"],
                after=result["to"],
                details={
                    **{k: v for k, v in result.items() if k not in ("from", "to")},
                    "via": "operator",
                },
            )
        elif kind == "abort_timeline":
            self._note_abort(message[2])
        elif kind == "abort_request" and operator is not None:
            # no controller on the operator's socket: abort as the REST route does, answer back
            _, request, actor = message

            def abort() -> None:
                operator.answer(request, self.abort(str(actor)))

            threading.Thread(target=abort, name="ppsr-operator-abort", daemon=True).start()

    def _on_event(self, message: tuple[Any, ...]) -> None:
        """A controller event (on the event loop when the session has one, else on the link's
        drain thread; "ended" always on the drain thread)."""
        t_read = time.monotonic()
        kind = message[0]
        if kind == "hello":
            info = self._info
            info.priority = dict(message[1])
            info.pid, info.ready = info.priority.get("pid"), True
            link = self._link
            if link is not None and link.start_latency_s is not None:
                info.start_latency_ms = 1e3 * link.start_latency_s
            logger.info(
                "controller process %s ready in %.0f ms: %s",
                info.pid,
                info.start_latency_ms or 0.0,
                info.priority.get("priority"),
            )
        elif kind in ("alive", "bye"):
            self._info.stats = message[1]
        elif kind == "publish":
            _, run_id, changes, stats = message
            self._info.stats = stats
            if self._current(run_id) is not None:
                self._publish(False, **controller_changes(changes))
        elif kind == "change":
            _, run_id, ev = message
            self._info.stats = ev["stats"]
            run = self._current(run_id)
            if run is None:
                return
            timeline = ev.get("abort_timeline")
            if timeline is not None:
                run.abort_timeline.update(timeline, server_read=t_read)
            self._change(
                run,
                Workphase(ev["workphase"]),
                actor=ev["actor"],
                cause=ev["cause"],
                reason=ev["reason"],
                message=ev["message"],
                _forward=False,
                **controller_changes(ev["changes"]),
            )
            if timeline is not None:
                run.abort_timeline["published"] = time.monotonic()
                self._note_abort(run.abort_timeline)
            if ev["workphase"] == Workphase.FAULT.value:
                self._info.last_fault = ev["reason"]
        elif kind == "iteration":
            _, run_id, record, changes = message
            run = self._current(run_id)
            if run is None:
                return
            run.history.append(_freeze(record))
            self._publish(False, history=tuple(run.history), **controller_changes(changes))
        elif kind == "abort_timeline":
            run = self._current(message[1])
            if run is not None:
                run.abort_timeline.update(message[2])
        elif kind == "learned_path":
            _, run_id, iterations, t_s, tip = message
            run = self._current(run_id)
            if run is None:
                return
            t_s.setflags(write=False)
            tip.setflags(write=False)
            self._learned_path = LearnedPath(run_id, run.plan_id, int(iterations), t_s, tip)
        elif kind == "ended":
            _, run_id, stats = message
            self._info.stats = stats
            run = self._run
            if run is not None and run.run_id == run_id:
                if self._record_dir is not None:
                    # the server got the run's end over the channel: the dead-man record,
                    # if the controller left one, is no longer needed once it is audited
                    self._audit.flush(self._ack_timeout_s)
                    remove_record(self._record_dir, run_id)
                self._end(run)

    def _end(self, run: _Run) -> None:
        run.finished.set()
        with self._phase_cond:
            self._phase_cond.notify_all()

    def _on_lost(self, why: str) -> None:
        """The controller died or hung (on the link's drain thread): fault the run in flight."""
        link = self._link
        if link is not None and link.lost is None:
            return  # an older controller, already replaced
        self._info.last_fault = why
        self._info.ready = False
        run = self._run
        if run is not None and not run.finished.is_set():
            self._lost_run(run, why)

    def _lost_run(self, run: _Run, why: str) -> None:
        workphase = run.workphase
        if Workphase(workphase) not in FINAL:
            needle = (
                "; the needle may still be inserted"
                if workphase in ("inserting", "holding", "retracting")
                else ""
            )
            self._change(
                run,
                Workphase.FAULT,
                cause="controller_lost",
                reason=f"{why} while {workphase}{needle}",
            )
        self._end(run)


def _relative_ms(timeline: Mapping[str, float]) -> dict[str, float]:
    """An abort's timeline as milliseconds since the handler got it, in time order (the
    ``seen_asleep`` and ``acted_t_s`` entries as they are; ``handler_at``: the handler's
    ``time.monotonic()`` [s])."""
    t0 = timeline.get("handler")
    if t0 is None:
        return {}
    plain = {k: float(v) for k, v in timeline.items() if k in ("seen_asleep", "acted_t_s")}
    plain["handler_at"] = float(t0)
    stamps = sorted(
        ((k, 1e3 * (v - t0)) for k, v in timeline.items() if k not in plain), key=lambda kv: kv[1]
    )
    return {**dict(stamps), **plain}


# --- helpers --------------------------------------------------------------------------------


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
    breathing = validation.choice(
        "breathing", "regular" if breathing is None else breathing, BREATHING_MODES
    )
    if breathing == "trace":
        raise InvalidInputError('breathing "trace" needs a breathing trace', field="breathing")
    return breathing, None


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
