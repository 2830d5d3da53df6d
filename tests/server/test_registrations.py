"""``/api/v1/registrations``: real registrations of a known transform, and every refusal.

Bad input must give 422 (validation list, or the domain's ``{code, message, details}``), 404 or
413, never a 500: the ``client`` fixture fails the test if the catch-all handler was reached.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from ppsr_core.marker import MARKER_BALLS_M

URL = "/api/v1/registrations"
ROTATION = Rotation.from_euler("zyx", [-35.0, 20.0, 110.0], degrees=True).as_matrix()
TRANSLATION_M = np.array([0.041, 0.213, -0.118])
PERM = [3, 1, 0, 2]  # CT ball k is model ball PERM[k]


def balls_ct_m() -> np.ndarray:
    """Marker M as the CT sees it: rotated, translated, shuffled. Shape: (4, 3) [m]."""
    return (MARKER_BALLS_M @ ROTATION.T + TRANSLATION_M)[PERM]


def T_marker_ct_true() -> np.ndarray:
    T_ct_marker = np.eye(4)
    T_ct_marker[:3, :3], T_ct_marker[:3, 3] = ROTATION, TRANSLATION_M
    return np.linalg.inv(T_ct_marker)


def body(**overrides):
    doc = {"fiducials_ct": balls_ct_m().tolist()}
    doc.update(overrides)
    return doc


@pytest.fixture(scope="module")
def robot():
    from ppsr_core.robot import default_robot

    return default_robot()


def post_raw(client: TestClient, auth, text: str):
    return client.post(URL, content=text, headers={**auth, "Content-Type": "application/json"})


# --- successful registrations ---------------------------------------------------------------


def test_register_recovers_the_known_transform(client: TestClient, auth, robot) -> None:
    r = client.post(URL, json=body(), headers=auth)
    assert r.status_code == 201, r.text
    reg = r.json()
    assert len(reg["id"]) == 32 and reg["created_at"].endswith("+00:00")
    np.testing.assert_allclose(reg["T_marker_ct"], T_marker_ct_true(), atol=1e-9)
    assert reg["fre_mm"] < 1e-6 and max(reg["residuals_mm"]) < 1e-6
    # fiducials_ct[matched_order[i]] is model ball i
    assert [PERM.index(i) for i in range(4)] == reg["matched_order"]
    assert reg["joint_positions_source"] == "q_home"
    np.testing.assert_allclose(reg["joint_positions_rad"], robot.q_home, atol=0)
    T_robot_marker = robot.T_robot_marker(np.asarray(robot.q_home))
    np.testing.assert_allclose(reg["T_robot_marker"], T_robot_marker, atol=1e-12)
    np.testing.assert_allclose(reg["T_robot_ct"], T_robot_marker @ T_marker_ct_true(), atol=1e-9)
    assert (reg["fle_mm"], reg["fre_threshold_mm"], reg["units"]) == (0.25, 1.0, "m")
    assert reg["n_fiducials"] == 4 and reg["tre_mm"] is None


def test_millimetres_joints_and_targets(client: TestClient, auth, robot) -> None:
    q = np.array(robot.q_home, dtype=float)
    q[:6] += np.array([0.2, -0.3, 0.25, 0.1, -0.4, 0.6])
    q = np.clip(q, robot.lower, robot.upper)
    target_ct_m = np.array([0.05, 0.20, -0.05])
    doc = body(
        fiducials_ct=(balls_ct_m() * 1000.0).tolist(),
        units="mm",
        joint_positions_rad=q[:6].tolist(),
        targets_ct=[(target_ct_m * 1000.0).tolist()],
        fle_mm=0.4,
        fre_threshold_mm=0.5,
    )
    r = client.post(URL, json=doc, headers=auth)
    assert r.status_code == 201, r.text
    reg = r.json()
    np.testing.assert_allclose(reg["T_marker_ct"], T_marker_ct_true(), atol=1e-9)
    assert reg["joint_positions_source"] == "input"
    q_used = np.array(reg["joint_positions_rad"])
    np.testing.assert_allclose(q_used[:6], q[:6], atol=0)
    assert q_used[6] == 0.0
    T_robot_ct = robot.T_robot_marker(q_used) @ T_marker_ct_true()
    np.testing.assert_allclose(reg["T_robot_ct"], T_robot_ct, atol=1e-9)
    np.testing.assert_allclose(
        reg["targets_robot"][0], T_robot_ct[:3, :3] @ target_ct_m + T_robot_ct[:3, 3], atol=1e-9
    )
    assert len(reg["tre_mm"]) == 1 and 0.0 < reg["tre_mm"][0] < 5.0
    assert (reg["units"], reg["fle_mm"], reg["fre_threshold_mm"]) == ("mm", 0.4, 0.5)


def test_get_list_and_audit(client: TestClient, auth, alice) -> None:
    first = client.post(URL, json=body(), headers=auth).json()
    second = client.post(URL, json=body(fle_mm=0.1), headers=alice).json()
    assert client.get(f"{URL}/{first['id']}", headers=auth).json() == first
    page = client.get(URL, headers=auth).json()
    assert [r["id"] for r in page["items"]] == [second["id"], first["id"]]
    assert page["total"] == 2
    page = client.get(URL, params={"limit": 1, "offset": 1}, headers=auth).json()
    assert [r["id"] for r in page["items"]] == [first["id"]]
    audit = client.get("/api/v1/audit", params={"action": "registration"}, headers=auth).json()
    assert [(e["actor"], e["details"]["registration_id"]) for e in audit["items"]] == [
        ("alice", second["id"]),
        ("operator", first["id"]),
    ]


def test_unknown_id_is_404(client: TestClient, auth) -> None:
    for rid in ("0" * 32, "not-a-hex-id"):
        r = client.get(f"{URL}/{rid}", headers=auth)
        assert r.status_code == 404
        assert r.json()["detail"] == {
            "code": "not_found",
            "message": f"registration {rid!r} not found",
            "details": {"kind": "registration", "id": rid},
        }


# --- refused bodies: validation (list format) -----------------------------------------------

_P = balls_ct_m().tolist()
RAW_BAD = {
    "nan literal": '{"fiducials_ct": [[NaN, 0, 0], [0.1, 0, 0], [0, 0.1, 0], [0, 0, 0.1]]}',
    "infinity literal": '{"fiducials_ct": [[Infinity, 0, 0], [0.1, 0, 0], [0, 0.1, 0]]}',
    "minus infinity": '{"fiducials_ct": [[-Infinity, 0, 0], [0.1, 0, 0], [0, 0.1, 0]]}',
    "overflow 1e400": '{"fiducials_ct": [[1e400, 0, 0], [0.1, 0, 0], [0, 0.1, 0]]}',
    "nan fle": json.dumps({"fiducials_ct": _P})[:-1] + ', "fle_mm": NaN}',
    "nan joint": json.dumps({"fiducials_ct": _P})[:-1]
    + ', "joint_positions_rad": [0, 0, 0, 0, 0, NaN]}',
}


@pytest.mark.parametrize("text", RAW_BAD.values(), ids=RAW_BAD.keys())
def test_non_finite_json_literals_are_422(client: TestClient, auth, text: str) -> None:
    r = post_raw(client, auth, text)
    assert r.status_code == 422, r.text
    items = r.json()["detail"]
    assert any(i["type"] == "finite_number" for i in items), items
    assert "NaN" not in r.text and "Infinity" not in r.text  # the input is not echoed


BAD_BODIES = {
    "missing fiducials": ({}, "missing", ["body", "fiducials_ct"]),
    "typo field": (
        {"fiducial_ct": _P, "fiducials_ct": _P},
        "extra_forbidden",
        ["body", "fiducial_ct"],
    ),
    "string number": (
        {"fiducials_ct": [["0.1", 0, 0]] + _P[1:]},
        "float_type",
        ["body", "fiducials_ct", 0, 0],
    ),
    "boolean number": (
        {"fiducials_ct": [[True, 0, 0]] + _P[1:]},
        "float_type",
        ["body", "fiducials_ct", 0, 0],
    ),
    "2d point": ({"fiducials_ct": [[0.1, 0.2]] + _P[1:]}, "too_short", ["body", "fiducials_ct", 0]),
    "4d point": (
        {"fiducials_ct": [[0.1, 0.2, 0.3, 0.4]] + _P[1:]},
        "too_long",
        ["body", "fiducials_ct", 0],
    ),
    "two points": ({"fiducials_ct": _P[:2]}, "too_short", ["body", "fiducials_ct"]),
    "65 points": ({"fiducials_ct": [_P[0]] * 65}, "too_long", ["body", "fiducials_ct"]),
    "not a list": ({"fiducials_ct": "balls"}, "list_type", ["body", "fiducials_ct"]),
    "unit cm": ({"fiducials_ct": _P, "units": "cm"}, "literal_error", ["body", "units"]),
    "far away": (
        {"fiducials_ct": [[2e4, 0, 0]] + _P[1:]},
        "value_error",
        ["body"],
    ),
    "five joints": (
        {"fiducials_ct": _P, "joint_positions_rad": [0.0] * 5},
        "too_short",
        ["body", "joint_positions_rad"],
    ),
    "joint 11 rad": (
        {"fiducials_ct": _P, "joint_positions_rad": [11.0, 0, 0, 0, 0, 0]},
        "less_than_equal",
        ["body", "joint_positions_rad", 0],
    ),
    "negative fle": (
        {"fiducials_ct": _P, "fle_mm": -0.1},
        "greater_than_equal",
        ["body", "fle_mm"],
    ),
    "zero threshold": (
        {"fiducials_ct": _P, "fre_threshold_mm": 0},
        "greater_than",
        ["body", "fre_threshold_mm"],
    ),
    "array body": ([_P], "model_attributes_type", ["body"]),
}


@pytest.mark.parametrize(("doc", "type_", "loc"), BAD_BODIES.values(), ids=BAD_BODIES.keys())
def test_invalid_bodies_are_422_with_the_location(
    client: TestClient, auth, doc, type_: str, loc: list
) -> None:
    r = client.post(URL, json=doc, headers=auth)
    assert r.status_code == 422, r.text
    items = r.json()["detail"]
    assert isinstance(items, list)
    assert any(i["type"] == type_ and i["loc"] == loc for i in items), items
    assert all(set(i) <= {"loc", "msg", "type", "ctx"} and i["msg"] for i in items)


def test_malformed_json_and_empty_body_are_422(client: TestClient, auth) -> None:
    r = post_raw(client, auth, '{"fiducials_ct": [[0, 0, 0],')
    assert r.status_code == 422 and r.json()["detail"][0]["type"] == "json_invalid"
    r = post_raw(client, auth, "")
    assert r.status_code == 422 and r.json()["detail"][0]["type"] == "missing"
    r = client.post(
        URL, content=b"\x06U\xff\xfe", headers={**auth, "Content-Type": "application/json"}
    )
    assert r.status_code == 400
    assert r.json()["detail"]["code"] == "bad_request"


# --- refused bodies: the domain's verdict ({code, message, details}) -----------------------


def _domain_error(client: TestClient, auth, doc) -> dict:
    r = client.post(URL, json=doc, headers=auth)
    assert r.status_code == 422, r.text
    detail = r.json()["detail"]
    assert set(detail) == {"code", "message", "details"}, detail
    return detail


def test_collinear_and_coincident_fiducials(client: TestClient, auth) -> None:
    line = [[0.01 * k, 0.02 * k, 0.0] for k in range(4)]
    assert _domain_error(client, auth, {"fiducials_ct": line})["code"] == "degenerate_fiducials"
    same = [[0.1, 0.1, 0.1]] * 4
    assert _domain_error(client, auth, {"fiducials_ct": same})["code"] == "degenerate_fiducials"
    three = {"fiducials_ct": _P[:3]}  # the default marker has 4 balls
    assert _domain_error(client, auth, three)["code"] == "degenerate_fiducials"


def test_fre_above_threshold_carries_the_numbers(client: TestClient, auth) -> None:
    rng = np.random.default_rng(7)
    noisy = balls_ct_m() + rng.normal(scale=0.0006, size=(4, 3))
    detail = _domain_error(client, auth, {"fiducials_ct": noisy.tolist(), "fre_threshold_mm": 0.05})
    assert detail["code"] == "fre_above_threshold"
    d = detail["details"]
    assert d["fre_mm"] > d["threshold_mm"] == 0.05
    assert len(d["residuals_mm"]) == 4
    assert math.isclose(d["fre_mm"], math.sqrt(np.mean(np.square(d["residuals_mm"]))), rel_tol=1e-9)


def test_balls_of_another_marker_do_not_match(client: TestClient, auth) -> None:
    other = (MARKER_BALLS_M * np.array([1.6, 0.7, 1.0])).tolist()
    assert _domain_error(client, auth, {"fiducials_ct": other})["code"] in {
        "fiducial_match_failed",
        "fre_above_threshold",
    }


def test_joints_outside_the_robot_limits(client: TestClient, auth, robot) -> None:
    q = np.array(robot.q_home[:6], dtype=float)
    q[2] = float(robot.upper[2]) + 0.5
    if abs(q[2]) > 10.0:  # pragma: no cover - the schema bound would catch it first
        pytest.skip("limit beyond the schema bound")
    detail = _domain_error(client, auth, body(joint_positions_rad=q.tolist()))
    assert detail["code"] == "invalid_input"
    assert detail["details"]["joint"] == robot.joint_names[2]


# --- body size ------------------------------------------------------------------------------


def test_body_over_the_limit_is_413(client: TestClient, auth, settings) -> None:
    big = json.dumps({"fiducials_ct": _P, "pad": "x" * settings.max_body_bytes})
    r = post_raw(client, auth, big)
    assert r.status_code == 413
    assert r.json()["detail"]["code"] == "body_too_large"
    assert r.json()["detail"]["details"]["limit_bytes"] == settings.max_body_bytes


def test_streamed_body_over_the_limit_is_413(client: TestClient, auth, settings) -> None:
    chunk = b" " * 65536

    def stream():
        yield b'{"fiducials_ct": '
        for _ in range(settings.max_body_bytes // len(chunk) + 2):
            yield chunk

    r = client.post(URL, content=stream(), headers={**auth, "Content-Type": "application/json"})
    assert r.status_code == 413, r.text
    assert r.json()["detail"]["code"] == "body_too_large"


def test_streamed_body_under_the_limit_goes_through(client: TestClient, auth) -> None:
    text = json.dumps(body()).encode()

    def stream():
        for i in range(0, len(text), 16):
            yield text[i : i + 16]

    r = client.post(URL, content=stream(), headers={**auth, "Content-Type": "application/json"})
    assert r.status_code == 201, r.text


# --- fuzz: nothing reaches the 500 handler --------------------------------------------------

_json = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(10**6), 10**6)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=5),
    lambda inner: (
        st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=8), inner, max_size=4)
    ),
    max_leaves=20,
)
_keys = st.sampled_from(
    ["fiducials_ct", "fiducials_marker", "units", "joint_positions_rad", "targets_ct", "fle_mm",
     "fre_threshold_mm"]
)  # fmt: skip


@settings(suppress_health_check=[HealthCheck.function_scoped_fixture], max_examples=60)
@given(mutations=st.dictionaries(_keys, _json, max_size=3), drop=st.booleans())
def test_fuzzed_bodies_never_500(client: TestClient, auth, app, mutations, drop) -> None:
    doc = body()
    if drop:
        doc.pop("fiducials_ct")
    doc.update(mutations)
    text = json.dumps(doc, allow_nan=True)
    r = post_raw(client, auth, text)
    assert r.status_code in (201, 422), r.text
    assert app.state.internal_errors == 0
