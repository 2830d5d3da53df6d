"""The operator process: the abort and the live stream, served apart from the REST API.

An operator's console needs two things from the supervisor, and needs them at once: the abort,
and the stream that shows the needle coming back. In the API process both share one
interpreter (one GIL) and one CPU with every REST request, plan lookup and dashboard render
(``docs/processes.md``). ``ppsr serve`` therefore serves them a second time from a small process
of their own, on a port of their own (``--operator-port``, announced in the start banner and in
``GET /api/v1/supervision``'s ``operator``):

* ``POST /api/v1/supervision/abort``: the same abort, the same answer, the same tokens;
* ``WS /api/v1/supervision/stream``: the same frames and client messages
  (``server/api/routes/supervision.py``).

How it stays out of the API process's way, and the API process out of its way:

* **Its own snapshot of the session** (:class:`Mirror`). The controller process connects to
  this process's socket (``channel.OperatorSocket``) and sends it the same state frames and
  workphase changes it sends the server; the server sends it only what the session itself
  changes (a run's start, a gain change, a lost controller). Nothing on the way from the
  controller to this stream waits for the API process.
* **The abort goes straight to the controller** over that socket, read at every control step.
  The answer is the session's (``state.abort_answer``); the server writes the audit entry once
  this process tells it (``supervision.abort``, ``via: operator``): the store keeps one writer.
  Without a controller on the socket (it is being restarted), the abort is handed to the
  server, which aborts as the REST route does and answers back.
* **Priority**: nice :data:`NICE` where the OS allows it (above the API process's -5) and a
  short time slice (:data:`SLICE_S`), off the controller's CPU. Its work is bounded: at most
  :data:`MAX_STREAMS` streams, each frame encoded once.
* **Life**: started by the server with the controller's fork server, the listening socket
  bound by the server (so a replacement takes over the same port); it exits when the server's
  pipe closes (the server died), and the server starts a new one when it dies.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json
import logging
import os
import pickle
import socket
import threading
import time
import uuid
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from server.cpus import short_slice
from server.supervision.channel import (
    OPERATOR_MAX_RECORD,
    EventReader,
    EventWriter,
    same_user,
)
from server.supervision.pubsub import Subscription
from server.supervision.state import (
    ABORTABLE,
    SessionState,
    Workphase,
    _freeze,
    _thaw,
    abort_acted,
    abort_action,
    abort_answer,
    abort_ignored,
    change_message,
    controller_changes,
)

logger = logging.getLogger(__name__)

#: Niceness of the operator process (the controller's; the API process runs at -5). Not
#: ``SCHED_FIFO``: tried, a real-time operator process held the CPU through its own work after
#: each frame, and a console on the same machine got the frame later, not sooner (load run,
#: abort p99 32.1 / 30.4 / 28.5 ms against 23.9 / 18.9 ms at nice -10, 20 aborts each).
NICE = -10
#: Its time slice under Linux's EEVDF scheduler (``server.cpus.short_slice``; the default is
#: 0.7 ms x (1 + log2 of the CPUs), 1.4 ms here): woken, it takes the CPU from a thread with a
#: longer slice at once instead of after that thread's slice, and it gives the CPU back soon
#: after its frame is sent. Idle abort bench, 60 aborts a run, side by side (p99 in ms, the
#: default slice second): client -> handler 2.4 / 4.9 against 6.4 / 5.8; stream woken ->
#: frame sent 3.4 / 3.6 against 6.4 / 5.6; the whole way p50 4.9 / 4.6 against 5.4 / 5.0.
SLICE_S = 1e-4
#: How long an idle client connection is kept open [s].
KEEP_ALIVE_S = 75
#: Streams served at once (more are refused: its CPU is for the consoles that abort).
MAX_STREAMS = 8
#: Controller messages kept while the server has not yet said which run they belong to.
MAX_EARLY = 512
#: After the operator process died: the least time before the server starts another [s].
RESTART_BACKOFF_S = 1.0


@dataclass(frozen=True)
class OperatorConfig:
    """What the operator process needs (pickled once, at start).

    Attributes:
        address: The socket the controller connects to (``channel.operator_address``).
        tokens: ``{name: secret}``, the server's tokens.
        stream_hz: Frame rate of an idle stream (``Settings.stream_hz``).
        ack_timeout_s: How long an abort waits for the run to act on it [s].
        controller_cpu: The controller's CPU, kept off (None: every CPU).
        api_prefix: The routes' prefix.
    """

    address: str
    tokens: Mapping[str, str]
    stream_hz: float = 30.0
    ack_timeout_s: float = 5.0
    controller_cpu: int | None = None
    api_prefix: str = "/api/v1"


@dataclass(frozen=True)
class OperatorEndpoint:
    """Where and for whom the server's operator process serves (``SupervisionSession``).

    Attributes:
        listener: The bound, listening HTTP socket (``ppsr serve --operator-port``).
        url: The URL clients use (``GET /supervision``'s ``operator.url``).
        tokens: ``{name: secret}``, the server's tokens.
        stream_hz: Frame rate of an idle stream.
    """

    listener: socket.socket
    url: str
    tokens: Mapping[str, str]
    stream_hz: float = 30.0


def state_fields(state: SessionState) -> dict[str, Any]:
    """A snapshot as plain, picklable values (:func:`snapshot_from` makes it again)."""
    return {f.name: _thaw(getattr(state, f.name)) for f in dataclasses.fields(state)}


def _refrozen(changes: Mapping[str, Any]) -> dict[str, Any]:
    """Snapshot fields the server sent thawed (:func:`state_fields`,
    ``OperatorLink.forward``), read-only again."""
    return {k: _freeze(v) for k, v in changes.items()}


def snapshot_from(fields: Mapping[str, Any]) -> SessionState:
    """The snapshot :func:`state_fields` gave."""
    return SessionState(**_refrozen(fields))


# --- in the operator process ------------------------------------------------------------------


class Mirror:
    """The operator process's snapshot of the session, and the abort it sends.

    Everything runs on the process's one event loop. Controller messages for a run the server
    has not announced yet are kept (up to :data:`MAX_EARLY`) and applied once it has: the two
    channels are not ordered with each other.

    Args:
        state: The server's snapshot at this process's start.
        to_server: The pipe to the server (abort notices, abort timelines).
        ack_timeout_s: How long an abort waits for the run to act on it [s].
    """

    def __init__(self, state: SessionState, to_server: EventWriter, ack_timeout_s: float) -> None:
        self._state = state
        self._subs: tuple[Subscription, ...] = ()
        self._early: list[tuple[Any, ...]] = []
        self._changed: list[asyncio.Future[None]] = []
        self._to_server = to_server
        self._ack_timeout_s = ack_timeout_s
        self.controller: socket.socket | None = None
        self._asked: dict[str, asyncio.Future[dict[str, Any]]] = {}
        #: The run the last abort was sent for, and its monotonic stamps.
        self.abort_run: str | None = None
        self.abort_timeline: dict[str, float] = {}

    @property
    def state(self) -> SessionState:
        return self._state

    def subscribe(self, maxsize: int = 256) -> Subscription:
        sub = Subscription(maxsize, self._unsubscribe)
        self._subs = (*self._subs, sub)
        return sub

    @property
    def streams(self) -> int:
        return len(self._subs)

    def _unsubscribe(self, sub: Subscription) -> None:
        self._subs = tuple(s for s in self._subs if s is not sub)

    def _publish(self, **changes: Any) -> SessionState:
        old = self._state
        state = dataclasses.replace(old, seq=old.seq + 1, wall_time_s=time.time(), **changes)
        self._state = state
        for sub in self._subs:
            sub._push(state)
        if state.workphase != old.workphase or state.run_id != old.run_id:
            waiters, self._changed = self._changed, []
            for w in waiters:
                if not w.done():
                    w.set_result(None)
        return state

    def close(self) -> None:
        for sub in self._subs:
            sub.close()

    # --- from the server ----------------------------------------------------------------------

    def on_server(self, message: tuple[Any, ...]) -> None:
        kind = message[0]
        if kind == "changes":
            before = self._state.run_id
            self._publish(**_refrozen(message[1]))
            if self._state.run_id != before:
                early, self._early = self._early, []
                for m in early:
                    if m[1] == self._state.run_id:
                        self._apply(m)
        elif kind == "abort_result":
            future = self._asked.pop(message[1], None)
            if future is not None and not future.done():
                future.set_result(dict(message[2]))

    # --- from the controller ------------------------------------------------------------------

    def on_controller(self, message: tuple[Any, ...]) -> None:
        if message[1] is None:  # outside a run: the session ignores it too
            return
        if message[1] != self._state.run_id:
            if len(self._early) < MAX_EARLY:
                self._early.append(message)
            return
        self._apply(message)

    def _apply(self, message: tuple[Any, ...]) -> None:
        t_read = time.monotonic()
        kind, run_id = message[0], message[1]
        if kind == "publish":
            self._publish(**controller_changes(message[2]))
        elif kind == "change":
            ev = message[2]
            timeline = ev.get("abort_timeline")
            mine = timeline is not None and run_id == self.abort_run
            if mine:
                self.abort_timeline.update(timeline, server_read=t_read)
            workphase, reason = ev["workphase"], ev["reason"]
            text = ev["message"]
            if text is None:
                text = change_message(self._state.workphase, workphase, reason)
            changes = controller_changes(ev["changes"])
            self._publish(workphase=workphase, reason=reason, message=text, **changes)
            if mine:
                self.abort_timeline["published"] = time.monotonic()
        elif kind == "abort_timeline":
            if run_id == self.abort_run and "handler" in self.abort_timeline:
                self.abort_timeline.update(message[2])
        elif kind == "iteration":
            _, _, record, changes = message
            history = (*self._state.history, _freeze(record))
            self._publish(history=history, **controller_changes(changes))

    def note_sent(self, state: SessionState, woken: float) -> None:
        """A stream sent ``state``: the first ``retracting`` frame of this process's abort
        completes its timeline, which goes to the server (``controller.last_abort``)."""
        timeline = self.abort_timeline
        if (
            state.workphase != Workphase.RETRACTING.value
            or state.run_id != self.abort_run
            or "published" not in timeline
            or "ws_sent" in timeline
        ):
            return
        timeline["stream_woken"] = woken
        timeline["ws_sent"] = time.monotonic()
        self._to_server.send(("abort_timeline", state.run_id, dict(timeline)))

    # --- the abort ----------------------------------------------------------------------------

    def _tell_controller(self, command: Mapping[str, Any]) -> bool:
        sock = self.controller
        if sock is None:
            return False
        try:
            sock.send(json.dumps(command).encode())
        except OSError:  # full (never, for a few bytes) or gone: the server's way then
            return False
        return True

    async def _wait_change(self, timeout: float) -> None:
        future: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        self._changed.append(future)
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(future, timeout)

    async def abort(self, actor: str) -> dict[str, Any]:
        """The abort, as ``SupervisionSession.abort`` answers it."""
        t0 = time.perf_counter()
        handler = time.monotonic()
        state = self._state
        current, run_id = state.workphase, state.run_id
        if run_id is None or Workphase(current) not in ABORTABLE:
            result = abort_ignored(current, run_id)
        else:
            first = self.abort_run != run_id
            if first:
                self.abort_run, self.abort_timeline = run_id, {"handler": handler}
            command = {"kind": "abort", "run_id": run_id, "actor": actor}
            if not self._tell_controller(command):
                return await self._abort_by_server(actor)
            if first:
                self.abort_timeline["command_written"] = time.monotonic()
            action = abort_action(current)
            deadline = time.monotonic() + self._ack_timeout_s
            while not abort_acted(action, self._state.workphase) and self._state.run_id == run_id:
                left = deadline - time.monotonic()
                if left <= 0.0:
                    break
                await self._wait_change(left)
            reached = self._state.workphase if self._state.run_id == run_id else current
            result = abort_answer(action, current, reached, run_id)
        result["ack_ms"] = 1e3 * (time.perf_counter() - t0)
        self._to_server.send(("abort", actor, result))  # the server audits it
        return result

    async def _abort_by_server(self, actor: str) -> dict[str, Any]:
        """No controller on the socket: the server aborts (and audits) as its route does."""
        request = uuid.uuid4().hex
        future: asyncio.Future[dict[str, Any]] = asyncio.get_running_loop().create_future()
        self._asked[request] = future
        self._to_server.send(("abort_request", request, actor))
        try:
            return await asyncio.wait_for(future, self._ack_timeout_s + 5.0)
        except TimeoutError:
            self._asked.pop(request, None)
            current = self._state.workphase
            return {
                "action": "none",
                "from": current,
                "to": current,
                "run_id": self._state.run_id,
                "message": "abort not confirmed: neither the controller nor the server answered",
            }


def _raise_priority(config: OperatorConfig) -> str:
    """Nice :data:`NICE` and a :data:`SLICE_S` time slice where allowed, off the controller's
    CPU; what it got."""
    with contextlib.suppress(OSError):
        os.nice(NICE - os.nice(0))
    got = [f"nice {os.nice(0)}"]
    refused = short_slice(SLICE_S)
    got.append(f"slice {1e3 * SLICE_S:g} ms" if refused is None else f"default slice ({refused})")
    if config.controller_cpu is not None and hasattr(os, "sched_setaffinity"):
        cpus = os.sched_getaffinity(0) - {config.controller_cpu}
        if cpus:
            with contextlib.suppress(OSError):
                os.sched_setaffinity(0, cpus)
                got.append(f"CPU(s) {','.join(str(c) for c in sorted(cpus))}")
    return ", ".join(got)


def operator_main(config: OperatorConfig, listener: socket.socket, inbox: Any, outbox: Any) -> None:
    """Entry point of the operator process (``multiprocessing`` target).

    Args:
        config: Its :class:`OperatorConfig`.
        listener: The HTTP socket, bound and listening (the server bound it).
        inbox: Read end of the server's pipe (``("state", fields)`` first, then
            ``("changes", ...)`` and ``("abort_result", ...)``).
        outbox: Write end of the pipe to the server (written raw, never blocking).
    """
    import gc

    priority = _raise_priority(config)
    try:
        import uvloop

        runner: Callable[..., Any] = uvloop.run
    except ImportError:  # pragma: no cover - uvloop ships with uvicorn[standard]
        runner = asyncio.run
    gc.freeze()
    runner(_serve(config, listener, inbox, outbox, priority))


async def _serve(
    config: OperatorConfig, listener: socket.socket, inbox: Any, outbox: Any, priority: str
) -> None:
    import uvicorn
    from starlette.applications import Starlette
    from starlette.exceptions import HTTPException
    from starlette.requests import Request
    from starlette.responses import JSONResponse
    from starlette.routing import Route, WebSocketRoute

    from server.auth import TokenRegistry, authenticate
    from server.supervision.stream import serve_stream

    loop = asyncio.get_running_loop()
    to_server = EventWriter(outbox.fileno())
    from_server = EventReader(inbox.fileno())
    os.set_blocking(inbox.fileno(), False)
    first = list(from_server.read(10.0))
    if not first or first[0][0] != "state":
        return
    mirror = Mirror(snapshot_from(first[0][1]), to_server, config.ack_timeout_s)
    for message in first[1:]:
        mirror.on_server(message)
    tokens = TokenRegistry(dict(config.tokens))
    server: uvicorn.Server | None = None

    def stop() -> None:
        if server is not None:
            server.should_exit = True

    def on_inbox() -> None:
        for message in from_server.read(0.0):
            mirror.on_server(message)
        to_server.flush()
        if from_server.eof:  # the server is gone: so is this process
            loop.remove_reader(inbox.fileno())
            stop()

    ctl = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    ctl.bind(config.address)
    ctl.listen(4)
    ctl.setblocking(False)

    def on_controller_socket() -> None:
        try:
            conn, _ = ctl.accept()
        except OSError:
            return
        if not same_user(conn):
            conn.close()
            return
        conn.setblocking(False)
        old, mirror.controller = mirror.controller, conn
        if old is not None:
            with contextlib.suppress(ValueError, OSError):
                loop.remove_reader(old.fileno())
            old.close()
        loop.add_reader(conn.fileno(), on_controller, conn)

    def on_controller(conn: socket.socket) -> None:
        while True:
            try:
                data = conn.recv(OPERATOR_MAX_RECORD)
            except BlockingIOError:
                return
            except OSError:
                data = b""
            if not data:  # the controller exited or died
                loop.remove_reader(conn.fileno())
                conn.close()
                if mirror.controller is conn:
                    mirror.controller = None
                return
            try:
                message = pickle.loads(data)
            except Exception:  # a torn or foreign record: skipped, never fatal
                continue
            mirror.on_controller(message)

    loop.add_reader(inbox.fileno(), on_inbox)
    loop.add_reader(ctl.fileno(), on_controller_socket)

    async def abort(request: Request) -> JSONResponse:
        try:  # the API's 401s: the same body, the same WWW-Authenticate
            actor = authenticate(tokens, request.headers.get("authorization"))
        except HTTPException as exc:
            return JSONResponse(
                {"detail": exc.detail}, status_code=exc.status_code, headers=exc.headers
            )
        return JSONResponse(await mirror.abort(actor))

    async def stream(websocket: Any) -> None:
        if mirror.streams >= MAX_STREAMS:
            await websocket.close(code=1013, reason=f"at most {MAX_STREAMS} streams here")
            return
        await serve_stream(websocket, mirror, tokens, config.stream_hz)

    prefix = config.api_prefix
    app = Starlette(
        routes=[
            Route(f"{prefix}/supervision/abort", abort, methods=["POST"]),
            WebSocketRoute(f"{prefix}/supervision/stream", stream),
        ]
    )
    server = uvicorn.Server(
        uvicorn.Config(
            app,
            http="httptools",
            lifespan="off",
            log_level="warning",
            proxy_headers=False,
            server_header=False,
            # a console's connection stays open between aborts (uvicorn's default closes it
            # after 5 s idle), so the abort is not also a new connection
            timeout_keep_alive=KEEP_ALIVE_S,
        )
    )
    to_server.send(("ready", {"pid": os.getpid(), "priority": priority}))
    try:
        await server.serve(sockets=[listener])
    finally:
        mirror.close()
        ctl.close()


# --- in the server --------------------------------------------------------------------------


@dataclass
class OperatorInfo:
    """What the server knows of its operator process (``GET /supervision``'s ``operator``)."""

    url: str
    pid: int | None = None
    ready: bool = False
    priority: str | None = None
    restarts: int = 0
    aborts: int = 0
    last_exit: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


class OperatorLink:
    """The server's side of its operator process: start, restart, and the two pipes.

    One thread reads the operator process's pipe (abort notices, timelines) and hands each
    message to ``on_message``; it starts a new process when the old one died (at most every
    :data:`RESTART_BACKOFF_S`).

    Args:
        config: The process's :class:`OperatorConfig`.
        listener: The bound, listening HTTP socket (kept by the server across restarts).
        url: The URL clients use (for ``info``).
        snapshot: The session's snapshot now (sent to every new process first).
        on_message: Called on the link's thread with every message of the operator process.
    """

    def __init__(
        self,
        config: OperatorConfig,
        listener: socket.socket,
        url: str,
        snapshot: Callable[[], SessionState],
        on_message: Callable[[tuple[Any, ...]], None],
    ) -> None:
        import multiprocessing as mp

        self._ctx = mp.get_context("forkserver")
        self.config = config
        self._listener = listener
        self._snapshot = snapshot
        self._on_message = on_message
        self._lock = threading.Lock()
        self._halt = threading.Event()
        self.info = OperatorInfo(url=url)
        self._start()
        self._thread = threading.Thread(target=self._run, name="ppsr-operator", daemon=True)
        self._thread.start()

    def _start(self) -> None:
        inbox_r, inbox_w = self._ctx.Pipe(duplex=False)
        out_r, out_w = self._ctx.Pipe(duplex=False)
        process = self._ctx.Process(
            target=operator_main,
            args=(self.config, self._listener, inbox_r, out_w),
            name="ppsr-operator",
            daemon=True,
        )
        with self._lock:
            self._writer = EventWriter(inbox_w.fileno())
            self._inbox_w = inbox_w  # keeps the descriptor open
            self._reader = EventReader(out_r.fileno())
            self._out_r = out_r
            self.process = process
            self.info.ready = False
            # first: the snapshot now; every change after it follows in order
            self._writer.send(("state", state_fields(self._snapshot())))
        process.start()
        inbox_r.close()
        out_w.close()
        self.info.pid = process.pid

    def forward(self, changes: Mapping[str, Any]) -> None:
        """A change the session made itself (never waits: kept while the pipe is full)."""
        with self._lock:
            self._writer.send(("changes", {k: _thaw(v) for k, v in changes.items()}))

    def answer(self, request: str, result: Mapping[str, Any]) -> None:
        with self._lock:
            self._writer.send(("abort_result", request, dict(result)))

    def _run(self) -> None:
        started = time.monotonic()
        while not self._halt.is_set():
            reader = self._reader
            for message in reader.read(0.05):
                if message[0] == "ready":
                    self.info.ready = True
                    self.info.priority = message[1].get("priority")
                    logger.info(
                        "operator process %s ready (%s) on %s",
                        message[1].get("pid"),
                        self.info.priority,
                        self.info.url,
                    )
                    continue
                try:
                    self._on_message(message)
                except Exception:  # a notice must never end the link
                    logger.exception("operator message %r", message[0])
            with self._lock:
                self._writer.flush()
            if reader.eof and not self._halt.is_set():
                self.info.ready = False
                self.process.join(timeout=1.0)
                self.info.last_exit = f"exit code {self.process.exitcode}"
                logger.error("operator process %s ended (%s)", self.info.pid, self.info.last_exit)
                wait = RESTART_BACKOFF_S - (time.monotonic() - started)
                if wait > 0 and self._halt.wait(wait):
                    return
                started = time.monotonic()
                self._start()
                self.info.restarts += 1  # once the new pid is in ``info``

    def close(self, timeout: float = 2.0) -> None:
        self._halt.set()
        with self._lock:
            self._inbox_w.close()  # the operator process exits on this pipe's end
        self.process.join(timeout)
        if self.process.is_alive():
            self.process.kill()
            self.process.join(timeout)
        self._thread.join(timeout)
        self._out_r.close()


__all__ = [
    "MAX_STREAMS",
    "Mirror",
    "OperatorConfig",
    "OperatorEndpoint",
    "OperatorInfo",
    "OperatorLink",
    "operator_main",
]
