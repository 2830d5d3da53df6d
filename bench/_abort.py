"""The benches' abort request: ``POST /api/v1/supervision/abort`` written as prepared bytes on a
kept-alive loopback connection, stamped just before the write.

Why not an HTTP library: the abort benches time "abort sent -> first retracting frame
received". With ``httpx`` the stamp came before its request machinery (connection pool,
headers, h11 serialisation: ~0.5-1 ms of Python per request here, more when the shared CPU
preempted it midway), so the figure carried the measuring client's own library as well as the
server. A console sends the abort with its browser's or its toolkit's native HTTP stack; these
clients send the same request with as little of their own in between as a Python client can:
one ``send`` of bytes prepared once. The answer is read and checked all the same (status line,
``Content-Length``, JSON body). A connection the server closed while idle is replaced before
the stamp (as a connection pool does); one closed during the request is retried once, the
retry counted in the latency.
"""

from __future__ import annotations

import asyncio
import json
import select
import socket
import time
from typing import Any
from urllib.parse import urlsplit

PATH = "/api/v1/supervision/abort"


def _request(host: str, port: int, token: str) -> bytes:
    return (
        f"POST {PATH} HTTP/1.1\r\nHost: {host}:{port}\r\nAuthorization: Bearer {token}\r\n"
        "Content-Length: 0\r\nConnection: keep-alive\r\n\r\n"
    ).encode()


def _parse_head(head: bytes) -> tuple[int, int, bool]:
    """(status, content length, the server closes) of a response head."""
    lines = head.decode("latin-1").split("\r\n")
    parts = lines[0].split(" ", 2)
    if len(parts) < 2 or not parts[0].startswith("HTTP/1."):
        raise ValueError(f"not an HTTP response: {lines[0]!r}")
    length, closes = 0, False
    for line in lines[1:]:
        name, _, value = line.partition(":")
        name = name.strip().lower()
        if name == "content-length":
            length = int(value.strip())
        elif name == "connection" and value.strip().lower() == "close":
            closes = True
        elif name == "transfer-encoding":
            raise ValueError(f"unexpected transfer-encoding {value.strip()!r}")
    return int(parts[1]), length, closes


def _body(status: int, body: bytes) -> Any:
    try:
        return json.loads(body) if body else None
    except ValueError as exc:
        raise ValueError(f"HTTP {status}: body is not JSON: {body[:200]!r}") from exc


class AbortClient:
    """Blocking: :meth:`post` returns ``(t_sent, status, body)``, ``t_sent`` the
    ``time.monotonic()`` just before the request's bytes were written."""

    def __init__(self, base_url: str, token: str, timeout_s: float = 30.0) -> None:
        url = urlsplit(base_url)
        self.host, self.port = url.hostname or "127.0.0.1", int(url.port or 80)
        self.timeout_s = timeout_s
        self._request = _request(self.host, self.port, token)
        self._sock: socket.socket | None = None
        self._buf = b""

    def _connect(self) -> socket.socket:
        """The kept-alive connection, a new one if the server closed it while idle (checked
        before the stamp, as a connection pool does before it reuses one)."""
        if self._sock is not None and select.select([self._sock], [], [], 0.0)[0]:
            self.close()  # readable while idle: the server closed it (or broke the protocol)
        if self._sock is None:
            self._sock = socket.create_connection((self.host, self.port), self.timeout_s)
            self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._buf = b""
        return self._sock

    def _read_until(self, sock: socket.socket, n: int | None) -> bytes:
        """The head (n None: up to the blank line) or the next n bytes."""
        while True:
            if n is None and (i := self._buf.find(b"\r\n\r\n")) >= 0:
                out, self._buf = self._buf[:i], self._buf[i + 4 :]
                return out
            if n is not None and len(self._buf) >= n:
                out, self._buf = self._buf[:n], self._buf[n:]
                return out
            chunk = sock.recv(65536)
            if not chunk:
                raise ConnectionError("the server closed the connection mid-response")
            self._buf += chunk

    def post(self) -> tuple[float, int, Any]:
        sock = self._connect()
        t_sent = time.monotonic()
        for attempt in (0, 1):  # closed by the server just now: once more, on the same clock
            if attempt:
                sock = self._connect()
            try:
                sock.sendall(self._request)
                status, length, closes = _parse_head(self._read_until(sock, None))
            except (ConnectionError, BrokenPipeError):
                self.close()
                if attempt:
                    raise
                continue
            body = self._read_until(sock, length)
            if closes:
                self.close()
            return t_sent, status, _body(status, body)
        raise AssertionError("unreachable")

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


class AsyncAbortClient:
    """The same on an asyncio loop (``await post()``)."""

    def __init__(self, base_url: str, token: str, timeout_s: float = 30.0) -> None:
        url = urlsplit(base_url)
        self.host, self.port = url.hostname or "127.0.0.1", int(url.port or 80)
        self.timeout_s = timeout_s
        self._request = _request(self.host, self.port, token)
        self._conn: tuple[asyncio.StreamReader, asyncio.StreamWriter] | None = None

    async def _connect(self) -> tuple[asyncio.StreamReader, asyncio.StreamWriter]:
        """The kept-alive connection, a new one if the server closed it while idle."""
        if self._conn is not None and (self._conn[0].at_eof() or self._conn[1].is_closing()):
            await self.close()
        if self._conn is None:
            reader, writer = await asyncio.open_connection(self.host, self.port)
            sock = writer.get_extra_info("socket")
            if sock is not None:
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._conn = reader, writer
        return self._conn

    async def post(self) -> tuple[float, int, Any]:
        reader, writer = await self._connect()
        t_sent = time.monotonic()
        for attempt in (0, 1):  # closed by the server just now: once more, on the same clock
            if attempt:
                reader, writer = await self._connect()
            try:
                writer.write(self._request)  # the transport sends at once when it can
                head = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), self.timeout_s)
            except (ConnectionError, asyncio.IncompleteReadError):
                await self.close()
                if attempt:
                    raise
                continue
            status, length, closes = _parse_head(head[:-4])
            body = await asyncio.wait_for(reader.readexactly(length), self.timeout_s)
            if closes:
                await self.close()
            return t_sent, status, _body(status, body)
        raise AssertionError("unreachable")

    async def close(self) -> None:
        if self._conn is not None:
            _, writer = self._conn
            self._conn = None
            writer.close()
            try:
                await writer.wait_closed()
            except (ConnectionError, OSError):
                pass
