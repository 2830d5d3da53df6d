"""The real ``ppsr serve`` in a subprocess, shared by the server benchmarks.

``bench.abort_latency`` and ``bench.load`` both measure a real server on loopback; this is the
one launcher they use, so both start, configure and stop it the same way.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

#: A short supervised plan (clinical geometry, 2 cycles of 2 s breathing, no heartbeat): the
#: benchmarks start and abort many runs of it.
SHORT_PLAN = {
    "scenario": "clinical",
    "cycles": 2,
    "breathing": {"period_s": 2.0, "heartbeat": False},
}


class ServeProcess:
    """``ppsr serve --port 0`` in a subprocess (stderr kept in a file); stopped with SIGTERM.

    Args:
        data_dir: The server's data dir; its parent receives ``server.stderr``.
        token: The access token (``PPSR_TOKEN``); other ``PPSR_*`` variables are dropped,
            except ``PPSR_ASSETS_DIR``.
        viewer: Start the Viser dashboard too, as ``ppsr serve`` does by default.
        start_timeout_s: How long to wait for the server to print its URL.
    """

    def __init__(
        self, data_dir: Path, token: str, *, viewer: bool, start_timeout_s: float = 90.0
    ) -> None:
        env = {k: v for k, v in os.environ.items() if not k.startswith("PPSR_")}
        if "PPSR_ASSETS_DIR" in os.environ:
            env["PPSR_ASSETS_DIR"] = os.environ["PPSR_ASSETS_DIR"]
        env.update(PPSR_TOKEN=token, PPSR_VIEWER="1" if viewer else "0", PYTHONUNBUFFERED="1")
        self.stderr_path = data_dir.parent / "server.stderr"
        self._stderr = open(self.stderr_path, "w")  # noqa: SIM115 (closed in stop)
        code = "import sys; from ppsr_cli import main; sys.exit(main())"
        self.proc = subprocess.Popen(
            [sys.executable, "-c", code, "serve", "--port", "0", "--data-dir", str(data_dir)]
            + ["--log-level", "warning"],
            stdout=subprocess.PIPE,
            stderr=self._stderr,
            text=True,
            env=env,
            cwd=REPO,
        )
        self.url = ""
        deadline = time.monotonic() + start_timeout_s
        if self.proc.stdout is None:  # pragma: no cover (stdout=PIPE above)
            raise RuntimeError("ppsr serve has no stdout pipe")
        while not self.url:
            line = self.proc.stdout.readline()
            if not line or time.monotonic() > deadline:
                self.stop()
                raise RuntimeError(f"ppsr serve did not start: {self.stderr_text()[-2000:]}")
            if m := re.search(r"API docs at (http://127\.0\.0\.1:\d+)/docs", line):
                self.url = m.group(1)

    def stderr_text(self) -> str:
        """What the server wrote on stderr so far."""
        if not self._stderr.closed:
            self._stderr.flush()
        return self.stderr_path.read_text(errors="replace")

    def stop(self) -> None:
        """SIGTERM, then SIGKILL after 20 s; closes the pipes."""
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)
        if self.proc.stdout is not None:
            self.proc.stdout.close()
        self._stderr.close()
