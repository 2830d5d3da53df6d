"""The benches' lean abort client (``bench/_abort.py``) against a real HTTP server on loopback:
the request it writes, the answer it reads, its kept-alive connection (and a new one when the
server closed it), and the errors it raises instead of returning a wrong answer."""

from __future__ import annotations

import asyncio
import json
import time
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler

import pytest

from bench._abort import AbortClient, AsyncAbortClient, _parse_head
from tests.loopback_http import served

TOKEN = "abort-client-test-token"


class _Handler(BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"
    timeout = 0.3  # an idle kept-alive connection is closed after this, with no word
    seen: list[tuple[str, str, str | None, int]] = []  # (method, path, auth, client port)
    body = b'{"action": "retract"}'
    close_after = False

    def do_POST(self) -> None:
        length = int(self.headers.get("Content-Length", "0"))
        self.rfile.read(length)
        _Handler.seen.append(
            (self.command, self.path, self.headers.get("Authorization"), self.client_address[1])
        )
        self.send_response(200)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(_Handler.body)))
        if _Handler.close_after:
            self.send_header("Connection", "close")
            self.close_connection = True
        self.end_headers()
        self.wfile.write(_Handler.body)

    def log_message(self, *args: object) -> None:
        pass


@pytest.fixture
def server() -> Iterator[str]:
    _Handler.seen = []
    _Handler.body = b'{"action": "retract"}'
    _Handler.close_after = False
    with served(_Handler) as url:
        yield url


def test_the_blocking_client_posts_the_abort_with_the_token_and_keeps_its_connection(
    server,
) -> None:
    client = AbortClient(server, TOKEN)
    try:
        before = time.monotonic()
        t_sent, status, body = client.post()
        assert before <= t_sent <= time.monotonic()
        assert status == 200 and body == {"action": "retract"}
        client.post()
    finally:
        client.close()
    (m1, p1, a1, port1), (_, _, _, port2) = _Handler.seen
    assert (m1, p1, a1) == ("POST", "/api/v1/supervision/abort", f"Bearer {TOKEN}")
    assert port1 == port2  # one kept-alive connection


def test_a_connection_the_server_closed_is_replaced(server) -> None:
    _Handler.close_after = True
    client = AbortClient(server, TOKEN)
    try:
        assert client.post()[1] == 200
        assert client.post()[1] == 200
    finally:
        client.close()
    assert len({port for *_, port in _Handler.seen}) == 2


def test_a_connection_the_server_closed_while_idle_is_replaced_before_the_stamp(server) -> None:
    client = AbortClient(server, TOKEN)
    try:
        client.post()
        first = client._sock
        time.sleep(0.6)  # the server's idle timeout closes it
        assert client._connect() is not first  # found closed and replaced, before any send
        assert client.post()[1] == 200
    finally:
        client.close()
    assert len({port for *_, port in _Handler.seen}) == 2


def test_a_body_that_is_not_json_is_an_error_not_an_answer(server) -> None:
    _Handler.body = b"<html>no</html>"
    client = AbortClient(server, TOKEN)
    try:
        with pytest.raises(ValueError, match="not JSON"):
            client.post()
    finally:
        client.close()


def test_the_asyncio_client_reads_the_same_answer_on_one_connection(server) -> None:
    async def main() -> list[tuple[float, int, object]]:
        client = AsyncAbortClient(server, TOKEN)
        try:
            return [await client.post(), await client.post()]
        finally:
            await client.close()

    answers = asyncio.run(main())
    assert [(s, b) for _, s, b in answers] == [(200, json.loads(_Handler.body))] * 2
    assert answers[0][0] < answers[1][0]
    assert len({port for *_, port in _Handler.seen}) == 1


def test_the_asyncio_client_replaces_a_connection_closed_while_idle(server) -> None:
    async def main() -> None:
        client = AsyncAbortClient(server, TOKEN)
        try:
            await client.post()
            await asyncio.sleep(0.6)  # the server's idle timeout closes it; the loop sees EOF
            assert client._conn is not None and client._conn[0].at_eof()
            assert (await client.post())[1] == 200
        finally:
            await client.close()

    asyncio.run(main())
    assert len({port for *_, port in _Handler.seen}) == 2


def test_a_response_head_is_checked() -> None:
    assert _parse_head(b"HTTP/1.1 401 Unauthorized\r\nContent-Length: 12") == (401, 12, False)
    assert _parse_head(b"HTTP/1.1 200 OK\r\nConnection: close\r\nContent-Length: 2")[2]
    with pytest.raises(ValueError, match="not an HTTP response"):
        _parse_head(b"SSH-2.0-OpenSSH")
    with pytest.raises(ValueError, match="transfer-encoding"):
        _parse_head(b"HTTP/1.1 200 OK\r\nTransfer-Encoding: chunked")
