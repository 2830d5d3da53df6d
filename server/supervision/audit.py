"""The audit writer of the supervision session (one thread, the store's only supervision
writer) and crash recovery (a run the previous process left in flight).

Part of :mod:`server.supervision`.
"""

from __future__ import annotations

import contextlib
import json
import logging
import queue
import threading
from pathlib import Path
from typing import Any

from server.supervision.state import FINAL, Workphase

logger = logging.getLogger("ppsr.session")

# --- audit writer ---------------------------------------------------------------------------


class AuditWriter:
    """Writes audit entries from a queue on its own thread, so the control loop never waits on
    SQLite. :meth:`flush` waits until everything queued so far is written."""

    def __init__(self, store: Any) -> None:
        self._store = store
        self._queue: queue.SimpleQueue[dict[str, Any] | threading.Event | None] = (
            queue.SimpleQueue()
        )
        self._thread = threading.Thread(target=self._loop, name="ppsr-audit", daemon=True)
        self._thread.start()
        self.failures = 0

    def put(self, **entry: Any) -> None:
        self._queue.put(entry)

    def flush(self, timeout: float = 5.0) -> bool:
        if not self._thread.is_alive():
            return False
        done = threading.Event()
        self._queue.put(done)
        return done.wait(timeout)

    def close(self, timeout: float = 5.0) -> None:
        if self._thread.is_alive():
            self._queue.put(None)
            self._thread.join(timeout)

    def _loop(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            if isinstance(item, threading.Event):
                item.set()
                continue
            try:
                self._store.append_audit(**item)
            except Exception:  # the log must never take the control loop down
                self.failures += 1
                logger.exception("audit entry could not be written: %s", item.get("action"))


# --- crash recovery -------------------------------------------------------------------------

#: Audit action of a supervision run found interrupted at start-up.
RECOVERED_ACTION = "supervision.recovered"
_ENDED = frozenset({Workphase.IDLE.value, *(w.value for w in FINAL)})
_NEEDLE_OUT = frozenset(
    {Workphase.INSERTING.value, Workphase.HOLDING.value, Workphase.RETRACTING.value}
)


def record_interrupted_run(
    store: Any, actor: str = "system", *, record_dir: str | Path | None = None
) -> Any:
    """Record, once, a supervision run that the previous process left in flight.

    First the dead-man records the controller process left in ``record_dir`` (it lost the
    server, retracted the needle and ended the run in fault: ``controller.py``): each becomes
    a ``supervision.recovered`` entry (before = the workphase the controller was in, after =
    ``fault``, details as below plus ``controller_record``, the record itself) unless the run's
    end is already in the log; the file is then removed.

    Then the audit log, newest first: when the latest ``supervision.workphase`` entry is not
    idle/aborted/done/fault and no ``supervision.recovered`` entry came after it, the run never
    recorded its end (the process died), and a ``supervision.recovered`` entry is appended:
    before = that workphase, after = ``failed``, details ``run_id``, ``plan_id``,
    ``last_workphase``, ``last_t_s``, ``last_depth_m`` (as audited at that last change: the
    depth at the crash itself is unknown), ``needle_may_be_inserted``, ``last_entry_id``,
    ``reason``. Entries still queued in the audit writer when the process died are lost, so
    the last workphase may lag the real one by a few milliseconds.

    Args:
        store: The :class:`~server.store.Store` (``list_audit``, ``append_audit``).
        actor: Actor of the entry.
        record_dir: Where the controller leaves its records (None: none are read).

    Returns:
        The last appended ``AuditEntry``, or None (nothing was interrupted, or the log could
        not be read: logged, never raised, so a damaged log never stops the server from
        starting).
    """
    recovered = None
    if record_dir is not None:
        for path in sorted(Path(record_dir).glob(f"{RECORD_PREFIX}*.json")):
            try:
                entry = _recover_record(store, actor, path)
            except Exception:
                logger.exception("could not audit the controller record %s", path)
                continue
            recovered = entry or recovered
    last = _recover_from_log(store, actor)
    return last or recovered


#: File name prefix of the controller's dead-man records (``controller.py`` writes them).
RECORD_PREFIX = "controller-run-"


def remove_record(record_dir: str | Path, run_id: str) -> None:
    """Remove the dead-man record of ``run_id`` (its end reached the log another way)."""
    with contextlib.suppress(OSError):
        (Path(record_dir) / f"{RECORD_PREFIX}{run_id}.json").unlink()


def _run_ended_in_log(store: Any, run_id: str) -> bool:
    page = store.list_audit(action="supervision", limit=200)
    for entry in page.items:
        details = entry.details or {}
        if details.get("run_id") != run_id:
            continue
        if entry.action == RECOVERED_ACTION:
            return True
        if entry.action == "supervision.workphase" and entry.after in _ENDED:
            return True
    return False


def _recover_record(store: Any, actor: str, path: Path) -> Any:
    record = json.loads(path.read_text())
    run_id = record.get("run_id")
    entry = None
    if not _run_ended_in_log(store, run_id):
        entry = store.append_audit(
            actor=actor,
            action=RECOVERED_ACTION,
            before=record.get("last_workphase"),
            after=record.get("workphase", Workphase.FAULT.value),
            details={
                "run_id": run_id,
                "plan_id": record.get("plan_id"),
                "last_workphase": record.get("last_workphase"),
                "last_t_s": record.get("t_s"),
                "last_depth_m": record.get("depth_m"),
                "needle_may_be_inserted": not record.get("needle_retracted", False),
                "reason": f"the controller lost the server: {record.get('reason')}",
                "controller_record": record,
            },
        )
    path.unlink()
    return entry


def _recover_from_log(store: Any, actor: str) -> Any:
    try:
        offset = 0
        while True:
            page = store.list_audit(action="supervision", limit=200, offset=offset)
            for entry in page.items:
                if entry.action == RECOVERED_ACTION:
                    return None
                if entry.action != "supervision.workphase":
                    continue
                if entry.after in _ENDED:
                    return None
                details = entry.details or {}
                return store.append_audit(
                    actor=actor,
                    action=RECOVERED_ACTION,
                    before=entry.after,
                    after="failed",
                    details={
                        "run_id": details.get("run_id"),
                        "plan_id": details.get("plan_id"),
                        "last_workphase": entry.after,
                        "last_t_s": details.get("t_s"),
                        "last_depth_m": details.get("depth_m"),
                        "needle_may_be_inserted": entry.after in _NEEDLE_OUT,
                        "last_entry_id": entry.id,
                        "last_at": entry.at,
                        "reason": "server restarted while the supervision run was in flight",
                    },
                )
            offset += len(page.items)
            if not page.items or offset >= page.total:
                return None
    except Exception:
        logger.exception("could not check the audit log for an interrupted supervision run")
        return None
