"""Publish/subscribe of session snapshots: bounded feeds that never make the producer wait.

Part of :mod:`server.supervision`.
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
from collections import deque
from collections.abc import Callable

from ppsr_core.errors import InvalidInputError
from server.supervision.state import SessionState

# --- subscriptions --------------------------------------------------------------------------


class Subscription:
    """A bounded feed of published snapshots for one consumer.

    The producer appends under a short lock and never waits: when ``maxsize`` snapshots are
    pending, the oldest is dropped (counted in :attr:`dropped`). Thread consumers call
    :meth:`get`; asyncio consumers ``await`` :meth:`aget` (woken through the loop's
    ``call_soon_threadsafe``, or directly when the publish runs on that loop; never by
    polling).

    Use as a context manager, or call :meth:`close` when done.
    """

    def __init__(self, maxsize: int, on_close: Callable[[Subscription], None]) -> None:
        if isinstance(maxsize, bool) or not isinstance(maxsize, int) or maxsize < 1:
            raise InvalidInputError(f"maxsize must be a positive integer, got {maxsize!r}")
        self._buf: deque[SessionState] = deque(maxlen=maxsize)
        self._cond = threading.Condition(threading.Lock())
        self._closed = False
        self._on_close = on_close
        self._async_waiter: tuple[asyncio.AbstractEventLoop, asyncio.Future[None]] | None = None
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
        """Like :meth:`get`, for asyncio code: awaits without blocking the event loop.

        The task awaits a bare future that the producer resolves through the loop's
        ``call_soon_threadsafe``: woken two loop iterations after the publish (an
        ``asyncio.Event`` under ``asyncio.wait_for`` took four, each one behind every other
        ready callback; under the load bench that was most of an abort's way to the stream).
        A publish on the task's own loop resolves the future at once: one iteration."""
        loop = asyncio.get_running_loop()
        try:
            async with asyncio.timeout(timeout):
                while True:
                    with self._cond:
                        if self._buf:
                            return self._buf.popleft()
                        if self._closed:
                            return None
                        waiter: asyncio.Future[None] = loop.create_future()
                        self._async_waiter = (loop, waiter)
                    try:
                        await waiter
                    finally:
                        with self._cond:
                            if self._async_waiter is not None and self._async_waiter[1] is waiter:
                                self._async_waiter = None
        except TimeoutError:
            with self._cond:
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


def _wake(waiter: tuple[asyncio.AbstractEventLoop, asyncio.Future[None]]) -> None:
    loop, future = waiter
    try:
        here = asyncio.get_running_loop()
    except RuntimeError:
        here = None
    if here is loop:  # published on the consumer's own loop: its task runs next iteration
        _resolve(future)
        return
    with contextlib.suppress(RuntimeError):  # the loop was closed meanwhile
        loop.call_soon_threadsafe(_resolve, future)


def _resolve(future: asyncio.Future[None]) -> None:
    if not future.done():  # not cancelled (the stream closed) nor resolved already
        future.set_result(None)
