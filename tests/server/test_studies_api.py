"""``/api/v1/studies``: a real study run by the server (202, progress, results, summary,
figures), every refusal of a bad spec, cancel (rows kept), and a server stopped mid-study then
started again on the same data dir (the study is interrupted, resumes, and loses nothing)."""

from __future__ import annotations

import csv
import io
import struct
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from server.config import Settings
from server.main import create_app

TOKEN = "studies-operator-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
API = "/api/v1"
TIMEOUT_S = 240.0

TINY: dict[str, Any] = {
    "name": "tiny",
    "seed": 5,
    "scenario": "paper",
    "patients": 2,
    "punctures": 2,
    "iterations": 1,
    "synchronizers": ["fixed"],
    "parameters": {"period_cv": {"dist": "uniform", "low": 0.05, "high": 0.2}},
}


def make_client(data_dir: Path) -> TestClient:
    return TestClient(create_app(Settings(data_dir=data_dir, token=TOKEN, viewer=False)))


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("studies") / "data"


@pytest.fixture(scope="module")
def c(data_dir: Path) -> Iterator[TestClient]:
    with make_client(data_dir) as client:
        yield client


def wait_for(c: TestClient, study_id: str, pred, timeout_s: float = TIMEOUT_S) -> dict:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        r = c.get(f"{API}/studies/{study_id}", headers=AUTH)
        assert r.status_code == 200, r.text
        if pred(r.json()):
            return r.json()
        time.sleep(0.1)
    raise AssertionError(
        f"the study never got there: {c.get(f'{API}/studies/{study_id}', headers=AUTH).json()}"
    )


def csv_rows(c: TestClient, study_id: str) -> list[dict[str, str]]:
    r = c.get(f"{API}/studies/{study_id}/results.csv", headers=AUTH)
    assert r.status_code == 200
    return list(csv.DictReader(io.StringIO(r.text)))


@pytest.mark.parametrize(
    ("body", "field"),
    [
        ({"spec": {**TINY, "patients": -3}}, "patients"),
        ({"spec": {**TINY, "parameters": {"fle_mm": {"dist": "zipf"}}}}, "parameters.fle_mm.dist"),
        (
            {
                "spec": {
                    **TINY,
                    "parameters": {"period_s": {"dist": "uniform", "low": 5, "high": 4}},
                }
            },
            "parameters.period_s.low",
        ),
        ({"spec": {**TINY, "breathing": {"traces": "/nonexistent/folder"}}}, "breathing.traces"),
    ],
)
def test_a_bad_spec_is_422_naming_the_field_and_nothing_is_stored(
    c: TestClient, data_dir: Path, body: dict, field: str
) -> None:
    before = c.get(f"{API}/studies", headers=AUTH).json()["items"]
    r = c.post(f"{API}/studies", json=body, headers=AUTH)
    assert r.status_code == 422, r.text
    assert r.json()["detail"]["details"]["field"] == field
    assert c.get(f"{API}/studies", headers=AUTH).json()["items"] == before


def test_bad_run_options_and_ids(c: TestClient) -> None:
    assert (
        c.post(f"{API}/studies", json={"spec": TINY, "workers": 0}, headers=AUTH).status_code == 422
    )
    assert (
        c.post(f"{API}/studies", json={"spec": TINY, "backend": "slurm"}, headers=AUTH).status_code
        == 422
    )
    assert (
        c.post(f"{API}/studies", json={"spec": TINY, "colour": 1}, headers=AUTH).status_code == 422
    )
    assert c.get(f"{API}/studies/{'a' * 32}", headers=AUTH).status_code == 404
    assert c.get(f"{API}/studies/..%2F..%2Fetc", headers=AUTH).status_code in (404, 422)
    assert c.post(f"{API}/studies", json={"spec": TINY}).status_code == 401


def test_a_study_runs_to_done_with_rows_summary_and_figures(c: TestClient) -> None:
    r = c.post(f"{API}/studies", json={"spec": TINY, "workers": 2}, headers=AUTH)
    assert r.status_code == 202, r.text
    study = r.json()
    assert study["state"] == "queued" and study["links"]["status"] == f"{API}/studies/{study['id']}"
    seen: set[str] = set()

    def over(s: dict) -> bool:
        seen.add(s["state"])
        return s["state"] in ("done", "failed", "cancelled", "interrupted")

    done = wait_for(c, study["id"], over)
    assert done["state"] == "done", done
    assert "running" in seen or "queued" in seen
    assert done["patients_done"] == 2 and done["rows_done"] == 4 and done["rows_total"] == 4
    assert done["summary"]["rows"] == 4 and done["summary"]["complete"] is True
    rows = csv_rows(c, study["id"])
    assert sorted((r["patient"], r["puncture"]) for r in rows) == [
        ("0", "0"),
        ("0", "1"),
        ("1", "0"),
        ("1", "1"),
    ]
    pq = c.get(f"{API}/studies/{study['id']}/results.parquet", headers=AUTH)
    assert pq.status_code == 200 and pq.content[:4] == b"PAR1"
    summary = c.get(f"{API}/studies/{study['id']}/summary.json", headers=AUTH).json()
    assert summary["synchronizers"]["fixed"]["punctures"] == 4
    assert len(done["links"]["figures"]) == 2
    for url in done["links"]["figures"]:
        png = c.get(url, headers=AUTH)
        assert png.status_code == 200 and png.content[:8] == b"\x89PNG\r\n\x1a\n"
        assert struct.unpack(">II", png.content[16:24])[0] > 300
    bad = c.get(f"{API}/studies/{study['id']}/figures/nope.png", headers=AUTH)
    assert bad.status_code == 404 and "error_cdf" in bad.json()["detail"]["details"]["known"]
    assert c.delete(f"{API}/studies/{study['id']}", headers=AUTH).status_code == 409
    assert study["id"] in [s["id"] for s in c.get(f"{API}/studies", headers=AUTH).json()["items"]]


def test_cancel_keeps_the_rows_written(c: TestClient) -> None:
    spec = {**TINY, "name": "to-cancel", "patients": 6}
    study = c.post(f"{API}/studies", json={"spec": spec}, headers=AUTH).json()
    wait_for(c, study["id"], lambda s: s["state"] == "running" and s["patients_done"] >= 1)
    r = c.delete(f"{API}/studies/{study['id']}", headers=AUTH)
    assert r.status_code == 200, r.text
    assert r.json()["state"] == "cancelled"
    kept = csv_rows(c, study["id"])
    assert 2 <= len(kept) < 12 and len(kept) % 2 == 0
    assert r.json()["summary"]["rows"] == len(kept) and r.json()["summary"]["complete"] is False
    assert c.delete(f"{API}/studies/{study['id']}", headers=AUTH).status_code == 409


def test_a_study_survives_a_server_restart_and_resumes(tmp_path: Path) -> None:
    data_dir = tmp_path / "data"
    spec = {**TINY, "name": "restart", "patients": 3, "punctures": 1}
    with make_client(data_dir) as c1:
        study = c1.post(f"{API}/studies", json={"spec": spec}, headers=AUTH).json()
        wait_for(c1, study["id"], lambda s: s["state"] == "running" and s["patients_done"] >= 1)
    # the server stopped mid-study: the rows written are on disk, the study is resumable
    with make_client(data_dir) as c2:
        s = c2.get(f"{API}/studies/{study['id']}", headers=AUTH).json()
        assert s["state"] == "interrupted"
        kept = csv_rows(c2, study["id"])
        assert 1 <= len(kept) < 3
        r = c2.post(f"{API}/studies/{study['id']}/resume", headers=AUTH)
        assert r.status_code == 202 and r.json()["state"] == "queued"
        assert c2.post(f"{API}/studies/{study['id']}/resume", headers=AUTH).status_code == 409
        done = wait_for(c2, study["id"], lambda s: s["state"] in ("done", "failed"))
        assert done["state"] == "done" and done["rows_done"] == 3
        rows = csv_rows(c2, study["id"])
        assert len(rows) == 3  # nothing lost, nothing twice
        assert sorted(r["patient"] for r in rows) == ["0", "1", "2"]
        assert rows[: len(kept)] == kept
