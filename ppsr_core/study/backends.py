"""Where the patients run: ``local`` (a pool of worker processes, nothing to start) or ``ray``.

Both take the same :class:`~ppsr_core.study.spec.PatientTask` objects and call
:func:`~ppsr_core.study.patient.run_patient`, so the rows do not depend on the backend.

``local``: ``workers`` processes (forked where the platform can: a forked child starts in
milliseconds and inherits the compiled kernels), each fed one patient at a time over a pipe.
The pool is the project's own rather than ``concurrent.futures``: a ``ProcessPoolExecutor``
whose worker dies breaks for every task in flight, and ``multiprocessing.Pool`` waits forever
for a task whose worker was killed; here the parent knows which patient each worker holds, so a
worker that dies has its patient retried once on a fresh worker and then recorded as ``failed``
(``fault_reason`` ``worker_died``) — never dropped. Cancel terminates the workers; rows already
handed back are kept, the patients in flight are run again by ``--resume``.

``ray``: ``ray`` is imported only here. ``ray.init()`` starts a local Ray with ``workers`` CPUs,
or joins ``address`` / ``RAY_ADDRESS``; each patient is one task (``max_retries=1``: Ray retries
a task whose worker died once), a task that still fails is recorded as ``failed``.
"""

from __future__ import annotations

import collections
import multiprocessing
import os
import signal
import threading
import traceback
from collections.abc import Callable, Iterable
from multiprocessing.connection import Connection, wait
from typing import Any

from ppsr_core._process import start_parent_watch
from ppsr_core.study.patient import failed_rows, run_patient

BACKENDS: tuple[str, ...] = ("local", "ray")
#: Attempts of a patient whose worker died (the first and one retry).
MAX_ATTEMPTS: int = 2

#: ``on_rows(task, rows)``: a patient finished (its rows, ok or failed).
RowsCallback = Callable[[Any, list[dict[str, Any]]], None]
#: ``on_event(kind, details)``: ``started`` / ``worker_died`` / ``retry`` (local backend).
EventCallback = Callable[[str, dict[str, Any]], None]


def _worker_main(conn: Connection, parent_pid: int) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    start_parent_watch(parent_pid)
    while True:
        try:
            task = conn.recv()
        except (EOFError, OSError):
            return
        if task is None:
            return
        conn.send(("started", task.patient, os.getpid()))
        try:
            rows = run_patient(task)
        except Exception as exc:  # noqa: BLE001 - reported as the patient's failed rows
            msg = f"{type(exc).__name__}: {exc}\n{traceback.format_exc(limit=3)}"
            conn.send(("error", task.patient, msg))
        else:
            conn.send(("rows", task.patient, rows))


class _Worker:
    def __init__(self, ctx: Any) -> None:
        parent, child = ctx.Pipe()
        self.conn: Connection = parent
        self.proc = ctx.Process(target=_worker_main, args=(child, os.getpid()), daemon=True)
        self.proc.start()
        child.close()
        self.job: tuple[Any, int] | None = None

    def stop(self, timeout_s: float = 2.0) -> None:
        if self.proc.is_alive():
            self.proc.terminate()
            self.proc.join(timeout_s)
            if self.proc.is_alive():
                self.proc.kill()
                self.proc.join(timeout_s)
        self.conn.close()


def run_local(
    tasks: Iterable[Any],
    workers: int,
    on_rows: RowsCallback,
    *,
    cancel: threading.Event | None = None,
    on_event: EventCallback | None = None,
    start_method: str | None = None,
) -> bool:
    """Run ``tasks`` on a pool of ``workers`` processes; False when cancelled first."""
    if start_method is None:
        start_method = "fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn"
    ctx = multiprocessing.get_context(start_method)
    cancel = cancel or threading.Event()
    emit = on_event or (lambda kind, details: None)
    queue: collections.deque[tuple[Any, int]] = collections.deque((t, 1) for t in tasks)
    pool = [_Worker(ctx) for _ in range(max(1, min(workers, len(queue) or 1)))]
    try:
        while queue or any(w.job is not None for w in pool):
            if cancel.is_set():
                return False
            for i, w in enumerate(pool):
                if w.job is None and queue:
                    job = queue.popleft()
                    try:
                        w.conn.send(job[0])
                    except OSError:  # it died idle: a fresh one, the patient not yet tried
                        queue.appendleft(job)
                        w.stop()
                        pool[i] = _Worker(ctx)
                        continue
                    w.job = job
            busy = [w for w in pool if w.job is not None]
            ready = wait([w.conn for w in busy] + [w.proc.sentinel for w in busy], timeout=0.2)
            for i, w in enumerate(pool):
                if w.job is None:
                    continue
                task, attempt = w.job
                if w.conn in ready:
                    try:
                        kind, _patient, payload = w.conn.recv()
                    except (EOFError, OSError):
                        kind, payload = "died", None
                    if kind == "started":
                        emit(
                            "started", {"patient": task.patient, "attempt": attempt, "pid": payload}
                        )
                        continue
                    if kind in ("rows", "error"):
                        w.job = None
                        if kind == "rows":
                            rows = payload
                            for r in rows:
                                r["attempts"] = attempt
                        else:
                            rows = failed_rows(task, "internal_error", str(payload), attempt)
                        on_rows(task, rows)
                        continue
                elif w.proc.is_alive():
                    continue
                # the worker died holding this patient
                w.proc.join(1.0)
                code = w.proc.exitcode
                w.job = None
                w.stop()
                pool[i] = _Worker(ctx)
                emit("worker_died", {"patient": task.patient, "attempt": attempt, "exitcode": code})
                if attempt < MAX_ATTEMPTS:
                    queue.appendleft((task, attempt + 1))
                else:
                    msg = (
                        f"the worker process died (exit code {code}) on each of {attempt} attempts"
                    )
                    on_rows(task, failed_rows(task, "worker_died", msg, attempt))
        return True
    finally:
        for w in pool:
            if w.job is None and w.proc.is_alive():
                try:
                    w.conn.send(None)
                except (OSError, BrokenPipeError):
                    pass
        for w in pool:
            if w.job is None:
                w.proc.join(0.5)
            w.stop()


def _ray_patient(task: Any) -> list[dict[str, Any]]:
    return run_patient(task)


def run_ray(
    tasks: Iterable[Any],
    workers: int,
    on_rows: RowsCallback,
    *,
    cancel: threading.Event | None = None,
    address: str | None = None,
    task_fn: Callable[[Any], list[dict[str, Any]]] | None = None,
) -> bool:
    """Run ``tasks`` as Ray tasks (module docstring); False when cancelled first.

    ``task_fn`` replaces :func:`run_patient` (Ray ships it by value): for a test of what a
    worker that dies does to the rows.
    """
    import ray

    cancel = cancel or threading.Event()
    address = address or os.environ.get("RAY_ADDRESS") or None
    started_here = not ray.is_initialized()
    if started_here:
        kwargs: dict[str, Any] = {
            "include_dashboard": False,
            "log_to_driver": False,
            "configure_logging": False,
        }
        if address:
            kwargs["address"] = address
        else:
            # a local Ray's workers inherit this environment (PYTHONPATH included); a
            # cluster's nodes need the project installed
            kwargs["num_cpus"] = max(1, int(workers))
        ray.init(**kwargs)
    try:
        remote = ray.remote(num_cpus=1, max_retries=MAX_ATTEMPTS - 1)(task_fn or _ray_patient)
        refs = {remote.remote(t): t for t in tasks}
        while refs:
            if cancel.is_set():
                for ref in refs:
                    ray.cancel(ref, force=True)
                return False
            ready, _ = ray.wait(list(refs), num_returns=1, timeout=0.2)
            for ref in ready:
                task = refs.pop(ref)
                try:
                    rows = ray.get(ref)
                except ray.exceptions.WorkerCrashedError as exc:
                    rows = failed_rows(task, "worker_died", str(exc), MAX_ATTEMPTS)
                except ray.exceptions.RayError as exc:
                    rows = failed_rows(task, "internal_error", str(exc), 1)
                on_rows(task, rows)
        return True
    finally:
        if started_here:
            ray.shutdown()
