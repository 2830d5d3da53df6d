"""The ``ppsr`` dispatcher: usage errors and a closed stdout never end in a traceback."""

from __future__ import annotations

import subprocess
import sys


def _ppsr(*args: str) -> list[str]:
    return [sys.executable, "-m", "ppsr_cli", *args]


def test_closed_pipe_gives_no_traceback() -> None:
    # Read one line of the table and close the pipe, as ``ppsr plan | head -1`` does.
    proc = subprocess.Popen(
        _ppsr("plan", "--scenario", "paper"), stdout=subprocess.PIPE, stderr=subprocess.PIPE
    )
    assert proc.stdout is not None and proc.stderr is not None
    first = proc.stdout.readline()
    proc.stdout.close()
    err = proc.stderr.read().decode()
    rc = proc.wait(timeout=120)
    assert first.startswith(b"plan 'paper'")
    assert "Traceback" not in err
    assert rc in (0, 141)


def test_unknown_subcommand_is_a_usage_error() -> None:
    res = subprocess.run(_ppsr("frobnicate"), capture_output=True, text=True, timeout=60)
    assert res.returncode == 2
    assert "Traceback" not in res.stderr
    assert "invalid choice" in res.stderr


def test_serve_refuses_a_dwell_out_of_range(tmp_path) -> None:
    """``ppsr serve --hold-s`` out of 0-600 s: one line naming the setting, exit 2, before
    anything binds."""
    for bad in ("-1", "601", "nan"):
        res = subprocess.run(
            _ppsr("serve", "--port", "0", "--data-dir", str(tmp_path / "d"), "--hold-s", bad),
            capture_output=True,
            text=True,
            timeout=60,
            env={"PATH": "/usr/bin:/bin", "PPSR_TOKEN": "cli-test-token-0123456789"},
        )
        assert res.returncode == 2, (bad, res.stderr)
        assert "Traceback" not in res.stderr and "hold_s" in res.stderr, (bad, res.stderr)
