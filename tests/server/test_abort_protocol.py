"""``server.api.abort_protocol``: ``ppsr serve``'s HTTP protocol signals an authenticated,
bodiless abort while parsing it, outside any task, and the route answers with that signal."""

from __future__ import annotations

import http.client
import socket
import threading
from collections.abc import Iterator

import pytest
import uvicorn
from fastapi.testclient import TestClient

from server.api.abort_protocol import early_abort_protocol
from server.main import API_PREFIX

ABORT = f"{API_PREFIX}/supervision/abort"


@pytest.fixture
def served(client: TestClient) -> Iterator[tuple[str, int]]:
    """The ``client`` fixture's app (its lifespan ran: the session is live) served by uvicorn
    with the early-abort protocol on a loopback port."""
    app = client.app
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    config = uvicorn.Config(
        app,
        http=early_abort_protocol(app, path=ABORT),
        lifespan="off",
        loop="asyncio",
        log_level="warning",
    )
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    for _ in range(500):
        if server.started:
            break
        thread.join(0.01)
    assert server.started
    yield sock.getsockname()
    server.should_exit = True
    thread.join(10)
    sock.close()


def _post(address: tuple[str, int], headers: dict[str, str], body: bytes | None = None):
    conn = http.client.HTTPConnection(*address, timeout=30)
    try:
        conn.request("POST", ABORT, body=body, headers=headers)
        response = conn.getresponse()
        return response.status, response.read()
    finally:
        conn.close()


def _header_lines(headers: dict[str, str]) -> str:
    return "".join(f"{name}: {value}\r\n" for name, value in headers.items())


def test_a_bodiless_abort_is_signalled_as_its_headers_are_parsed(
    client: TestClient, served, auth, alice, abort_calls
) -> None:
    signals, aborts = abort_calls.signals, abort_calls.aborts
    status, _ = _post(served, alice)  # http.client sends "Content-Length: 0"
    assert status == 200
    assert len(signals) == 1
    actor, callers, task, signal = signals[0]
    assert actor == "alice"
    assert task is None  # in the protocol's I/O callback: no request task runs yet
    assert any(name.endswith("EarlyAbortProtocol.on_headers_complete") for name in callers)
    assert "AbortFastPath.__call__" not in callers
    assert aborts == [signal]  # the middleware left it alone; the route answered with it

    # A body (however small) goes the ordinary way: the middleware signals it, in the task.
    status, _ = _post(served, {**auth, "Content-Type": "application/json"}, b"{}")
    assert status == 200
    assert len(signals) == 2
    actor, callers, task, signal = signals[1]
    assert actor == "operator" and task is not None
    assert "AbortFastPath.__call__" in callers
    assert aborts[1] is signal

    # A refused request never signals, on either way.
    for headers in ({}, {"Authorization": "Bearer wrong-token-123456"}):
        assert _post(served, headers)[0] == 401
    # Too big a body is refused from its Content-Length, before it is read: announce it and
    # send none (sending it all would race the server closing the connection on its 413).
    too_big = client.app.state.settings.max_body_bytes + 1
    with socket.create_connection(served, timeout=30) as sock:
        sock.sendall(
            f"POST {ABORT} HTTP/1.1\r\nHost: test\r\n{_header_lines(auth)}"
            f"Content-Type: text/plain\r\nContent-Length: {too_big}\r\n\r\n".encode()
        )
        answer = sock.makefile("rb").readline()
    assert answer.split()[1] == b"413", answer
    assert len(signals) == 2 and len(aborts) == 2
