"""Fixtures for the viewer tests: a real Viser runtime behind a real uvicorn server."""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass

import pytest
import uvicorn
from fastapi import FastAPI

from server.viewer import ViewerProxy, ViewerRuntime, fixed_token_check, mount_viewer

TOKEN = "test-token-0123456789"


@dataclass
class LiveViewer:
    """A running app with the viewer mounted."""

    runtime: ViewerRuntime
    proxy: ViewerProxy
    base_url: str  # http://127.0.0.1:<port>
    host: str  # 127.0.0.1:<port>
    token: str

    @property
    def ws_url(self) -> str:
        return f"ws://{self.host}/viewer"


@pytest.fixture(scope="package")
def runtime() -> Iterator[ViewerRuntime]:
    with ViewerRuntime(port=0) as rt:
        yield rt


@pytest.fixture(scope="package")
def live_viewer(runtime: ViewerRuntime) -> Iterator[LiveViewer]:
    app = FastAPI()
    proxy = mount_viewer(app, runtime, fixed_token_check(TOKEN))
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning", lifespan="off"))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    deadline = time.monotonic() + 10.0
    while not server.started:
        if time.monotonic() > deadline:
            raise RuntimeError("uvicorn did not start")
        time.sleep(0.01)
    try:
        yield LiveViewer(runtime, proxy, f"http://127.0.0.1:{port}", f"127.0.0.1:{port}", TOKEN)
    finally:
        server.should_exit = True
        thread.join(timeout=10.0)
        sock.close()
