"""Studies run by the server: state kept as files, one study at a time, in its own process.

Each study is a folder ``<data_dir>/studies/<id>/`` (``id`` = uuid4 hex): ``spec.json`` (the
normalised spec), ``run.json`` (backend, workers, who asked, when), ``status.json`` (written
atomically: ``state`` queued / running / done / cancelled / failed / interrupted, progress,
rate, time left), ``results.csv`` (rows appended as patients finish), ``results.parquet``,
``summary.json`` and ``figures/`` — the layout of ``ppsr study --out``. Nothing goes into the
SQLite store but the audit entries, so the folder is the whole truth and survives a restart:
a study found ``queued`` or ``running`` at start (its process gone with the old server) is
marked ``interrupted``, and ``POST /studies/{id}/resume`` continues it (``--resume``: the rows
already written are kept).

The study itself runs in a child process (``python -m ppsr_core.study.runner DIR``, which runs
the local pool or Ray); the API only launches it, reads ``status.json`` and sends SIGTERM to
cancel (the child stops its workers and writes what it has). One study runs at a time (it
uses all its workers); the others wait in FIFO order.
"""

from __future__ import annotations

import collections
import json
import logging
import os
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path
from typing import Any

from ppsr_core.study import results as study_results
from ppsr_core.study.runner import TERMINAL_STATES, check_run_options, read_status, write_status
from ppsr_core.study.spec import StudySpec, parse_spec
from server.cpus import batch_work
from server.store import NotFoundError, StateConflictError, Store

logger = logging.getLogger("ppsr.server")

#: Seconds a DELETE waits for a running study to stop before answering 202.
CANCEL_WAIT_S = 10.0
#: How often the dispatcher looks at the running study [s].
POLL_S = 0.2


def _project_root() -> str:
    import ppsr_core

    return str(Path(ppsr_core.__file__).resolve().parents[1])


class StudyRunner:
    """The server's studies (module docstring).

    Args:
        store: The app's store (its folder holds ``studies/``; an in-memory store gets a
            temporary folder that lives as long as the runner).
        root: Where the study folders go (default ``<data_dir>/studies``).
        cpus: The CPUs a study's process may use (``CpuPartition.everywhere``, from the
            ``ppsr-studies`` thread: batch work, never confined with the server's threads);
            None: those of the thread that made the runner.
    """

    def __init__(
        self, store: Store, *, root: Path | None = None, cpus: frozenset[int] | None = None
    ) -> None:
        self._store = store
        self._cpus = cpus
        self._tmp: tempfile.TemporaryDirectory[str] | None = None
        if root is None:
            if store.path is not None:
                root = store.path.parent / "studies"
            else:
                self._tmp = tempfile.TemporaryDirectory(prefix="ppsr-studies-")
                root = Path(self._tmp.name)
        self.root: Path = root
        self.root.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._queue: collections.deque[str] = collections.deque()
        self._current: tuple[str, subprocess.Popen[bytes]] | None = None
        self._cancelled: set[str] = set()
        self._closing = threading.Event()
        self.recovered: list[str] = self._recover()
        self._thread = threading.Thread(target=self._loop, name="ppsr-studies", daemon=True)
        self._thread.start()

    # --- public -------------------------------------------------------------------------

    def folder(self, study_id: str) -> Path:
        """The folder of a study (404 if there is none)."""
        d = self.root / study_id
        if not (d / "spec.json").is_file():
            raise NotFoundError("study", study_id)
        return d

    def create(self, spec_data: Any, backend: str, workers: int, actor: str) -> dict[str, Any]:
        """Validate and queue a study; its status (``state`` ``queued``).

        Raises:
            InvalidInputError: A bad spec (naming the field), backend or worker count.
        """
        spec: StudySpec = parse_spec(spec_data)
        check_run_options(backend, workers)
        if self._closing.is_set():
            raise StateConflictError("the server is shutting down", requested="queued")
        study_id = uuid.uuid4().hex
        d = self.root / study_id
        d.mkdir(parents=True)
        study_results.write_json(d / "spec.json", spec.to_dict())
        study_results.write_json(
            d / "run.json",
            {"backend": backend, "workers": workers, "actor": actor, "created_at": time.time()},
        )
        write_status(d, state="queued", patients_total=spec.patients, rows_total=spec.rows)
        with self._lock:
            self._queue.append(study_id)
        return self.status(study_id)

    def status(self, study_id: str) -> dict[str, Any]:
        """``status.json`` with the id, the spec's name and the run options."""
        d = self.folder(study_id)
        status = read_status(d) or {"state": "queued"}
        run = _read_json(d / "run.json") or {}
        spec = _read_json(d / "spec.json") or {}
        out: dict[str, Any] = {
            "id": study_id,
            "name": spec.get("name"),
            "backend": run.get("backend"),
            "workers": run.get("workers"),
            "actor": run.get("actor"),
            "created_at": run.get("created_at"),
            **{k: v for k, v in status.items() if k not in ("pid",)},
        }
        summary = d / "summary.json"
        if out["state"] in TERMINAL_STATES and summary.is_file():
            out["summary"] = _read_json(summary)
        return out

    def list_all(self) -> list[dict[str, Any]]:
        """Every study, newest first."""
        ids = [p.name for p in self.root.iterdir() if (p / "spec.json").is_file()]
        items = [self.status(i) for i in ids]
        return sorted(items, key=lambda s: s.get("created_at") or 0.0, reverse=True)

    def cancel(self, study_id: str) -> tuple[dict[str, Any], bool]:
        """Cancel a queued or running study: ``(status, settled)``.

        Raises:
            StateConflictError: It is already over (done, cancelled, failed, interrupted).
        """
        d = self.folder(study_id)
        with self._lock:
            state = (read_status(d) or {}).get("state")
            if study_id in self._queue:
                self._queue.remove(study_id)
                write_status(d, **{**(read_status(d) or {}), "state": "cancelled"})
                return self.status(study_id), True
            current = self._current
            if current is None or current[0] != study_id or state in TERMINAL_STATES:
                raise StateConflictError(
                    f"study {study_id} is {state}: nothing to cancel",
                    current=state,
                    requested="cancelled",
                )
            self._cancelled.add(study_id)
            proc = current[1]
        proc.terminate()
        try:
            proc.wait(CANCEL_WAIT_S)
        except subprocess.TimeoutExpired:
            return self.status(study_id), False
        self._settle(study_id, proc)
        return self.status(study_id), True

    def resume(self, study_id: str) -> dict[str, Any]:
        """Queue a cancelled or interrupted study again (the rows written are kept).

        Raises:
            StateConflictError: It is queued, running, done or failed.
        """
        d = self.folder(study_id)
        with self._lock:
            state = (read_status(d) or {}).get("state")
            if state not in ("cancelled", "interrupted") or study_id in self._queue:
                raise StateConflictError(
                    f"study {study_id} is {state}: only a cancelled or interrupted study resumes",
                    current=state,
                    requested="queued",
                )
            write_status(d, **{**(read_status(d) or {}), "state": "queued"})
            self._queue.append(study_id)
        return self.status(study_id)

    def close(self, timeout_s: float = 10.0) -> None:
        """Stop: the running study is terminated and marked ``interrupted`` (resumable)."""
        self._closing.set()
        with self._lock:
            current = self._current
        if current is not None:
            study_id, proc = current
            proc.terminate()
            try:
                proc.wait(timeout_s)
            except subprocess.TimeoutExpired:  # pragma: no cover - the child honours SIGTERM
                proc.kill()
                proc.wait(timeout_s)
            self._settle(study_id, proc, interrupted=True)
        self._thread.join(timeout_s)
        if self._tmp is not None:
            self._tmp.cleanup()

    # --- inside -------------------------------------------------------------------------

    def _recover(self) -> list[str]:
        """Studies a previous server left queued or running: ``interrupted``."""
        found = []
        for d in sorted(self.root.iterdir()):
            status = read_status(d)
            if status is not None and status.get("state") in ("queued", "running"):
                write_status(d, **{**status, "state": "interrupted"})
                found.append(d.name)
        return found

    def _settle(
        self, study_id: str, proc: subprocess.Popen[bytes], interrupted: bool = False
    ) -> None:
        with self._lock:
            if self._current is None or self._current[0] != study_id:
                return
            self._current = None
            cancelled = study_id in self._cancelled
            self._cancelled.discard(study_id)
        d = self.root / study_id
        status = read_status(d) or {}
        if interrupted and not cancelled:
            status["state"] = "interrupted"
        elif status.get("state") not in TERMINAL_STATES:
            # the child died without a word (killed): say so, never leave it "running"
            status["state"] = "cancelled" if cancelled else "failed"
            status.setdefault(
                "error",
                {
                    "code": "worker_died",
                    "message": f"the study process exited (exit code {proc.returncode})",
                },
            )
        write_status(d, **status)

    def _launch(self, study_id: str) -> subprocess.Popen[bytes]:
        d = self.root / study_id
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(
            p for p in (_project_root(), env.get("PYTHONPATH", "")) if p
        )
        log = open(d / "runner.log", "ab")  # noqa: SIM115 - handed to the child
        try:
            return subprocess.Popen(
                [sys.executable, "-m", "ppsr_core.study.runner", str(d)],
                stdin=subprocess.DEVNULL,
                stdout=log,
                stderr=log,
                env=env,
                start_new_session=True,  # a Ctrl-C of the server is not the study's
            )
        finally:
            log.close()

    def _loop(self) -> None:
        batch_work(self._cpus)  # inherited by every study process started from here
        while not self._closing.is_set():
            with self._lock:
                current = self._current
            if current is not None:
                study_id, proc = current
                if proc.poll() is not None:
                    self._settle(study_id, proc)
            else:
                with self._lock:
                    study_id = self._queue.popleft() if self._queue else ""
                    if study_id:
                        try:
                            self._current = (study_id, self._launch(study_id))
                        except OSError as exc:
                            logger.error("study %s could not start: %s", study_id, exc)
                            write_status(
                                self.root / study_id,
                                state="failed",
                                error={"code": "internal_error", "message": str(exc)},
                            )
            self._closing.wait(POLL_S)


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
