"""The live stream of the supervision session over a websocket, as both processes serve it:
the API's ``WS /api/v1/supervision/stream`` (``server/api/routes/supervision.py``) and the
operator process's (``server/supervision/operator.py``). Frames and client messages: the
route module's docstring.

Part of :mod:`server.supervision`.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import time
from typing import Any, Protocol

from starlette.websockets import WebSocket, WebSocketDisconnect, WebSocketState

from server.auth import TokenRegistry, bearer_token
from server.supervision.pubsub import Subscription
from server.supervision.state import SessionState, Workphase

#: Websocket close code for a policy violation (RFC 6455): missing or wrong token.
CLOSE_POLICY = 1008
#: Close code when the server shuts down.
CLOSE_GOING_AWAY = 1001
#: Largest client message read [characters]; longer ones get an error frame.
MAX_CLIENT_MESSAGE = 4096
#: Snapshots a stream client may lag behind before the oldest are dropped.
STREAM_BACKLOG = 64
#: A backlog longer than this is coalesced (the client is slow), a shorter one sent whole.
COALESCE_ABOVE = 8
#: The workphase whose first frame closes an abort's timeline (``note_sent``).
RETRACTING = Workphase.RETRACTING.value


class StreamSource(Protocol):
    """What a stream reads: the session (``SupervisionSession``) or the operator process's
    snapshot of it (``operator.Mirror``)."""

    @property
    def state(self) -> SessionState: ...

    def subscribe(self, maxsize: int = 256) -> Subscription: ...

    def note_sent(self, state: SessionState, woken: float) -> None: ...


def _frames_to_send(first: SessionState, backlog: list[SessionState]) -> list[SessionState]:
    """All of a short backlog (the event loop woke late); a long one (the client reads too
    slowly) is coalesced to the newest snapshot plus the last one before each workphase change,
    so every workphase a client missed still shows up, in order."""
    states = [first, *backlog]
    if len(states) <= COALESCE_ABOVE:
        return states
    return [
        s
        for i, s in enumerate(states)
        if i == len(states) - 1 or s.workphase != states[i + 1].workphase
    ]


def _error_frame(code: str, message: str) -> str:
    return json.dumps({"type": "error", "code": code, "message": message})


async def serve_stream(
    websocket: WebSocket,
    session: StreamSource | None,
    tokens: TokenRegistry,
    stream_hz: float,
) -> None:
    """Serve one stream client until it leaves (authentication first: 1008 without a valid
    token, 1011 without a session)."""
    token = bearer_token(websocket.headers.get("authorization")) or websocket.query_params.get(
        "token"
    )
    actor = tokens.resolve(token)
    if actor is None:
        await websocket.close(code=CLOSE_POLICY, reason="missing or invalid token")
        return
    if session is None:
        await websocket.close(code=1011, reason="supervision session not running")
        return
    # Resend a little early so wake-up latency never pulls the idle rate under stream_hz.
    interval = 0.9 / float(stream_hz)
    await websocket.accept()
    send_lock = asyncio.Lock()

    async def send(text: str) -> None:
        async with send_lock:
            await websocket.send_text(text)

    async def producer(sub: Any) -> None:
        while True:
            state = await sub.aget(timeout=interval)
            if state is None:
                if sub.closed:
                    return
                await send(session.state.frame_json)  # keep the frame rate while idle
                continue
            woken = time.monotonic()
            for s in _frames_to_send(state, sub.drain()):
                await send(s.frame_json)
                if s.workphase == RETRACTING:
                    session.note_sent(s, woken)

    async def consumer() -> None:
        while True:
            message = await websocket.receive()
            if message["type"] == "websocket.disconnect":
                return
            text = message.get("text")
            if text is None:
                await send(_error_frame("bad_message", "send JSON text frames, not binary"))
                continue
            await send(_answer(text, session))

    with session.subscribe(maxsize=STREAM_BACKLOG) as sub:
        await send(session.state.frame_json)
        tasks = [
            asyncio.create_task(producer(sub), name="stream-producer"),
            asyncio.create_task(consumer(), name="stream-consumer"),
        ]
        try:
            await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for task in tasks:
                task.cancel()
            for task in tasks:
                with contextlib.suppress(
                    asyncio.CancelledError, WebSocketDisconnect, RuntimeError, OSError
                ):
                    await task
    if websocket.client_state == WebSocketState.CONNECTED:
        with contextlib.suppress(RuntimeError, OSError, WebSocketDisconnect):
            await websocket.close(code=CLOSE_GOING_AWAY)


def _answer(text: str, session: StreamSource) -> str:
    """The reply to one client text message (never raises)."""
    if len(text) > MAX_CLIENT_MESSAGE:
        return _error_frame("bad_message", f"message longer than {MAX_CLIENT_MESSAGE} characters")
    try:
        message = json.loads(text)
    except (ValueError, RecursionError):  # RecursionError: JSON nested too deeply
        return _error_frame("bad_message", "not JSON")
    if not isinstance(message, dict) or not isinstance(message.get("type"), str):
        return _error_frame("bad_message", 'expected a JSON object with a string "type"')
    kind = message["type"]
    if kind == "ping":
        return json.dumps({"type": "pong"})
    if kind == "state":
        return json.dumps(
            {"type": "snapshot", "state": session.state.to_dict(history=False)}, allow_nan=False
        )
    return _error_frame("unknown_type", f"unknown message type {kind[:64]!r}; use ping or state")
