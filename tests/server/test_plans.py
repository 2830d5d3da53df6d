"""``/api/v1/plans``: the same summary as ``ppsr plan --json`` for scenarios and CT requests,
every refusal (422 validation list or domain body, 404, 401), trajectories, the restart path
(rebuild from the stored source), the LRU provider and the ``--demo`` plan.

Plans cost ~0.5 s each to build, so one app (one store) serves the whole module.
"""

from __future__ import annotations

import json
import threading
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient
from scipy.spatial.transform import Rotation

from ppsr_cli import main
from ppsr_core.marker import MARKER_BALLS_M
from ppsr_core.planning import PlanSpec
from ppsr_core.planning.request import TOP_KEYS
from server.config import Settings
from server.main import create_app
from server.plans import (
    MAX_PLAN_SAMPLES,
    PlanNotFoundError,
    PlanProvider,
    scenario_source,
    spec_from_source,
)
from server.schemas import MAX_TRAJECTORY_POINTS, PlanCreate
from server.store import Store

TOKEN = "plans-operator-token-0123456789"

URL = "/api/v1/plans"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
PAPER = PlanSpec.scenario("paper").points


def _scans(T_ct_robot: np.ndarray, scale: float = 1.0) -> dict:
    """The paper points as a CT would see them (CT = T_ct_robot @ robot), times ``scale``."""

    def tr(p):
        return ((T_ct_robot[:3, :3] @ p + T_ct_robot[:3, 3]) * scale).tolist()

    return {
        phase: {
            "focus": tr(getattr(PAPER, f"focus_{phase}")),
            "skin_marker": tr(getattr(PAPER, f"skin_marker_{phase}")),
        }
        for phase in ("expiration", "inhalation")
    }


def _cli_summary(capsys, argv: list[str]) -> dict:
    assert main(["plan", *argv, "--json"]) == 0
    out, _ = capsys.readouterr()
    return json.loads(out)


def _same_summary(api: dict, cli: dict) -> None:
    """Equal except the build wall time (two builds)."""
    assert api.keys() == cli.keys()
    assert {k: v for k, v in api.items() if k != "build_wall_s"} == {
        k: v for k, v in cli.items() if k != "build_wall_s"
    }


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("plans") / "data"


@pytest.fixture(scope="module")
def mod_app(data_dir: Path):
    return create_app(Settings(data_dir=data_dir, token=TOKEN, viewer=False))


@pytest.fixture(scope="module")
def c(mod_app) -> Iterator[TestClient]:
    with TestClient(mod_app) as client:
        yield client
    assert mod_app.state.internal_errors == 0, "a request reached the catch-all 500 handler"


@pytest.fixture(scope="module")
def paper(c: TestClient) -> dict:
    r = c.post(URL, json={"scenario": "paper"}, headers=AUTH)
    assert r.status_code == 201, r.text
    return r.json()


# --- creation: the same summary as the CLI ---------------------------------------------------


def test_paper_scenario_matches_the_cli(c: TestClient, paper: dict, capsys) -> None:
    assert len(paper["id"]) == 32 and paper["created_at"].endswith("+00:00")
    assert (paper["name"], paper["actor"], paper["registration_id"]) == ("paper", "operator", None)
    assert paper["source"] == {
        "version": 1,
        "source": "scenario",
        "scenario": "paper",
        "overrides": {},
    }
    _same_summary(paper["summary"], _cli_summary(capsys, ["--scenario", "paper"]))
    s = paper["summary"]
    assert (s["scenario"], s["cycles"], s["duration_s"], s["n_samples"]) == ("paper", 2, 8.0, 8001)
    assert s["final_tip_to_focus_mm"] < 0.1
    assert c.get(f"{URL}/{paper['id']}", headers=AUTH).json() == paper


def test_scenario_overrides_match_the_cli(c: TestClient, capsys) -> None:
    body = {"scenario": "paper", "cycles": 4, "standoff_m": 0.04, "name": "long paper"}
    r = c.post(URL, json=body, headers=AUTH)
    assert r.status_code == 201, r.text
    plan = r.json()
    assert plan["name"] == "long paper"  # the record's name; the summary keeps the scenario
    cli = _cli_summary(capsys, ["--scenario", "paper", "--cycles", "4", "--standoff-m", "0.04"])
    _same_summary(plan["summary"], cli)
    assert (plan["summary"]["duration_s"], plan["summary"]["standoff_m"]) == (16.0, 0.04)


def test_scenario_breathing_override_keeps_the_rest(c: TestClient) -> None:
    """Clinical has a human heartbeat: a new period keeps it, heartbeat false removes it."""
    r = c.post(
        URL,
        json={"scenario": "clinical", "cycles": 2, "breathing": {"period_s": 3.0}},
        headers=AUTH,
    )
    assert r.status_code == 201, r.text
    s = r.json()["summary"]
    assert s["period_s"] == 3.0 and s["duration_s"] == 6.0
    assert s["heartbeat"] == {"rate_bpm": 70.0, "amplitude_mm": 1.0, "skin_fraction": 0.2}
    assert s["breathing"]["hysteresis_mm"] == 2.0  # clinical's, untouched
    spec = spec_from_source(r.json()["source"])
    assert spec.breathing.period_s == 3.0 and spec.heartbeat is not None
    off = spec_from_source(
        scenario_source("clinical", {"breathing": {"heartbeat": False, "exponent_n": 3}})
    )
    assert off.heartbeat is None and off.breathing.exponent_n == 3 and off.cycles == 4


def test_registration_id_request_matches_the_cli_file(c: TestClient, tmp_path, capsys) -> None:
    balls_ct = MARKER_BALLS_M @ Rotation.from_rotvec([0.2, -0.4, 1.1]).as_matrix().T + [
        0.05,
        -0.02,
        0.30,
    ]
    reg = c.post("/api/v1/registrations", json={"fiducials_ct": balls_ct.tolist()}, headers=AUTH)
    assert reg.status_code == 201, reg.text
    T_robot_ct = np.array(reg.json()["T_robot_ct"])
    scans_mm = _scans(np.linalg.inv(T_robot_ct), scale=1000.0)
    body = {
        "registration_id": reg.json()["id"],
        "scans": scans_mm,
        "units": "mm",
        "breathing": {"period_s": 4.0, "exponent_n": 2},
        "cycles": 2,
        "name": "ct plan",
    }
    r = c.post(URL, json=body, headers=AUTH)
    assert r.status_code == 201, r.text
    plan = r.json()
    assert plan["registration_id"] == reg.json()["id"] and plan["name"] == "ct plan"
    s = plan["summary"]
    for key in ("skin_marker", "focus"):
        for phase in ("expiration", "inhalation"):
            np.testing.assert_allclose(
                s["points_robot_m"][key][phase], getattr(PAPER, f"{key}_{phase}"), atol=1e-9
            )
    np.testing.assert_allclose(s["T_robot_ct"], T_robot_ct, atol=1e-12)
    assert 0.0 < s["tre_at_focus_mm"] < 5.0  # the registration came along: TRE at the focus
    # the same document with the registration inline, through `ppsr plan FILE.json`
    doc = {k: v for k, v in body.items() if k != "registration_id"}
    doc["registration"] = {"fiducials_ct": balls_ct.tolist()}
    path = tmp_path / "req.json"
    path.write_text(json.dumps(doc))
    _same_summary(s, _cli_summary(capsys, [str(path)]))
    # and the source alone rebuilds it (what a restart does)
    assert plan["source"]["request"]["registration"]["fiducials_ct"] == balls_ct.tolist()


def test_t_robot_ct_request(c: TestClient) -> None:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec([0.0, 0.0, np.pi / 2]).as_matrix()
    T[:3, 3] = [0.4, -0.1, 0.05]
    body = {"T_robot_ct": T.tolist(), "scans": _scans(np.linalg.inv(T))}
    r = c.post(URL, json=body, headers=AUTH)
    assert r.status_code == 201, r.text
    s = r.json()["summary"]
    assert s["scenario"] == "request"
    np.testing.assert_allclose(s["points_robot_m"]["focus"]["inhalation"], PAPER.focus_inhalation)
    np.testing.assert_allclose(
        s["points_ct_m"]["focus"]["inhalation"], body["scans"]["inhalation"]["focus"]
    )


# --- refusals ----------------------------------------------------------------------------------


def _robot_scans(focus_exp, skin_exp, focus_inh, skin_inh) -> dict:
    return {
        "frame": "robot",
        "scans": {
            "expiration": {"focus": focus_exp, "skin_marker": skin_exp},
            "inhalation": {"focus": focus_inh, "skin_marker": skin_inh},
        },
    }


@pytest.mark.parametrize(
    ("body", "code", "detail_key"),
    [
        ({"scenario": "paper", "cycles": 3}, "invalid_plan", "field"),
        ({"scenario": "paper", "cycles": 0}, "invalid_plan", "field"),
        ({"scenario": "paper", "standoff_m": -0.01}, "invalid_plan", "field"),
        ({"scenario": "paper", "cycles": 100}, "invalid_input", "max_samples"),
        ({"scenario": "paper", "breathing": {"period_s": 0.1}}, "invalid_input", None),
        (
            _robot_scans([1.5, 0, 0.2], [1.5, 0, 0.3], [1.5, 0.01, 0.2], [1.5, 0.01, 0.3]),
            "unreachable",
            "reason",
        ),
        (
            _robot_scans([3.0, 0.3, 0.2], [0.25, 0.26, 0.3], [0.2, 0.2, 0.1], [0.26, 0.27, 0.18]),
            "depth_beyond_stroke",
            "stroke_m",
        ),
    ],
)
def test_domain_refusals_are_422_with_the_error_body(c: TestClient, body, code, detail_key):
    r = c.post(URL, json=body, headers=AUTH)
    assert r.status_code == 422, r.text
    detail = r.json()["detail"]
    assert detail["code"] == code and detail["message"]
    if detail_key is not None:
        assert detail_key in detail["details"]
    if code == "unreachable":
        assert detail["details"]["reason"] == "distance"
    if code == "invalid_input" and detail_key == "max_samples":
        assert detail["details"]["max_samples"] == MAX_PLAN_SAMPLES


@pytest.mark.parametrize(
    "body",
    [
        {},
        {"scenario": "lung"},
        {"scenario": "paper", "cycle": 2},  # misspelt
        {"scenario": "paper", "scans": _scans(np.eye(4))},
        {"scenario": "paper", "T_robot_ct": np.eye(4).tolist()},
        {"scans": _scans(np.eye(4))},  # no frame
        {"scans": _scans(np.eye(4)), "frame": "robot", "T_robot_ct": np.eye(4).tolist()},
        {"scans": _scans(np.eye(4)), "frame": "ct"},
        {"scenario": "paper", "cycles": "2"},
        {"scenario": "paper", "cycles": 2.5},
        {"scenario": "paper", "standoff_m": True},
        {"scenario": "paper", "breathing": {"period": 4.0}},
        {"scenario": "paper", "breathing": {"heartbeat": "cat"}},
        {"frame": "robot", "scans": {"expiration": {"focus": [0, 0], "skin_marker": [0, 0, 0]}}},
        {"T_robot_ct": [[1, 0, 0]], "scans": _scans(np.eye(4))},
        {"frame": "robot", "units": "mm", "scans": _scans(np.eye(4), scale=1e8)},
    ],
)
def test_invalid_bodies_are_422_validation_lists(c: TestClient, body) -> None:
    r = c.post(URL, json=body, headers=AUTH)
    assert r.status_code == 422, r.text
    items = r.json()["detail"]
    assert isinstance(items, list) and items and all("msg" in i and "loc" in i for i in items)


def test_non_finite_numbers_are_422(c: TestClient) -> None:
    for text in (
        '{"scenario": "paper", "standoff_m": NaN}',
        '{"scenario": "paper", "standoff_m": Infinity}',
        '{"scenario": "paper", "breathing": {"period_s": 1e400}}',
    ):
        r = c.post(URL, content=text, headers={**AUTH, "Content-Type": "application/json"})
        assert r.status_code == 422, text
        assert isinstance(r.json()["detail"], list)


def test_unknown_registration_id_is_404(c: TestClient) -> None:
    body = {"registration_id": "0" * 32, "scans": _scans(np.eye(4))}
    r = c.post(URL, json=body, headers=AUTH)
    assert r.status_code == 404
    assert r.json()["detail"]["details"] == {"kind": "registration", "id": "0" * 32}


def test_unknown_plan_is_404_and_every_route_needs_the_token(c: TestClient, paper: dict) -> None:
    for path in (f"{URL}/{'f' * 32}", f"{URL}/{'f' * 32}/trajectory"):
        r = c.get(path, headers=AUTH)
        assert r.status_code == 404 and r.json()["detail"]["code"] == "not_found"
    for method, path in (
        ("POST", URL),
        ("GET", URL),
        ("GET", f"{URL}/{paper['id']}"),
        ("GET", f"{URL}/{paper['id']}/trajectory"),
    ):
        for headers in ({}, {"Authorization": "Bearer wrong-token-123456789"}):
            r = c.request(method, path, json={"scenario": "paper"}, headers=headers)
            assert r.status_code == 401, (method, path)
            assert r.json()["detail"]["code"] == "unauthorized"


def test_request_fields_cover_the_cli_document() -> None:
    """Every key `ppsr plan FILE.json` reads is a field of the API body, and vice versa."""
    api_only = {"scenario", "registration_id"}
    assert set(PlanCreate.model_fields) == set(TOP_KEYS) | api_only


# --- listing and trajectories --------------------------------------------------------------------


def test_list_is_paginated_newest_first(c: TestClient, paper: dict) -> None:
    page = c.get(URL, params={"limit": 200}, headers=AUTH).json()
    ids = [p["id"] for p in page["items"]]
    assert paper["id"] in ids and page["total"] == len(ids) >= 1
    times = [p["created_at"] for p in page["items"]]
    assert times == sorted(times, reverse=True)
    one = c.get(URL, params={"limit": 1, "offset": page["total"] - 1}, headers=AUTH).json()
    assert [p["id"] for p in one["items"]] == [ids[-1]] and one["limit"] == 1
    for params in ({"limit": 0}, {"limit": 201}, {"offset": -1}):
        assert c.get(URL, params=params, headers=AUTH).status_code == 422


def test_trajectory_downsampling(c: TestClient, mod_app, paper: dict) -> None:
    plan, _ = mod_app.state.plans.get(paper["id"])
    url = f"{URL}/{paper['id']}/trajectory"
    default = c.get(url, headers=AUTH).json()
    assert default["n_samples"] == 8001 and 2 <= default["n_points"] <= 1000
    assert default["t_s"][0] == 0.0 and default["t_s"][-1] == 8.0
    r = c.get(url, params={"max_points": 7}, headers=AUTH).json()
    assert r["n_points"] <= 7 and r["t_s"][-1] == 8.0 and r["stride"] == 1334
    r = c.get(url, params={"stride": 400}, headers=AUTH).json()
    assert r["stride"] == 400 and r["n_points"] == 21  # 0, 400, ..., 8000
    expected = plan.trajectory(400)
    for key in ("t_s", "q_d", "qd_d", "p_d", "tip_d", "skin_marker", "focus"):
        assert r[key] == expected[key]
    assert np.asarray(r["q_d"]).shape == (21, 7) and np.asarray(r["focus"]).shape == (21, 3)
    # the tip ends on the focus, the carriage starts at zero
    assert np.linalg.norm(np.subtract(r["tip_d"][-1], r["focus"][-1])) < 1e-4
    assert r["p_d"][0] == 0.0
    full = c.get(url, params={"stride": 1}, headers=AUTH).json()
    assert full["n_points"] == 8001 <= MAX_TRAJECTORY_POINTS


def test_trajectory_refusals(c: TestClient, paper: dict) -> None:
    url = f"{URL}/{paper['id']}/trajectory"
    both = c.get(url, params={"stride": 2, "max_points": 10}, headers=AUTH)
    assert both.status_code == 422 and both.json()["detail"]["code"] == "invalid_input"
    for params in ({"stride": 0}, {"max_points": 1}, {"max_points": 10_002}, {"stride": "x"}):
        r = c.get(url, params=params, headers=AUTH)
        assert r.status_code == 422 and isinstance(r.json()["detail"], list), params
    long = c.post(URL, json={"scenario": "paper", "cycles": 6}, headers=AUTH).json()  # 24001
    r = c.get(f"{URL}/{long['id']}/trajectory", params={"stride": 1}, headers=AUTH)
    assert r.status_code == 422 and "max_points" in r.json()["detail"]["message"]
    r = c.get(f"{URL}/{long['id']}/trajectory", params={"stride": 3}, headers=AUTH)
    assert r.status_code == 200 and r.json()["n_points"] == 8001


def test_plan_creation_is_audited(c: TestClient, paper: dict) -> None:
    audit = c.get("/api/v1/audit", params={"action": "plan", "limit": 500}, headers=AUTH).json()
    entry = next(e for e in audit["items"] if e["details"]["plan_id"] == paper["id"])
    assert entry["action"] == "plan.create" and entry["actor"] == "operator"
    assert entry["details"]["feasible"] is paper["summary"]["feasible"]


# --- rebuild after a restart, the provider -----------------------------------------------------


def test_a_new_process_rebuilds_the_same_plan(mod_app, data_dir: Path, paper: dict) -> None:
    built, spec = mod_app.state.plans.get(paper["id"])
    with Store.open(data_dir) as store:  # what the next start sees: only the stored source
        provider = PlanProvider(store)
        again, spec_again = provider.get(paper["id"])
        assert provider.builds == 1
    assert repr(spec_again) == repr(spec)
    for name in ("t", "q_d", "qd_d", "qdd_d", "tip_d", "skin_marker", "focus", "depth_d"):
        np.testing.assert_allclose(getattr(again, name), getattr(built, name), rtol=0, atol=1e-12)
    assert {k: v for k, v in again.summary().items() if k != "build_wall_s"} == {
        k: v for k, v in paper["summary"].items() if k != "build_wall_s"
    }


def test_provider_builds_once_per_id_and_evicts_lru(data_dir: Path, paper: dict, c) -> None:
    with Store.open(data_dir) as store:
        other = store.list_plans(limit=200).items
        second = next(p.id for p in other if p.id != paper["id"] and p.summary["n_samples"] < 9000)
        provider = PlanProvider(store, maxsize=1)
        results: list[object] = []
        threads = [
            threading.Thread(target=lambda: results.append(provider.get(paper["id"])[0]))
            for _ in range(4)
        ]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert provider.builds == 1 and all(r is results[0] for r in results)
        provider.get(second)
        assert provider.cached_ids() == [second] and provider.builds == 2
        provider.get(paper["id"])  # evicted: built again
        assert provider.builds == 3
        with pytest.raises(PlanNotFoundError) as err:
            provider.get("f" * 32)
        assert isinstance(err.value, KeyError) and "not found" in str(err.value)


# --- ppsr serve --demo -------------------------------------------------------------------------


def test_demo_creates_the_paper_and_ct_plans_once(tmp_path: Path) -> None:
    settings = Settings(data_dir=tmp_path / "d", token=TOKEN, viewer=False)
    ids = []
    for _ in range(2):
        app = create_app(settings, demo_scenario="paper")
        with TestClient(app) as client:
            page = client.get(URL, headers=AUTH).json()
            start = client.get(
                "/api/v1/audit", params={"action": "server.start", "limit": 1}, headers=AUTH
            ).json()["items"][0]
        # The paper demo and, beside it, the CT-based one (server/ct.py), each once.
        assert page["total"] == 2
        by_name = {p["name"]: p for p in page["items"]}
        assert set(by_name) == {"demo", "demo-ct"}
        assert by_name["demo-ct"]["source"]["ct"]["expiration_id"]
        demo = by_name["demo"]
        assert demo["name"] == "demo" and demo["actor"] == "system"
        assert demo["summary"]["scenario"] == "paper"
        assert start["details"]["demo_plan_id"] == demo["id"]
        ids.append(demo["id"])
    assert ids[0] == ids[1]


# --- the bench hook ------------------------------------------------------------------------------


def test_bench_hook_measures_post_plans_latency() -> None:
    from bench import api_latency

    out = api_latency.run(requests=3, warmup=1)
    assert out["name"] == "api_post_plans_latency" and out["requests"] == 3
    assert 0.0 < out["min_ms"] <= out["p50_ms"] <= out["p99_ms"] <= out["max_ms"]
    # every request built a plan: the latency is at least the planner's own time
    assert out["p50_ms"] >= 0.9 * out["build_p50_ms"] > 0.0
