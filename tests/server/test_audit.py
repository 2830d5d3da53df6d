"""``GET /api/v1/audit``: newest first, paginated, ``since_id`` and ``action`` filters."""

from __future__ import annotations

from fastapi.testclient import TestClient


def _seed(app, n: int = 5) -> list[int]:
    store = app.state.store
    ids = []
    for k in range(n):
        entry = store.append_audit(
            actor="alice" if k % 2 else "operator",
            action="workphase.change" if k % 2 else "supervision.start",
            before=f"p{k}",
            after=f"p{k + 1}",
            details={"k": k},
        )
        ids.append(entry.id)
    return ids


def test_audit_lists_newest_first_with_every_field(app, client: TestClient, auth) -> None:
    ids = _seed(app)
    r = client.get("/api/v1/audit", headers=auth)
    assert r.status_code == 200
    body = r.json()
    assert body["total"] == 6  # + server.start
    assert [e["id"] for e in body["items"]] == ids[::-1] + [ids[0] - 1]
    newest = body["items"][0]
    assert newest == {
        "id": ids[-1],
        "at": newest["at"],
        "actor": "operator",
        "action": "supervision.start",
        "before": "p4",
        "after": "p5",
        "details": {"k": 4},
    }
    assert newest["at"].endswith("+00:00")
    assert body["items"][-1]["action"] == "server.start"
    assert body["items"][-1]["actor"] == "system"


def test_audit_pagination_and_filters(app, client: TestClient, auth) -> None:
    ids = _seed(app)
    page = client.get("/api/v1/audit", params={"limit": 2, "offset": 1}, headers=auth).json()
    assert [e["id"] for e in page["items"]] == [ids[3], ids[2]]
    assert (page["limit"], page["offset"], page["total"]) == (2, 1, 6)
    since = client.get("/api/v1/audit", params={"since_id": ids[2]}, headers=auth).json()
    assert [e["id"] for e in since["items"]] == [ids[4], ids[3]] and since["total"] == 2
    wp = client.get("/api/v1/audit", params={"action": "workphase"}, headers=auth).json()
    assert {e["action"] for e in wp["items"]} == {"workphase.change"} and wp["total"] == 2
    none = client.get("/api/v1/audit", params={"since_id": ids[-1]}, headers=auth).json()
    assert none == {"items": [], "total": 0, "limit": 100, "offset": 0}


def test_audit_query_errors_are_422(client: TestClient, auth) -> None:
    for params in (
        {"limit": 0},
        {"limit": 501},
        {"offset": -1},
        {"since_id": -1},
        {"since_id": "abc"},
        {"action": ""},
    ):
        r = client.get("/api/v1/audit", params=params, headers=auth)
        assert r.status_code == 422, params
        item = r.json()["detail"][0]
        assert item["loc"][0] == "query" and item["msg"] and item["type"]
