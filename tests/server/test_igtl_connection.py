"""server.igtl.server on its own (no session): broadcast to several clients, a client that does
not read, the client limit. The handler here answers a STRING with the same text, so what the
server does with messages is visible from the client."""

from __future__ import annotations

import socket
import time
from collections.abc import Iterator

import pyigtl
import pytest

import server.igtl.server as igtl_server
from bench.igtl_stream import SlicerClient
from server.igtl.protocol import HEADER_SIZE, StringMessage, decode, parse_header
from server.igtl.server import Connection, IGTLServer, listen
from tests.polling import wait_for


def _echo(conn: Connection, message: pyigtl.MessageBase) -> None:
    if isinstance(message, pyigtl.StringMessage):
        conn.send_message(StringMessage(message.string, device_name="Echo"), reply=True)


@pytest.fixture
def server() -> Iterator[IGTLServer]:
    srv = IGTLServer(listen("127.0.0.1", 0), _echo)
    srv.start()
    yield srv
    srv.close()


def test_every_client_gets_the_broadcast_and_its_own_answers(server: IGTLServer) -> None:
    port = server.address[1]
    clients = [SlicerClient(port) for _ in range(3)]
    try:
        assert wait_for(lambda: len(server.connections) == 3)
        for i in range(50):
            server.broadcast(StringMessage(f"s{i}", device_name="Stream").pack())
        for i, c in enumerate(clients):
            c.send(pyigtl.StringMessage(f"hello {i}", device_name="Ask"))
        for i, c in enumerate(clients):
            assert c.wait_for("Echo").string == f"hello {i}"
            assert wait_for(lambda c=c: len(c.named("Stream")) == 50)
            assert [m.string for _, m in c.named("Stream")] == [f"s{k}" for k in range(50)]
            assert len(c.named("Echo")) == 1  # the answer went to the asker only
    finally:
        for c in clients:
            c.close()
    assert wait_for(lambda: not server.connections)


def test_a_client_that_does_not_read_loses_old_stream_messages_then_is_dropped(
    server: IGTLServer, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(igtl_server, "SEND_TIMEOUT_S", 1.0)
    port = server.address[1]
    lazy = socket.socket()
    lazy.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    lazy.connect(("127.0.0.1", port))
    reader = SlicerClient(port)  # a client that reads, beside it
    try:
        assert wait_for(lambda: len(server.connections) == 2)
        conn = next(c for c in server.connections if c.peer[1] == lazy.getsockname()[1])
        payload = StringMessage("x" * 20000, device_name="Stream").pack()
        sent = 0
        deadline = time.monotonic() + 20
        while not conn.closed:  # until the socket buffers are full and the send stalls
            assert time.monotonic() < deadline, "the client that does not read was kept"
            for _ in range(50):
                server.broadcast(payload)
            sent += 50
            time.sleep(0.002)
        assert conn.dropped > 0
        # the reading client is still served, and what it got is whole and in order
        assert not reader.closed.is_set()
        assert wait_for(lambda: len(reader.named("Stream")) > 0)
        assert all(m.string == "x" * 20000 for _, m in reader.named("Stream"))
        assert any(c.peer[1] == reader.local_port for c in server.connections)
        # what the lazy client did receive is whole messages, in order (nothing interleaved)
        lazy.settimeout(2)
        data = b""
        try:
            while chunk := lazy.recv(1 << 16):
                data += chunk
        except OSError:
            pass
        n = 0
        while len(data) - n >= HEADER_SIZE:
            header = parse_header(data[n : n + HEADER_SIZE])
            body = data[n + HEADER_SIZE : n + HEADER_SIZE + header.body_size]
            if len(body) < header.body_size:
                break  # the connection was cut inside this one
            assert decode(header, body).string == "x" * 20000
            n += HEADER_SIZE + header.body_size
        assert n > 0
    finally:
        lazy.close()
        reader.close()


def test_client_limit(server: IGTLServer, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(igtl_server, "MAX_CLIENTS", 2)
    port = server.address[1]
    a, b = SlicerClient(port), SlicerClient(port)
    try:
        assert wait_for(lambda: len(server.connections) == 2)
        extra = socket.create_connection(("127.0.0.1", port), timeout=5)
        assert extra.recv(10) == b""  # closed at once
        extra.close()
        a.send(pyigtl.StringMessage("still here", device_name="Ask"))
        assert a.wait_for("Echo").string == "still here"
    finally:
        a.close()
        b.close()


def test_a_client_stalled_mid_message_is_dropped(
    server: IGTLServer, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(igtl_server, "BODY_TIMEOUT_S", 0.5)
    port = server.address[1]
    other = SlicerClient(port)
    stalled = socket.create_connection(("127.0.0.1", port), timeout=10)
    try:
        message = pyigtl.StringMessage("half", device_name="Ask").pack()
        stalled.sendall(message[: HEADER_SIZE + 3])  # and then nothing, but still connected
        t0 = time.monotonic()
        data = b""
        while chunk := stalled.recv(4096):  # the server says why, then closes
            data += chunk
        assert time.monotonic() - t0 < 5
        header = parse_header(data[:HEADER_SIZE])
        status = decode(header, data[HEADER_SIZE : HEADER_SIZE + header.body_size])
        assert status.device_name == "ProtocolError" and "stalled" in status.status_message
        other.send(pyigtl.StringMessage("fine", device_name="Ask"))
        assert other.wait_for("Echo").string == "fine"
    finally:
        stalled.close()
        other.close()
