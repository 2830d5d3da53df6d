"""The SQLite store: round trips, state rules, append-only audit, durability across restarts."""

from __future__ import annotations

import math
import os
import signal
import sqlite3
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import numpy as np
import pytest

from server.store import (
    RESTART_REASON,
    SCHEMA_VERSION,
    NotFoundError,
    StateConflictError,
    Store,
    StoreError,
)

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture
def store(tmp_path: Path):
    with Store.open(tmp_path) as s:
        yield s


def _registration(store: Store, fre_mm: float = 0.12, actor: str = "operator"):
    return store.create_registration(
        request={"fiducials_ct": [[0.0, 0.0, 0.0]] * 3, "units": "m"},
        result={"fre_mm": fre_mm, "T_marker_ct": np.eye(4), "residuals_mm": [0.1, 0.2, 0.05]},
        actor=actor,
    )


def _plan(store: Store, registration_id: str | None = None):
    return store.create_plan(
        name="paper",
        spec={"scenario": "paper", "cycles": 10},
        summary={"duration_s": 40.0, "feasible": True},
        actor="operator",
        registration_id=registration_id,
    )


def test_file_is_wal_with_foreign_keys_and_schema_version(tmp_path: Path, store: Store) -> None:
    assert (tmp_path / "ppsr.sqlite3").is_file()
    assert store.schema_version() == SCHEMA_VERSION
    conn = sqlite3.connect(tmp_path / "ppsr.sqlite3")
    assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    tables = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type='table'")}
    assert {"registrations", "plans", "simulations", "audit", "schema_version"} <= tables
    conn.close()
    assert store._conn.execute("PRAGMA foreign_keys").fetchone()[0] == 1


def test_registration_round_trip_and_numpy_is_stored_as_lists(store: Store) -> None:
    rec = _registration(store)
    assert len(rec.id) == 32 and int(rec.id, 16) >= 0
    got = store.get_registration(rec.id)
    assert got == rec
    assert got.result["T_marker_ct"] == np.eye(4).tolist()
    assert got.fre_mm == pytest.approx(0.12)
    assert got.created_at.endswith("+00:00")


def test_unknown_ids_raise_not_found(store: Store) -> None:
    for getter, kind in (
        (store.get_registration, "registration"),
        (store.get_plan, "plan"),
        (store.get_simulation, "simulation"),
    ):
        with pytest.raises(NotFoundError) as info:
            getter("0" * 32)
        assert info.value.kind == kind and info.value.id == "0" * 32


def test_list_registrations_newest_first_with_pages(store: Store) -> None:
    ids = [_registration(store, fre_mm=0.01 * k).id for k in range(5)]
    page = store.list_registrations(limit=2, offset=0)
    assert page.total == 5
    assert [r.id for r in page.items] == ids[::-1][:2]
    page2 = store.list_registrations(limit=2, offset=4)
    assert [r.id for r in page2.items] == [ids[0]]
    with pytest.raises(ValueError):
        store.list_registrations(limit=0)


def test_non_finite_numbers_are_refused_and_nothing_is_written(store: Store) -> None:
    with pytest.raises(ValueError):
        _registration(store, fre_mm=math.nan)
    with pytest.raises(ValueError):
        store.create_registration(
            request={}, result={"fre_mm": 0.1, "x": [1.0, math.inf]}, actor="operator"
        )
    assert store.list_registrations().total == 0


def test_plan_needs_an_existing_registration(store: Store) -> None:
    with pytest.raises(NotFoundError):
        _plan(store, registration_id="f" * 32)
    reg = _registration(store)
    plan = _plan(store, registration_id=reg.id)
    assert store.get_plan(plan.id) == plan
    assert store.list_plans().total == 1
    # the foreign key holds in SQL too
    with pytest.raises(sqlite3.IntegrityError):
        store._conn.execute(
            "INSERT INTO plans VALUES ('x', 't', 'a', 'n', 'no-such-registration', '{}', '{}')"
        )


def test_simulation_lifecycle(store: Store) -> None:
    plan = _plan(store)
    with pytest.raises(NotFoundError):
        store.create_simulation(plan_id="e" * 32, request={}, total_iterations=3, actor="op")
    sim = store.create_simulation(
        plan_id=plan.id, request={"iterations": 3}, total_iterations=3, actor="alice"
    )
    assert (sim.status, sim.progress_done, sim.progress_total) == ("queued", 0, 3)
    assert sim.started_at is None and sim.iterations == [] and not sim.terminal

    with pytest.raises(StateConflictError):
        store.update_simulation(sim.id, status="done")  # queued -> done skips running

    sim = store.update_simulation(sim.id, status="running")
    assert sim.started_at is not None
    for k in range(3):
        sim = store.update_simulation(
            sim.id,
            progress_done=k + 1,
            append_iterations=[{"iteration": k, "err_mm": 1.0 / (k + 1)}],
        )
    assert [it["iteration"] for it in sim.iterations] == [0, 1, 2]
    assert sim.progress_done == 3
    sim = store.update_simulation(
        sim.id, status="done", result={"final": {"tip_error_max_mm": 0.4}}
    )
    assert sim.terminal and sim.finished_at is not None
    assert store.get_simulation(sim.id).result == {"final": {"tip_error_max_mm": 0.4}}

    with pytest.raises(StateConflictError) as info:
        store.update_simulation(sim.id, status="cancelled")
    assert info.value.details["current"] == "done"
    with pytest.raises(ValueError):
        store.update_simulation(sim.id, status="exploded")  # type: ignore[arg-type]

    other = store.create_simulation(plan_id=plan.id, request={}, total_iterations=1, actor="op")
    assert [s.id for s in store.list_simulations(plan_id=plan.id).items] == [other.id, sim.id]
    assert store.list_simulations(plan_id="nope").total == 0


def test_status_check_constraint_holds_in_sql(store: Store) -> None:
    plan = _plan(store)
    sim = store.create_simulation(plan_id=plan.id, request={}, total_iterations=1, actor="op")
    with pytest.raises(sqlite3.IntegrityError):
        store._conn.execute("UPDATE simulations SET status = 'weird' WHERE id = ?", (sim.id,))


def test_audit_is_append_only(tmp_path: Path, store: Store) -> None:
    first = store.append_audit(actor="alice", action="supervision.start", after="learning")
    store.append_audit(
        actor="alice",
        action="workphase.change",
        before="learning",
        after="armed",
        details={"iteration": 5},
    )
    conn = sqlite3.connect(tmp_path / "ppsr.sqlite3")
    for sql in (
        "UPDATE audit SET actor = 'mallory' WHERE id = ?",
        "DELETE FROM audit WHERE id = ?",
    ):
        with pytest.raises(sqlite3.IntegrityError, match="append-only"):
            conn.execute(sql, (first.id,))
    conn.close()
    assert store.list_audit().items[-1] == first


def test_list_audit_newest_first_since_id_and_action_prefix(store: Store) -> None:
    entries = [
        store.append_audit(actor="operator", action=a)
        for a in ("supervision.start", "workphase.change", "supervision.abort", "supervisionx")
    ]
    page = store.list_audit()
    assert [e.id for e in page.items] == [e.id for e in entries[::-1]]
    newer = store.list_audit(since_id=entries[1].id)
    assert [e.action for e in newer.items] == ["supervisionx", "supervision.abort"]
    assert newer.total == 2
    sup = store.list_audit(action="supervision")
    assert [e.action for e in sup.items] == ["supervision.abort", "supervision.start"]
    assert store.list_audit(action="supervision.abort").total == 1
    assert [e.id for e in store.list_audit(limit=1, offset=1).items] == [entries[2].id]


def test_two_stores_on_one_file_see_each_others_writes(tmp_path: Path) -> None:
    a = Store.open(tmp_path)
    b = Store.open(tmp_path)
    rec = _registration(a)
    assert b.get_registration(rec.id) == rec
    entry = b.append_audit(actor="bob", action="note")
    assert a.list_audit(since_id=entry.id - 1).items[0] == entry
    a.close()
    b.close()
    with Store.open(tmp_path) as c:
        assert c.get_registration(rec.id) == rec


def test_inflight_runs_are_marked_failed_at_the_next_open(tmp_path: Path) -> None:
    with Store.open(tmp_path) as s:
        plan = _plan(s)
        queued = s.create_simulation(plan_id=plan.id, request={}, total_iterations=5, actor="op")
        running = s.create_simulation(plan_id=plan.id, request={}, total_iterations=5, actor="op")
        s.update_simulation(running.id, status="running", progress_done=2)
        done = s.create_simulation(plan_id=plan.id, request={}, total_iterations=1, actor="op")
        s.update_simulation(done.id, status="running")
        s.update_simulation(done.id, status="done", result={"ok": True})
        assert s.recovered_simulation_ids == ()
    with Store.open(tmp_path) as s:
        assert set(s.recovered_simulation_ids) == {queued.id, running.id}
        for sim_id in (queued.id, running.id):
            sim = s.get_simulation(sim_id)
            assert sim.status == "failed" and sim.finished_at is not None
            assert sim.error == {"code": "interrupted", "message": RESTART_REASON, "details": {}}
        assert s.get_simulation(running.id).progress_done == 2  # what was done is kept
        assert s.get_simulation(done.id).status == "done"
        audit = s.list_audit(action="simulation.failed_on_restart")
        assert {e.details["simulation_id"] for e in audit.items} == {queued.id, running.id}
        assert {e.before for e in audit.items} == {"queued", "running"}
        assert all(e.actor == "system" and e.after == "failed" for e in audit.items)


def test_concurrent_writers_from_threads(store: Store) -> None:
    errors: list[BaseException] = []

    def work(k: int) -> None:
        try:
            for i in range(40):
                store.append_audit(actor=f"t{k}", action="note", details={"i": i})
                if i % 10 == 0:
                    store.list_audit(limit=5)
        except BaseException as exc:  # pragma: no cover - reported below
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(k,)) for k in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    page = store.list_audit(limit=1000)
    assert page.total == 240
    assert len({e.id for e in page.items}) == 240


def test_newer_schema_and_foreign_files_are_refused(tmp_path: Path) -> None:
    with Store.open(tmp_path) as s:
        s._conn.execute("INSERT INTO schema_version VALUES (?, 'later')", (SCHEMA_VERSION + 1,))
    with pytest.raises(StoreError, match="newer"):
        Store.open(tmp_path)
    junk = tmp_path / "junk"
    junk.mkdir()
    (junk / "ppsr.sqlite3").write_bytes(b"this is not a database" * 100)
    with pytest.raises(StoreError, match="not a usable ppsr store"):
        Store.open(junk)


def test_closed_store_refuses_calls(tmp_path: Path) -> None:
    s = Store.open(tmp_path)
    s.close()
    s.close()  # idempotent
    assert not s.ping()
    with pytest.raises(StoreError):
        s.append_audit(actor="a", action="b")


_WRITER = textwrap.dedent(
    """
    import sys
    from server.store import Store
    store = Store.open(sys.argv[1])
    k = 0
    while True:
        rec = store.create_registration(
            request={"k": k, "pad": "x" * 2000}, result={"fre_mm": 0.1 * (k % 7)}, actor="w"
        )
        print(rec.id, flush=True)
        k += 1
    """
)


def test_sigkill_mid_write_loses_no_committed_record(tmp_path: Path) -> None:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen(
        [sys.executable, "-c", _WRITER, str(tmp_path)],
        stdout=subprocess.PIPE,
        text=True,
        env=env,
        cwd=REPO,
    )
    assert proc.stdout is not None
    committed = [proc.stdout.readline().strip() for _ in range(60)]
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=10)
    assert all(len(i) == 32 for i in committed)
    with Store.open(tmp_path) as s:
        assert s._conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        for rec_id in committed:
            assert s.get_registration(rec_id).actor == "w"
        assert s.list_registrations().total >= len(committed)
