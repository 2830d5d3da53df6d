"""The controller process: learning and the paced puncture of a supervised run, away from the
API process's GIL.

Process model: one controller process per session (i.e. per server), started with the
``forkserver`` method (the server has threads; the fork server preloads numpy, pinocchio and
the control modules once, so a (re)start costs tens of milliseconds instead of the seconds a
``spawn`` takes to import them) and reused across runs; it is started again only after it died
or was killed for hanging. The channel is ``server.supervision.channel`` (commands and the
heartbeat in, events out; neither side ever waits on the other).

In the controller (:func:`controller_main`):

* idle: waits on the command pipe, says it is alive every ``channel.ALIVE_PERIOD_S``;
* learning as fast as the machine allows (at the ordinary policy, niced), cancellable every
  ``ilc.CHECK_EVERY`` steps, one ``iteration`` event per finished iteration;
* the puncture paced against the monotonic clock: every tick of ``1 / publish_hz`` it steps
  the 1 kHz ``PunctureRun`` up to the tick's simulated target, publishes one state frame and
  sleeps until the next deadline (waiting on the command pipe, so a command wakes it). It never
  spins: a tick that runs behind still sleeps :data:`MIN_IDLE_FRACTION` of a period. The
  command counter is read at every control step, so an abort is acted on within one step.
  Raised priority during a puncture paced in real time, at speed <= 1 (``SCHED_FIFO``
  :data:`RT_PRIORITY` where allowed). Faster than real time there is no deadline to keep (no
  deadline fault either) and the loop runs flat out: it stays at the ordinary policy, niced,
  for under ``SCHED_FIFO`` it held its CPU for all but :data:`MIN_IDLE_FRACTION` of every
  tick, and any ordinary thread woken there (the server's, a client's) waited up to a tick
  (abort -> first retracting frame at speed 20, 30 aborts a run, side by side: p99 17.9 and
  59.0 ms under ``SCHED_FIFO``, 12.4 and 14.6 ms without). On its own CPU where there are
  two or more (``ControllerConfig.cpu``, ``server/cpus.py``);
* deadlines: a tick is LATE when it finishes (steps done, frame published) after its deadline;
  late ticks and the steps done in them are counted and sent with every frame, with where a
  late tick's time went (``server.supervision.ticktime``: running, waiting for a CPU, or
  neither). At speed <= 1 (real time is expected) :data:`DEADLINE_FAULT_TICKS` late ticks in a
  row fault the run;
* dead-man: no server heartbeat for ``heartbeat_timeout_s``, or the command pipe closed (the
  server died): the needle retracts at once (``PunctureRun.abort``, stepped without pacing), the
  run ends in ``fault`` and a JSON record goes to ``record_dir`` (the next server start audits
  it: ``server.supervision.audit.record_interrupted_run``). With the server gone the process
  then exits.

The store is never touched here: every event goes to the server, the only writer.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import json
import logging
import math
import os
import pickle
import queue
import select
import threading
import time
import traceback
from collections.abc import Callable, Collection, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ppsr_core.control.gains import Gains
from ppsr_core.errors import CancelledError, PPSRError
from server.cpus import widen
from server.supervision.audit import RECORD_PREFIX
from server.supervision.channel import (
    ALIVE_PERIOD_S,
    HEARTBEAT_PERIOD_S,
    HEARTBEAT_TIMEOUT_S,
    LEARNING_HEARTBEAT_TIMEOUT_S,
    EventReader,
    EventWriter,
    OperatorSocket,
    SharedFlags,
    enlarge_pipe,
)
from server.supervision.state import LEARNED_PATH_MAX_POINTS, Workphase, _vec
from server.supervision.state import finite_errors as _finite_errors
from server.supervision.ticktime import LateTicks, ThreadTimes

logger = logging.getLogger("ppsr.controller")

# On ControllerLink's hand-off queue, after the last message the loop handed over: the loop
# gave the event pipe back to the drain thread (_RELEASED), or read its end (_EOF).
_RELEASED: tuple[Any, ...] = ("released",)
_EOF: tuple[Any, ...] = ("eof",)

#: Real-time priority of the paced puncture (``SCHED_FIFO``; modest: 1..99).
RT_PRIORITY = 10
#: Niceness asked for when a real-time policy is refused.
NICE = -10
#: Least sleep of a tick that runs behind, as a fraction of the tick period.
MIN_IDLE_FRACTION = 0.2
#: After an abort's first retracting frame is sent: how long the controller waits on the command
#: pipe before stepping the retraction on, so the server can deliver the frame [s].
ABORT_HANDOFF_S = 0.002
#: Late ticks in a row that fault a run paced at speed <= 1.
DEADLINE_FAULT_TICKS = 50
#: The messages the operator process gets too: what its snapshot of the session is made of.
OPERATOR_KINDS = frozenset({"publish", "change", "iteration", "abort_timeline"})
#: Window over which ``realtime_factor`` is measured [s of wall time].
PACE_WINDOW_S = 0.5
#: Modules the fork server imports once for every controller it starts.
PRELOAD = (
    "numpy",
    "pinocchio",
    "ppsr_core.robot",
    "ppsr_core.control.ilc",
    "ppsr_core.control.puncture",
    "ppsr_core.control.simulation",
    "ppsr_core.control.kinematics",
    "server.supervision.controller",
)


@dataclass(frozen=True)
class ControllerConfig:
    """What a controller process keeps for its whole life (pickled once, at start).

    Attributes:
        robot: The ``PPSRRobot``; every run works on its own ``robot.copy()``.
        publish_hz: Tick rate of the paced puncture [Hz].
        plant: ``PlantConfig`` or None.
        puncture_config: ``PunctureConfig`` or None.
        sync_config: ``SyncConfig`` or None.
        sensor_factory: ``seed -> LaserSensor`` (picklable) or None.
        heartbeat_timeout_s: Server silence that aborts the run [s].
        learning_heartbeat_timeout_s: The same while learning (never below
            ``heartbeat_timeout_s``) [s].
        record_dir: Where dead-man records go (None: not written).
        deadline_fault_ticks: Late ticks in a row that fault a run at speed <= 1 (0: never).
        realtime: Ask for ``SCHED_FIFO`` during a puncture paced at speed <= 1.
        cpu: The CPU the process keeps to (``server/cpus.py``), or None (any).
        operator_address: The operator process's socket (``channel.operator_address``), or
            None (no operator process).
    """

    robot: Any
    publish_hz: float = 100.0
    plant: Any = None
    puncture_config: Any = None
    sync_config: Any = None
    sensor_factory: Callable[[int], Any] | None = None
    heartbeat_timeout_s: float = HEARTBEAT_TIMEOUT_S
    learning_heartbeat_timeout_s: float = LEARNING_HEARTBEAT_TIMEOUT_S
    record_dir: str | None = None
    deadline_fault_ticks: int = DEADLINE_FAULT_TICKS
    realtime: bool = True
    cpu: int | None = None
    operator_address: str | None = None


@dataclass(frozen=True)
class RunOrder:
    """One run, as the ``start`` command carries it."""

    run_id: str
    plan_id: str
    plan: Any
    iterations: int
    speed: float
    breathing: str
    seed: int
    synchronizer: str
    trace: Any
    gains: Gains


@dataclass
class TickStats:
    """Deadline bookkeeping of the paced puncture (cumulative over the process's life)."""

    ticks: int = 0
    late_ticks: int = 0
    steps: int = 0
    late_steps: int = 0
    consecutive_late: int = 0
    worst_late_ms: float = 0.0
    dropped_frames: int = 0
    #: State frames the operator process's socket did not take (``channel.OperatorSocket``).
    operator_dropped_frames: int = 0
    #: Where the late ticks' time went (``server.supervision.ticktime``).
    late: LateTicks = field(default_factory=LateTicks)

    def to_dict(self) -> dict[str, Any]:
        return {
            "ticks": self.ticks,
            "deadline_misses": self.late_ticks,
            "steps": self.steps,
            "late_steps": self.late_steps,
            "late_step_fraction": (self.late_steps / self.steps) if self.steps else 0.0,
            "worst_late_ms": self.worst_late_ms,
            "dropped_frames": self.dropped_frames,
            "operator_dropped_frames": self.operator_dropped_frames,
            "late_ticks": self.late.to_dict(),
        }


def priority_info(realtime: bool, cpu: int | None = None) -> dict[str, Any]:
    """Raise this process's priority where the OS allows it, and keep it to ``cpu`` (None:
    any CPU); what it got.

    ``SCHED_FIFO`` is only tried here (and dropped again at once): the controller switches to
    it for each puncture paced at speed <= 1 (:class:`_Priority`), never while learning flat
    out. The niceness (:data:`NICE`) and the CPU are kept for the process's life.
    """
    info: dict[str, Any] = {"pid": os.getpid(), "realtime": False, "rt_priority": None}
    try:
        os.nice(NICE - os.nice(0))
    except (PermissionError, OSError):
        pass
    info["nice"] = os.nice(0)
    if realtime and hasattr(os, "sched_setscheduler"):
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(RT_PRIORITY))
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
            info.update(realtime=True, rt_priority=RT_PRIORITY)
        except (PermissionError, OSError) as exc:
            info["realtime_refused"] = str(exc)
    info["cpu"] = None
    if cpu is not None:
        refused = widen({int(cpu)})
        if refused is None:
            info["cpu"] = int(cpu)
        else:
            info["cpu_refused"] = refused
    if cpu is None:
        where = ""
    elif info["cpu"] is not None:
        where = f", on CPU {cpu}"
    else:
        where = f" (CPU {cpu} refused: {info['cpu_refused']})"
    info["priority"] = (
        f"SCHED_FIFO {RT_PRIORITY} during a puncture paced at speed <= 1, nice {info['nice']} "
        f"otherwise{where}"
        if info["realtime"]
        else f"nice {info['nice']} (no real-time policy: {info.get('realtime_refused', 'off')})"
        f"{where}"
    )
    return info


class _Priority:
    """``SCHED_FIFO`` for the duration of a ``with`` block (no-op where refused)."""

    def __init__(self, enabled: bool) -> None:
        self._enabled = enabled

    def __enter__(self) -> None:
        if self._enabled:
            with contextlib.suppress(OSError):
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(RT_PRIORITY))

    def __exit__(self, *exc: object) -> None:
        if self._enabled:
            with contextlib.suppress(OSError):
                os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


def controller_main(config: ControllerConfig, commands: Any, events: Any, block: Any) -> None:
    """Entry point of the controller process (``multiprocessing`` target).

    Args:
        config: The process's :class:`ControllerConfig`.
        commands: Read end of the command pipe (``multiprocessing.connection.Connection``).
        events: Write end of the event pipe (its file descriptor is written raw).
        block: The shared ``RawArray`` of :class:`~server.supervision.channel.SharedFlags`.
    """
    _Controller(config, commands, events, block).serve()


class _Stop(Exception):
    """The run must stop now (raised out of learning's cancel check)."""


class _Controller:
    def __init__(self, config: ControllerConfig, commands: Any, events: Any, block: Any) -> None:
        self.config = config
        self.cmd = commands
        self._events_conn = events  # keeps the descriptor open
        self.out = EventWriter(events.fileno())
        self.flags = SharedFlags(block)
        self.op = OperatorSocket(config.operator_address)
        self.op.connect()
        self.seen = self.flags.commands()
        self.gains = Gains()
        self.stats = TickStats()
        self.info = priority_info(config.realtime, config.cpu)
        self.order: RunOrder | None = None
        self.pending: RunOrder | None = None
        self.abort_actor: str | None = None
        self.early_abort: str | None = None
        #: Monotonic stamps of the abort in flight (``abort_timeline`` of the retracting event).
        self.abort_timeline: dict[str, float] = {}
        self.draining_asleep = False
        self.closing = False
        self.server_gone = False
        self.workphase = Workphase.IDLE.value
        self.last_alive = 0.0

    # --- channel ------------------------------------------------------------------------------

    def drain(self, timeout: float = 0.0) -> None:
        """Read every pending command (waiting up to ``timeout`` for the first)."""
        self.seen = self.flags.commands()
        self.draining_asleep = timeout > 0.0
        try:
            op = self.op.fileno()
            if timeout > 0.0 and op is not None:  # asleep: woken by either channel
                select.select([self.cmd.fileno(), op], [], [], timeout)
                timeout = 0.0
            while self.cmd.poll(timeout):
                timeout = 0.0
                self.on_command(self.cmd.recv())
        except (EOFError, OSError):
            self.server_gone = True
        for command in self.op.commands():
            self.on_operator(command)

    def commands_waiting(self) -> bool:
        """At every control step: one shared-memory read, and one ``poll`` of the operator
        socket when there is one."""
        return self.flags.commands() != self.seen or self.op.readable()

    def check(self) -> None:
        """At every control step: the channels read only when a command waits."""
        if self.commands_waiting():
            self.drain()

    def on_operator(self, command: Mapping[str, Any]) -> None:
        """A command from the operator process: an abort (the only one it sends)."""
        run_id, actor = command.get("run_id"), command.get("actor")
        if command.get("kind") == "abort" and isinstance(run_id, str) and isinstance(actor, str):
            self.on_command(("abort", run_id, actor))

    def on_command(self, message: tuple[Any, ...]) -> None:
        kind = message[0]
        if kind == "start":
            self.pending = message[1]
        elif kind == "abort":
            order = self.order
            if order is not None and message[1] == order.run_id and self.abort_actor is None:
                self.abort_actor = str(message[2])
                self.abort_timeline = {
                    "controller_seen": time.monotonic(),
                    "seen_asleep": float(self.draining_asleep),
                }
            elif self.pending is not None and message[1] == self.pending.run_id:
                self.early_abort = str(message[2])  # before the run began: applied at its start
        elif kind == "gains":
            self.gains = message[1]
        elif kind == "close":
            self.closing = True

    def lost(self, *, learning: bool = False) -> str | None:
        """Why the server counts as gone (pipe closed, heartbeat too old), else None; while
        ``learning`` the heartbeat may be ``learning_heartbeat_timeout_s`` old."""
        if self.server_gone or self.out.broken:
            return "server process gone"
        age = self.flags.heartbeat_age()
        limit = self.config.heartbeat_timeout_s
        if learning:
            limit = max(limit, self.config.learning_heartbeat_timeout_s)
        if age > limit:
            return f"server heartbeat lost ({1e3 * age:.0f} ms > {1e3 * limit:.0f} ms)"
        return None

    def send(self, *message: Any, droppable: bool = False) -> None:
        data = pickle.dumps(message, protocol=pickle.HIGHEST_PROTOCOL)
        self.out.send_pickled(data, droppable=droppable)
        if message[0] in OPERATOR_KINDS:
            self.op.send(data, droppable=droppable)
        self.stats.dropped_frames = self.out.dropped
        self.stats.operator_dropped_frames = self.op.dropped

    def alive(self) -> None:
        now = time.monotonic()
        if now - self.last_alive >= ALIVE_PERIOD_S:
            self.last_alive = now
            self.send("alive", self.stats.to_dict(), droppable=True)
            if self.op.connect():
                self.op.flush()
        else:
            self.out.flush()

    # --- life ---------------------------------------------------------------------------------

    def serve(self) -> None:
        logger.info("controller %d: %s", os.getpid(), self.info["priority"])
        self.send("hello", self.info)
        while not self.closing and not self.server_gone:
            self.drain(ALIVE_PERIOD_S)
            self.alive()
            order, self.pending = self.pending, None
            if order is not None and not self.closing:
                self.run(order)
            if self.out.broken:
                break
        self.send("bye", self.stats.to_dict())
        deadline = time.monotonic() + 1.0
        while self.out.pending and not self.out.broken and time.monotonic() < deadline:
            time.sleep(0.001)
            self.out.flush()

    def run(self, order: RunOrder) -> None:
        self.order, self.abort_actor, self.early_abort = order, self.early_abort, None
        self.abort_timeline = {"controller_seen": time.monotonic()} if self.abort_actor else {}
        self.gains = order.gains
        self.workphase = Workphase.LEARNING.value
        self.depth_m, self.t_s = 0.0, 0.0
        try:
            learned = self.learn(order)
            if learned is not None:
                self.puncture(order, learned)
        except PPSRError as exc:
            self.change(Workphase.FAULT, cause=exc.code, reason=exc.message)
        except Exception as exc:  # a bug must end in fault with a reason, never a dead process
            traceback.print_exc()
            self.change(
                Workphase.FAULT,
                cause="internal",
                reason=f"internal error: {type(exc).__name__}: {exc}",
            )
        finally:
            self.send("ended", order.run_id, self.stats.to_dict())
            self.order = None

    # --- events -------------------------------------------------------------------------------

    def change(
        self,
        workphase: Workphase,
        *,
        cause: str,
        actor: str | None = None,
        reason: str | None = None,
        message: str | None = None,
        **changes: Any,
    ) -> None:
        """A workphase change: sent at once, never dropped."""
        run_id = self.order.run_id if self.order is not None else None
        self.workphase = workphase.value
        event = {
            "workphase": workphase.value,
            "cause": cause,
            "actor": actor,
            "reason": reason,
            "message": message,
            "changes": changes,
            # the counters as of this change: a run's final workphase and the deadline misses
            # that ended it reach the server together ("ended" follows, but not before it)
            "stats": self.stats.to_dict(),
        }
        timeline = self.abort_timeline
        if cause == "abort" and timeline and "produced" not in timeline:
            timeline["produced"] = time.monotonic()
            event["abort_timeline"] = dict(timeline)
        self.send("change", run_id, event)
        if "produced" in timeline and "written" not in timeline:
            timeline["written"] = time.monotonic()
            self.send("abort_timeline", run_id, {"written": timeline["written"]}, droppable=True)

    def publish(self, **changes: Any) -> None:
        """A state frame (dropped when the server does not drain)."""
        run_id = self.order.run_id if self.order is not None else None
        self.send("publish", run_id, changes, self.stats.to_dict(), droppable=True)

    def end_stopped(self, where: str, why: str | None) -> None:
        """The run stopped without moving the needle out (learning or set-up)."""
        if self.abort_actor is not None and why is None:
            self.change(
                Workphase.ABORTED,
                actor=self.abort_actor,
                cause="abort",
                reason=f"aborted by {self.abort_actor} during {where}",
            )
        elif why is None:
            self.change(
                Workphase.ABORTED, cause="shutdown", reason=f"server shutdown during {where}"
            )
        else:
            self.dead_man(f"{why} during {where}", needle_retracted=True)

    def dead_man(self, reason: str, *, needle_retracted: bool, **changes: Any) -> None:
        """End the run in fault for the server's loss, and leave the record."""
        last = self.workphase
        self.change(Workphase.FAULT, cause="heartbeat", reason=reason, **changes)
        self.write_record(reason, last, needle_retracted)

    def write_record(self, reason: str, last: str, needle_retracted: bool) -> None:
        directory = self.config.record_dir
        order = self.order
        if directory is None or order is None:
            return
        record = {
            "run_id": order.run_id,
            "plan_id": order.plan_id,
            "last_workphase": last,
            "workphase": Workphase.FAULT.value,
            "reason": reason,
            "t_s": self.t_s,
            "depth_m": self.depth_m,
            "needle_retracted": needle_retracted,
            "controller_pid": os.getpid(),
            "at": time.time(),
        }
        try:
            path = Path(directory)
            path.mkdir(parents=True, exist_ok=True)
            tmp = path / f".{RECORD_PREFIX}{order.run_id}.tmp"
            tmp.write_text(json.dumps(record, allow_nan=False))
            os.replace(tmp, path / f"{RECORD_PREFIX}{order.run_id}.json")
        except (OSError, ValueError):
            traceback.print_exc()

    # --- learning -----------------------------------------------------------------------------

    def learn(self, order: RunOrder) -> Any:
        from ppsr_core.control.ilc import learn

        history_len = 0

        def on_iteration(record: Any) -> None:
            nonlocal history_len
            d = record.to_dict()
            history_len += 1
            self.send(
                "iteration",
                order.run_id,
                d,
                {
                    "iteration": int(d["iteration"]),
                    "errors": _finite_errors(
                        {
                            "tip_error_mm": d["tip_error_max_mm"],
                            "actuator_error_mm": d["actuator_error_max_mm"],
                            "joint_error_rad": d["joint_error_max_rad"],
                        }
                    ),
                    "message": (
                        f"iteration {d['iteration']}/{order.iterations}: tip error "
                        f"{d['tip_error_max_mm']:.3f} mm, actuator error "
                        f"{d['actuator_error_max_mm']:.3f} mm"
                    ),
                },
            )

        why: list[str] = []

        class _Cancel:
            @staticmethod
            def is_set() -> bool:
                self.check()
                self.alive()
                lost = self.lost(learning=True)
                if lost is not None:
                    why.append(lost)
                return bool(why) or self.abort_actor is not None or self.closing

        robot = self.config.robot
        robot = robot.copy() if hasattr(robot, "copy") else robot
        self.robot = robot
        try:
            learned = learn(
                order.plan,
                iterations=order.iterations,
                robot=robot,
                plant=self.config.plant,
                on_iteration=on_iteration,
                cancel=_Cancel(),  # type: ignore[arg-type]
                gains_provider=lambda: self.gains,
            )
        except CancelledError:
            self.end_stopped("learning", why[0] if why else None)
            return None
        return learned

    # --- the puncture -------------------------------------------------------------------------

    def puncture(self, order: RunOrder, learned: Any) -> None:
        from ppsr_core.control.puncture import PunctureRun
        from ppsr_core.control.simulation import patient_physiology

        self.check()
        lost = self.lost(learning=True)
        if self.closing or self.abort_actor is not None or lost:
            self.end_stopped("learning", lost)
            return
        model = getattr(self.robot, "model", None)
        if model is not None:
            try:
                from server.supervision.state import LearnedPath

                path = LearnedPath.from_learning(
                    order.run_id, order.plan_id, learned, model, max_points=LEARNED_PATH_MAX_POINTS
                )
                self.send(
                    "learned_path",
                    order.run_id,
                    path.iterations,
                    np.array(path.t_s),
                    np.array(path.tip_path),
                )
            except PPSRError as exc:  # the path is for display; the run goes on without it
                logger.warning("run %s: learned path not published: %s", order.run_id, exc)
        sensor_factory = self.config.sensor_factory or _default_sensor
        puncture = PunctureRun(
            order.plan,
            learned,
            robot=self.robot,
            physiology=patient_physiology(
                order.plan, order.breathing, order.seed, trace=order.trace
            ),
            sensor=sensor_factory(order.seed),
            gains=lambda: self.gains,
            sync=self.config.sync_config,
            config=self.config.puncture_config,
            synchronizer=order.synchronizer,
        )
        # Collect the learning's garbage now, while nothing moves; no collection during the
        # paced loop (a full one would delay an abort by tens of milliseconds).
        gc.collect()
        self.check()
        lost = self.lost(learning=True)
        if self.closing or self.abort_actor is not None or lost:
            self.end_stopped("learning", lost)
            return
        tracker = _PunctureView(order.plan, puncture)
        self.change(
            Workphase(puncture.phase),
            cause="learned",
            message=f"armed after {learned.iterations} iteration(s): waiting for the breathing "
            "wave peak",
            **tracker.snapshot(),
        )
        gc.disable()
        try:
            # real time only where there is a deadline: speed <= 1 (module docstring)
            with _Priority(bool(self.info.get("realtime")) and float(order.speed) <= 1.0):
                self.paced_loop(order, puncture, tracker)
        finally:
            gc.enable()

    def paced_loop(self, order: RunOrder, puncture: Any, tracker: _PunctureView) -> None:
        """Step the puncture in monotonic-clock ticks until it ends (module docstring)."""
        times = ThreadTimes()  # this thread's accounting, for the late ticks' breakdown
        try:
            self._paced_ticks(order, puncture, tracker, times)
        finally:
            times.close()

    def _paced_ticks(
        self, order: RunOrder, puncture: Any, tracker: _PunctureView, times: ThreadTimes
    ) -> None:
        """The ticks of :meth:`paced_loop`; a late tick's time is broken down with ``times``
        (``server.supervision.ticktime``)."""
        period = 1.0 / float(self.config.publish_hz)
        dt = float(puncture.dt_s)
        speed = float(order.speed)
        stats = self.stats
        limit = self.config.deadline_fault_ticks if speed <= 1.0 else 0
        abort_sent = False
        phase = puncture.phase
        sim_target = puncture.t_s
        clock = time.monotonic
        next_tick = clock() + period
        pace_wall, pace_sim, pace = clock(), puncture.t_s, speed
        before = times.read()  # before the sleep that precedes a tick
        woke_late = 0.0  # how long after its asked wake-up the tick began
        while True:
            tick_start = clock()
            slept = 0.0  # on purpose, within the tick (an abort's hand-off)
            self.check()
            lost = self.lost()
            if self.closing or lost is not None:
                self.stop_unpaced(puncture, tracker, lost)
                return
            if self.abort_actor is not None and not abort_sent:
                abort_sent = True
                self.abort_timeline["acted"] = clock()
                self.abort_timeline["acted_t_s"] = float(puncture.t_s)
                puncture.abort(f"by {self.abort_actor}")
                phase = self.step_and_report(puncture, tracker, phase, abort_sent)
                if puncture.done:
                    return
                # The retracting frame is in the pipe; leave this CPU to the server for a
                # moment so that it reaches the stream now (flat out under SCHED_FIFO, this
                # process would otherwise hold a core the server's threads need to deliver it).
                handoff = clock()
                self.drain(ABORT_HANDOFF_S)
                slept = clock() - handoff
            sim_target += period * speed
            steps = 0
            while puncture.t_s + 0.5 * dt < sim_target and not puncture.done:
                phase = self.step_and_report(puncture, tracker, phase, abort_sent)
                steps += 1
                if self.commands_waiting():
                    self.drain()
                    if (self.abort_actor is not None and not abort_sent) or self.closing:
                        break
                if clock() >= next_tick:  # publish on time even when behind
                    break
            if puncture.done:
                return
            if (self.abort_actor is not None and not abort_sent) or self.closing:
                before, woke_late = times.read(), 0.0
                continue  # act on the command now, not after this tick's sleep
            # Behind schedule: catch up by at most one tick's worth, else fall behind (a slow
            # machine slows the puncture down; it never bursts through it).
            sim_target = min(sim_target, puncture.t_s + period * speed)
            now = clock()
            if now - pace_wall >= PACE_WINDOW_S:
                pace = (puncture.t_s - pace_sim) / (now - pace_wall)
                pace_wall, pace_sim = now, puncture.t_s
            snap = tracker.snapshot()
            self.t_s, self.depth_m = snap["t_s"], snap["depth_m"]
            self.publish(realtime_factor=pace, **snap)
            now = clock()
            stats.ticks += 1
            stats.steps += steps
            if now > next_tick:
                stats.late_ticks += 1
                stats.late_steps += steps
                stats.consecutive_late += 1
                stats.worst_late_ms = max(stats.worst_late_ms, 1e3 * (now - next_tick))
                stats.late.add(
                    now - next_tick, woke_late, now - tick_start, before, times.read(), slept
                )
            else:
                stats.consecutive_late = 0
            if limit and stats.consecutive_late >= limit:
                self.stop_unpaced(
                    puncture,
                    tracker,
                    f"controller missed its deadlines: {stats.consecutive_late} ticks in a row "
                    f"finished late (limit {limit})",
                    dead_man=False,
                )
                return
            before = times.read()
            if now < next_tick:
                self.drain(next_tick - now)  # sleeps; a command wakes it at once
                woke_late = clock() - next_tick
                next_tick += period
            else:
                wake = now + MIN_IDLE_FRACTION * period
                self.drain(MIN_IDLE_FRACTION * period)  # never spin, even when behind
                woke_late = clock() - wake
                next_tick = clock() + period

    def step_and_report(
        self, puncture: Any, tracker: _PunctureView, phase: str, abort_sent: bool
    ) -> str:
        """One control step; a workphase change is sent at once."""
        new = puncture.step(1)
        if new == phase:
            return phase
        cause, actor, reason = _cause(
            phase, new, puncture, self.abort_actor if abort_sent else None
        )
        message = _MESSAGES.get(new, new)
        if new == Workphase.HOLDING.value and puncture.tip_to_focus_mm is not None:
            message += f" (tip to focus {puncture.tip_to_focus_mm:.2f} mm)"
        if reason:
            message += f": {reason}"
        snap = tracker.snapshot()
        self.t_s, self.depth_m = snap["t_s"], snap["depth_m"]
        self.change(
            Workphase(new), actor=actor, cause=cause, reason=reason, message=message, **snap
        )
        return new

    def stop_unpaced(
        self, puncture: Any, tracker: _PunctureView, why: str | None, *, dead_man: bool = True
    ) -> None:
        """Retract at the run's safe speed without pacing (bounded in wall time), then end:
        ``aborted`` on a server shutdown, ``fault`` when the server is lost (with the record)
        or the deadlines were missed."""
        puncture.abort(why or "server shutdown")
        deadline = time.monotonic() + 2.0
        while not puncture.done and time.monotonic() < deadline:
            puncture.step(50)
            self.out.flush()
        snap = tracker.snapshot()
        self.t_s, self.depth_m = snap["t_s"], snap["depth_m"]
        short = "" if puncture.done else " (retraction cut short)"
        if why is None:
            final = Workphase(puncture.phase) if puncture.done else Workphase.ABORTED
            self.change(final, cause="shutdown", reason="server shutdown" + short, **snap)
        elif dead_man:
            self.dead_man(f"{why}: needle retracted{short}", needle_retracted=puncture.done, **snap)
        else:
            self.change(Workphase.FAULT, cause="deadline", reason=why + short, **snap)


def _default_sensor(seed: int) -> Any:
    from ppsr_core.physiology.sensor import LaserSensor

    return LaserSensor(seed=seed)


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
    old: str, new: str, puncture: Any, abort_actor: str | None
) -> tuple[str, str | None, str | None]:
    """``(cause, actor, reason)`` of a core workphase change (actor None: the system)."""
    fault = puncture.fault_reason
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
        self._insertion_end_s: float | None = None

    def snapshot(self) -> dict[str, Any]:
        run = self._run
        status = run.status()
        t = float(run.t_s)
        skin_marker, focus = run.anatomy_now()
        q = np.asarray(run.q, dtype=float)
        tip = np.asarray(status["tip_m"], dtype=float)
        errors: dict[str, Any] = {"tip_to_focus_mm": status["tip_to_focus_now_mm"]}
        if status.get("tip_to_focus_mm") is not None:
            errors["tip_to_focus_final_mm"] = status["tip_to_focus_mm"]
        if status.get("m2_axis_error_mm") is not None:
            errors["m2_axis_error_mm"] = status["m2_axis_error_mm"]
        t_robot = status.get("t_robot_s")
        if t_robot is not None and 0.0 <= t_robot <= self._plan.duration_s:
            i = min(int(round(t_robot / self._dt)), self._n - 1)
            errors["tip_error_mm"] = 1e3 * float(np.linalg.norm(tip - self._plan.tip_d[i]))
            errors["joint_error_rad"] = np.abs(self._plan.q_d[i, :6] - q[:6])
            errors["actuator_error_mm"] = 1e3 * abs(float(self._plan.q_d[i, 6] - q[6]))
        out: dict[str, Any] = {
            "t_s": t,
            "q": _vec(q, 7),
            "tip": _vec(tip, 3),
            "skin_marker": _vec(skin_marker, 3),
            "focus": _vec(focus, 3),
            "depth_m": float(q[6]),
            "errors": _finite_errors(errors),
        }
        out["breathing_signal"] = self._signal(t, status)
        if "sync_state" in status:
            state = status["sync_state"]
            out["sync_state"] = None if state is None else str(state)
        for key in _SYNC_NUMBERS:
            if key in status:
                out[key] = _finite_or_none(status[key])
        return out

    def _signal(self, t: float, status: Mapping[str, Any]) -> dict[str, Any]:
        """What the synchronizer acts on, bounded per frame: the valid laser samples of the
        last :data:`SIGNAL_WINDOW_S` (at most ``LASER_RECENT_MAX``), the latest detected wave
        peaks, the trigger, the needle's start and the end of the insertion (None until then).
        """
        run = self._run
        recent = [(ts, v) for ts, v, ok in run.laser_recent if ok and ts > t - SIGNAL_WINDOW_S]
        if self._insertion_end_s is None and run.phase in _AFTER_INSERTION:
            self._insertion_end_s = getattr(run.sync, "insertion_end_s", None) or t
        return {
            "laser_t_s": [ts for ts, _ in recent],
            "laser_m": [v for _, v in recent],
            "peaks_t_s": list(run.peaks_s),
            "trigger_s": _finite_or_none(status.get("trigger_s")),
            "needle_start_s": _finite_or_none(run.sync.needle_start_s),
            "insertion_end_s": self._insertion_end_s,
        }


#: Laser samples of the last this many simulated seconds go with every frame (the dashboard
#: reads every few frames and joins them into its 30 s trace).
SIGNAL_WINDOW_S = 0.5
_AFTER_INSERTION = frozenset({"holding", "done"})

#: Numbers of ``PunctureRun.status()`` copied into the snapshot as they are (finite or None).
_SYNC_NUMBERS = ("breathing_fraction", "period_estimate_s")


def _finite_or_none(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, int | float | np.floating | np.integer):
        return None
    f = float(value)
    return f if math.isfinite(f) else None


@dataclass
class ControllerInfo:
    """What the server knows of its controller process (``GET /supervision``'s ``controller``)."""

    pid: int | None = None
    alive: bool = False
    ready: bool = False
    start_latency_ms: float | None = None
    restarts: int = 0
    priority: dict[str, Any] = field(default_factory=dict)
    stats: dict[str, Any] = field(default_factory=dict)
    last_fault: str | None = None
    last_abort: dict[str, float] | None = None
    heartbeat_worst_gap_ms: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        p = self.priority
        return {
            "pid": self.pid,
            "alive": self.alive,
            "ready": self.ready,
            "start_latency_ms": self.start_latency_ms,
            "restarts": self.restarts,
            "priority": p.get("priority"),
            "realtime": bool(p.get("realtime", False)),
            "rt_priority": p.get("rt_priority"),
            "nice": p.get("nice"),
            "cpu": p.get("cpu"),
            "deadline_misses": int(self.stats.get("deadline_misses", 0)),
            "ticks": int(self.stats.get("ticks", 0)),
            "steps": int(self.stats.get("steps", 0)),
            "late_steps": int(self.stats.get("late_steps", 0)),
            "late_step_fraction": float(self.stats.get("late_step_fraction", 0.0)),
            "worst_late_ms": float(self.stats.get("worst_late_ms", 0.0)),
            "dropped_frames": int(self.stats.get("dropped_frames", 0)),
            "operator_dropped_frames": int(self.stats.get("operator_dropped_frames", 0)),
            "late_ticks": self.stats.get("late_ticks"),
            "heartbeat_worst_gap_ms": float(self.heartbeat_worst_gap_ms),
            "last_fault": self.last_fault,
            "last_abort": None if self.last_abort is None else dict(self.last_abort),
        }


class ControllerLink:
    """The server's side of one controller process: spawn, heartbeat, event drain, watchdog.

    Two threads of the server: the heartbeat (writes shared memory every
    ``channel.HEARTBEAT_PERIOD_S``) and the drain. Without ``loop`` the drain reads the event
    pipe with a timeout and hands every message to ``on_event``. With ``loop`` (the API's event
    loop) the loop reads the pipe itself (``add_reader``) and calls ``on_event`` there: the
    frame an abort produced reaches the stream task with no thread hand-over on the way (under
    the load bench the drain thread's wake-up took up to 7 ms of the abort's way and its
    hand-over to the loop up to 10 ms, waiting for the GIL and a CPU). Messages whose kind is
    in ``off_loop`` (a handler that may block) go from the loop to the drain thread, in order.
    In both modes the drain thread calls ``on_lost(why)`` once when the controller died, or
    when it sent nothing for longer than ``busy()`` (None: no run, no limit); a hung process
    is then killed so that it can never resume a run the server has already ended. A silence
    with unread frames in the pipe is the server's, not the controller's, and never counts as
    a hang. :meth:`close` takes the pipe back from the loop first, so the last events are read
    even while the loop thread waits in ``close``.

    Args:
        config: The controller's :class:`ControllerConfig`.
        on_event: Called with every message (a tuple): on the drain thread, or on ``loop``.
        on_lost: Called on the drain thread when the controller is lost.
        busy: The silence that counts as a hang now [s], or None (no run in flight).
        loop: The event loop that reads the pipe, or None (the drain thread does).
        off_loop: Message kinds handled on the drain thread even when ``loop`` reads.
    """

    def __init__(
        self,
        config: ControllerConfig,
        on_event: Callable[[tuple[Any, ...]], None],
        on_lost: Callable[[str], None],
        busy: Callable[[], float | None],
        *,
        loop: asyncio.AbstractEventLoop | None = None,
        off_loop: Collection[str] = (),
    ) -> None:
        import multiprocessing as mp

        ctx = mp.get_context("forkserver")
        ctx.set_forkserver_preload(list(PRELOAD))
        self._on_event, self._on_lost, self._busy = on_event, on_lost, busy
        self._worst_beat_gap_s = 0.0
        self._last_beat = time.monotonic()
        self.flags = SharedFlags(ctx.RawArray("d", SharedFlags.SLOTS))
        self.flags.beat()
        cmd_r, self._cmd = ctx.Pipe(duplex=False)
        ev_r, ev_w = ctx.Pipe(duplex=False)
        enlarge_pipe(ev_w.fileno())
        self._reader = EventReader(ev_r.fileno())
        self._ev_r = ev_r  # keeps the descriptor open
        self._send_lock = threading.Lock()
        self._halt = threading.Event()
        self._closing = False
        self._loop = loop
        self._off_loop = frozenset(off_loop)
        #: Loop -> drain thread: the ``off_loop`` messages, then _RELEASED or _EOF.
        self._handoff: queue.SimpleQueue[tuple[Any, ...]] = queue.SimpleQueue()
        #: True from the drain thread's hand-over until the loop gives the pipe back (cleared
        #: on the loop thread, or by :meth:`_loop_gone` once that loop cannot read any more).
        self._loop_reads = False
        #: Set it to stop the heartbeat (fault-injection tests: a server that stalls).
        self.heartbeat_paused = threading.Event()
        self.lost: str | None = None
        self.ready = threading.Event()
        self.hello: dict[str, Any] = {}
        self.t_spawn = time.perf_counter()
        self.start_latency_s: float | None = None
        self.last_event = time.monotonic()
        self.process = ctx.Process(
            target=controller_main,
            args=(config, cmd_r, ev_w, self.flags.block),
            name="ppsr-controller",
            daemon=True,
        )
        self.process.start()
        cmd_r.close()
        ev_w.close()
        self._beat = threading.Thread(target=self._heartbeat, name="ppsr-heartbeat", daemon=True)
        self._drain = threading.Thread(target=self._drain_loop, name="ppsr-ctl-drain", daemon=True)
        self._beat.start()
        self._drain.start()

    @property
    def pid(self) -> int | None:
        return self.process.pid

    @property
    def alive(self) -> bool:
        return self.lost is None and self.process.is_alive()

    @property
    def read_on_loop(self) -> bool:
        """True while the event loop reads the event pipe."""
        return self._loop_reads

    def send(self, *message: Any) -> bool:
        """Write a command and bump the counter the controller reads every step."""
        with self._send_lock:
            if self.lost is not None:
                return False
            try:
                self._cmd.send(message)
            except (OSError, ValueError):
                return False
            if not self.heartbeat_paused.is_set():
                self.flags.beat()  # a command is a sign of life: a start never meets a stale beat
            self.flags.bump()
            return True

    @property
    def worst_beat_gap_s(self) -> float:
        """Longest interval between two heartbeats so far, the one running now included [s]:
        how close a stalled server came to the controller's dead-man."""
        return max(self._worst_beat_gap_s, time.monotonic() - self._last_beat)

    def _heartbeat(self) -> None:
        while not self._halt.wait(HEARTBEAT_PERIOD_S):
            if not self.heartbeat_paused.is_set():
                self.flags.beat()
                now = time.monotonic()
                self._worst_beat_gap_s = max(self._worst_beat_gap_s, now - self._last_beat)
                self._last_beat = now

    def _handle(self, message: tuple[Any, ...]) -> None:
        self.last_event = time.monotonic()
        if message[0] == "hello":
            self.hello = dict(message[1])
            self.start_latency_s = time.perf_counter() - self.t_spawn
            self.ready.set()
        try:
            self._on_event(message)
        except Exception:
            logger.exception("controller event %r could not be handled", message[0])

    # --- the event pipe on the loop -----------------------------------------------------------

    def _hand_to_loop(self) -> bool:
        """On the drain thread, which stops reading: the loop reads from its next iteration."""
        loop = self._loop
        if loop is None or self._closing:
            return False
        self._loop_reads = True
        try:
            loop.call_soon_threadsafe(self._add_reader)
        except RuntimeError:  # the loop is closed: the drain thread keeps the pipe
            self._loop_reads = False
            return False
        return True

    def _add_reader(self) -> None:
        if self._loop_reads and self._loop is not None:  # not given back meanwhile
            self._loop.add_reader(self._reader.fileno(), self._on_readable)

    def _on_readable(self) -> None:
        """On the loop: every whole message in the pipe now, handled in order."""
        reader = self._reader
        if self.lost is not None:  # the drain thread gave this controller up
            self._give_back(_RELEASED)
            return
        for message in reader.read(0.0):
            if message[0] in self._off_loop:
                self._handoff.put(message)
            else:
                self._handle(message)
        self.last_event = time.monotonic()
        if reader.eof:
            self._give_back(_EOF)

    def _give_back(self, why: tuple[Any, ...]) -> None:
        """On the loop: stop reading; the drain thread reads again after ``why``."""
        if not self._loop_reads:
            return
        assert self._loop is not None
        self._loop.remove_reader(self._reader.fileno())
        self._loop_reads = False
        self._handoff.put(why)

    def _take_back(self, timeout: float = 1.0) -> None:
        """The pipe back to the drain thread (from any thread; a no-op when it has it)."""
        loop = self._loop
        if loop is None or not self._loop_reads:
            return
        with contextlib.suppress(RuntimeError):
            if asyncio.get_running_loop() is loop:
                self._give_back(_RELEASED)
                return
        done = threading.Event()

        def give_back() -> None:
            self._give_back(_RELEASED)
            done.set()

        try:
            loop.call_soon_threadsafe(give_back)
        except RuntimeError:  # closed: its reader went with it
            self._loop_gone()
            return
        if not done.wait(timeout):  # a loop that stopped without closing
            logger.warning("the event loop did not give the event pipe back within %.1f s", timeout)
            self._loop_gone()

    def _loop_gone(self) -> None:
        """The loop will not read again (closed, or stopped): the drain thread takes the pipe."""
        self._loop_reads = False
        self._handoff.put(_RELEASED)

    def _unread(self) -> bool:
        """True when the pipe holds bytes nobody has read yet."""
        with contextlib.suppress(OSError, ValueError):
            return bool(select.select([self._reader.fileno()], [], [], 0.0)[0])
        return False

    # --- the drain thread ---------------------------------------------------------------------

    def _drain_loop(self) -> None:
        reader = self._reader
        on_loop = self._hand_to_loop()
        while True:
            got = False
            if on_loop:  # the loop reads: wait for what it hands over (watchdog meanwhile)
                with contextlib.suppress(queue.Empty):
                    message = self._handoff.get(timeout=HEARTBEAT_PERIOD_S)
                    if message is _RELEASED or message is _EOF:
                        on_loop = False
                    else:
                        got = True
                        self._handle(message)
            else:
                for message in reader.read(HEARTBEAT_PERIOD_S):
                    got = True
                    self._handle(message)
            if got:  # the time spent handling them here is not the controller's silence
                self.last_event = time.monotonic()
            if reader.eof and not on_loop:
                self.process.join(1.0)
                code = self.process.exitcode
                if not self._closing:
                    self._lose(f"controller process died (exit code {code})")
                return
            if self._halt.is_set() and not got and not on_loop:
                return
            silence = time.monotonic() - self.last_event
            limit = self._busy()
            if (
                self.ready.is_set()
                and limit is not None
                and silence > limit
                and not self._unread()
                and time.monotonic() - self.last_event > limit
            ):
                self._lose(
                    f"controller stopped responding (no frame for {1e3 * silence:.0f} ms > "
                    f"{1e3 * limit:.0f} ms); killed"
                )
                self.kill()
                return

    def _lose(self, why: str) -> None:
        with self._send_lock:
            if self.lost is not None:
                return
            self.lost = why
        logger.error("%s", why)
        self._halt.set()
        try:
            self._on_lost(why)
        except Exception:
            logger.exception("the loss of the controller could not be handled")

    def kill(self) -> None:
        with contextlib.suppress(OSError, ValueError, AttributeError):
            self.process.kill()

    def close(self, timeout: float) -> None:
        """Ask the controller to stop (it ends a run in flight first), then join it."""
        self.send("close")
        self._closing = True
        self._take_back()  # the last events are read while this thread waits below
        self.process.join(timeout)
        if self.process.is_alive():
            logger.error("the controller did not stop within %.1f s; killed", timeout)
            self.kill()
            self.process.join(1.0)
        self._halt.set()
        self._drain.join(timeout)
        self._beat.join(1.0)
        with contextlib.suppress(OSError):
            self._cmd.close()
        with contextlib.suppress(OSError):
            self._ev_r.close()
