"""Property tests (Hypothesis, derandomized) of bad registration and planning input via the API:
each bad input gets a 422 whose body says what is wrong -- a validation item whose ``loc`` is
the offending field, or a domain error ``{code, message, details}`` whose message names the
field or the violated property (coincident, collinear, units, ...). Never a 2xx, never a 500.

The ``POST /plans`` tests run when the route exists (they are skipped, not passed, otherwise).
"""

from __future__ import annotations

import copy
import math
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from reliability_support import (
    AUTH,
    MARKER,
    POINT_FIELDS,
    TOKEN,
    headless_settings,
    marker_in_ct_mm,
    rigid_poses,
    robot_request,
)

from server.main import create_app
from server.store import Store

API_PROPS = settings(
    derandomize=True,
    deadline=None,
    database=None,
    max_examples=25,
    suppress_health_check=[
        HealthCheck.too_slow,
        HealthCheck.function_scoped_fixture,
        HealthCheck.filter_too_much,
    ],
)


@pytest.fixture(scope="module")
def api_client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    data_dir = tmp_path_factory.mktemp("badinput") / "data"
    store = Store.open(data_dir)
    app = create_app(headless_settings(data_dir=data_dir, token=TOKEN), store=store)
    try:
        with TestClient(app, raise_server_exceptions=False) as client:
            yield client
    finally:
        store.close()


@pytest.fixture
def client(api_client: TestClient) -> Iterator[TestClient]:
    before = api_client.app.state.internal_errors
    yield api_client
    assert api_client.app.state.internal_errors == before, "a request reached the 500 handler"


def _has_route(client: TestClient, path: str) -> bool:
    return path in client.app.openapi()["paths"]


def _post(client: TestClient, path: str, body: Any) -> Any:
    r = client.post(path, json=body, headers=AUTH)
    assert r.status_code == 422, (path, r.status_code, r.text[:400])
    return r.json()["detail"]


def _validation_locs(detail: Any) -> list[list[Any]]:
    assert isinstance(detail, list), detail
    return [item["loc"] for item in detail]


def _loc_names(detail: Any, *names: Any) -> bool:
    """Some validation item's loc contains ``names`` in order (e.g. "fiducials_ct", 2)."""
    for loc in _validation_locs(detail):
        it = iter(loc)
        if all(any(n == x for x in it) for n in names):
            return True
    return False


def _names_in_msg(detail: Any, name: str) -> bool:
    """Some validation item's message names ``name`` (model-level checks have loc ["body"])."""
    return any(name in item["msg"] for item in detail)


def _domain(detail: Any, code: str) -> dict[str, Any]:
    assert isinstance(detail, dict), detail
    assert detail["code"] == code, detail
    return detail


# --- registrations --------------------------------------------------------------------------

REG = "/api/v1/registrations"


def test_control_a_good_registration_is_accepted(client: TestClient) -> None:
    balls = (MARKER * 1000.0 + 100.0).tolist()
    r = client.post(REG, json={"fiducials_ct": balls, "units": "mm"}, headers=AUTH)
    assert r.status_code == 201, r.text
    assert r.json()["fre_mm"] < 1e-6


@API_PROPS
@given(balls=marker_in_ct_mm(), data=st.data())
def test_registration_duplicate_balls_get_422(client: TestClient, balls, data) -> None:
    i, j = data.draw(st.permutations(range(4)), label="pair")[:2]
    pts = balls.copy()
    pts[j] = pts[i] + data.draw(st.floats(0.0, 0.1), label="offset_mm")
    detail = _post(client, REG, {"fiducials_ct": pts.tolist(), "units": "mm"})
    err = _domain(detail, "degenerate_fiducials")
    assert "fiducials_ct" in err["message"] and "coincide" in err["message"]
    assert sorted(err["details"]["pair"]) == sorted([i, j])


@API_PROPS
@given(n=st.integers(3, 8), pose=rigid_poses(), spacing=st.floats(2.0, 20.0))
def test_registration_collinear_balls_get_422(client: TestClient, n, pose, spacing) -> None:
    rot, shift = pose
    line = np.stack([np.arange(n) * spacing, np.zeros(n), np.zeros(n)], axis=1)
    pts = (line @ rot.T + shift * 1000.0).tolist()
    detail = _post(client, REG, {"fiducials_ct": pts, "fiducials_marker": pts, "units": "mm"})
    err = _domain(detail, "degenerate_fiducials")
    assert "collinear" in err["message"]


@API_PROPS
@given(
    data=st.data(),
    case=st.sampled_from(["short_point", "long_point", "too_few", "too_many", "flat", "strings"]),
)
def test_registration_wrong_shapes_get_422_naming_the_field(client, data, case) -> None:
    balls = (MARKER * 1000.0).tolist()
    field = data.draw(st.sampled_from(["fiducials_ct", "fiducials_marker", "targets_ct"]))
    bad: Any
    if case == "short_point":
        bad = [*balls[:3], balls[3][:2]]
    elif case == "long_point":
        bad = [*balls[:3], [*balls[3], 1.0]]
    elif case == "too_few":
        bad = balls[:2] if field != "targets_ct" else []
    elif case == "too_many":
        bad = balls * 17  # 68 > 64
    elif case == "flat":
        bad = [x for b in balls for x in b]
    else:
        bad = [[str(x) for x in b] for b in balls]
    body = {"fiducials_ct": balls, "units": "mm", field: bad}
    detail = _post(client, REG, body)
    assert _loc_names(detail, "body", field), detail


@API_PROPS
@given(units=st.one_of(st.text(max_size=5), st.integers(), st.none(), st.just("cm")))
def test_registration_unknown_units_get_422(client: TestClient, units) -> None:
    if units in ("m", "mm"):
        return
    detail = _post(client, REG, {"fiducials_ct": (MARKER * 1000).tolist(), "units": units})
    assert _loc_names(detail, "body", "units"), detail


@API_PROPS
@given(balls=marker_in_ct_mm(), units=st.sampled_from(["m", "mm"]))
def test_registration_wrong_units_get_422_suspecting_them(client, balls, units) -> None:
    """mm data declared as m is refused by the coordinate bound or by the matching; m data
    declared as mm by the matching ("wrong units?")."""
    pts = balls if units == "m" else balls * 1e-3
    detail = _post(client, REG, {"fiducials_ct": pts.tolist(), "units": units})
    if isinstance(detail, list):
        assert _loc_names(detail, "body"), detail
    else:
        assert detail["code"] in ("fiducial_match_failed", "degenerate_fiducials"), detail
        assert "units" in detail["message"] or "coincide" in detail["message"]


@API_PROPS
@given(exponent=st.integers(4, 307), sign=st.sampled_from([1.0, -1.0]), data=st.data())
def test_registration_huge_coordinates_get_422_naming_the_point(client, exponent, sign, data):
    i = data.draw(st.integers(0, 3), label="ball")
    pts = (MARKER * 1.0).tolist()
    pts[i][data.draw(st.integers(0, 2), label="axis")] = sign * 1.5 * 10.0**exponent
    detail = _post(client, REG, {"fiducials_ct": pts, "units": "m"})
    assert _loc_names(detail, "body", "fiducials_ct", i) or _names_in_msg(
        detail, f"fiducials_ct[{i}]"
    ), detail


@API_PROPS
@given(exponent=st.integers(-320, -4))
def test_registration_tiny_configuration_gets_422(client: TestClient, exponent) -> None:
    """A marker shrunk by 1e-4 .. 1e-320: it does not match marker M (sizes are compared in
    metres), or its distances underflow to 0 and the balls coincide."""
    pts = (MARKER * 10.0**exponent).tolist()
    detail = _post(client, REG, {"fiducials_ct": pts, "units": "m"})
    assert isinstance(detail, dict), detail
    if detail["code"] == "degenerate_fiducials":
        assert "fiducials_ct" in detail["message"] and "coincide" in detail["message"]
    else:
        assert detail["code"] == "fiducial_match_failed", detail
        assert "do not match the marker model" in detail["message"]


@API_PROPS
@given(
    field=st.sampled_from(["fle_mm", "fre_threshold_mm"]),
    value=st.one_of(
        st.floats(allow_nan=False).filter(lambda v: not 0.0 <= v <= 10.0), st.booleans(), st.text()
    ),
)
def test_registration_bad_scalar_options_get_422(client: TestClient, field, value) -> None:
    if isinstance(value, float) and not math.isfinite(value):
        return  # JSON cannot carry it; the NaN/Infinity literals are fuzzed elsewhere
    body = {"fiducials_ct": (MARKER * 1000).tolist(), "units": "mm", field: value}
    r = client.post(REG, json=body, headers=AUTH)
    if field == "fre_threshold_mm" and isinstance(value, float) and 0.0 < value <= 100.0:
        assert r.status_code == 201, r.text  # 10 < threshold <= 100 is allowed
        return
    assert r.status_code == 422, r.text
    assert _loc_names(r.json()["detail"], "body", field), r.text


# --- plans ----------------------------------------------------------------------------------

PLANS = "/api/v1/plans"


@pytest.fixture
def plans(client: TestClient) -> TestClient:
    if not _has_route(client, PLANS):
        pytest.skip("POST /api/v1/plans is not mounted yet")
    return client


def test_control_a_good_plan_request_is_accepted(plans: TestClient) -> None:
    r = plans.post(PLANS, json=robot_request(), headers=AUTH)
    assert r.status_code == 201, r.text


@API_PROPS
@given(where=st.sampled_from(POINT_FIELDS), axis=st.integers(0, 2), exponent=st.integers(4, 307))
def test_plan_huge_coordinate_gets_422_naming_the_scans(plans, where, axis, exponent) -> None:
    doc = robot_request()
    phase, key = where
    doc["scans"][phase][key][axis] = 1.5 * 10.0**exponent
    detail = _post(plans, PLANS, doc)
    assert _loc_names(detail, "body", "scans", phase, key) or _names_in_msg(
        detail, f"scans.{phase}.{key} "
    ), detail


@API_PROPS
@given(where=st.sampled_from(POINT_FIELDS), size=st.sampled_from([0, 1, 2, 4, 7]))
def test_plan_wrong_point_shape_gets_422_naming_it(plans, where, size) -> None:
    doc = robot_request()
    phase, key = where
    doc["scans"][phase][key] = [0.1] * size
    detail = _post(plans, PLANS, doc)
    assert _loc_names(detail, "body", "scans", phase, key), detail


@API_PROPS
@given(where=st.sampled_from(["expiration", "inhalation"]), offset_mm=st.floats(0.0, 0.05))
def test_plan_focus_on_the_skin_point_gets_422(plans, where, offset_mm) -> None:
    doc = robot_request()
    skin = doc["scans"][where]["skin_marker"]
    doc["scans"][where]["focus"] = [skin[0] + offset_mm * 1e-3, skin[1], skin[2]]
    detail = _post(plans, PLANS, doc)
    assert isinstance(detail, dict), detail
    assert "focus" in detail["message"] and "skin" in detail["message"], detail


@API_PROPS
@given(units=st.one_of(st.text(max_size=4), st.just("cm"), st.integers()))
def test_plan_unknown_units_get_422(plans, units) -> None:
    if units in ("m", "mm"):
        return
    detail = _post(plans, PLANS, robot_request(units=units))
    assert _loc_names(detail, "body", "units"), detail


@API_PROPS
@given(cycles=st.one_of(st.integers(-10, 1), st.integers(3, 99).filter(lambda c: c % 2)))
def test_plan_bad_cycles_get_422_naming_cycles(plans, cycles) -> None:
    detail = _post(plans, PLANS, robot_request(cycles=cycles))
    text = str(detail)
    assert "cycles" in text, detail


@API_PROPS
@given(
    field=st.sampled_from(["cycles", "control_rate_hz"]),
    exponent=st.integers(6, 15),
)
def test_plan_oversized_gets_422_naming_the_size(plans, field, exponent) -> None:
    """A plan of too many samples is refused before it is built (no MemoryError, no hang)."""
    value: Any = 2 * 10**exponent if field == "cycles" else float(10**exponent)
    detail = _post(plans, PLANS, {"scenario": "paper", field: value})
    assert "samples" in str(detail) or _loc_names(detail, "body", field), detail


@API_PROPS
@given(balls=marker_in_ct_mm(), data=st.data())
def test_plan_inline_degenerate_registration_gets_422(plans, balls, data) -> None:
    i, j = data.draw(st.permutations(range(4)), label="pair")[:2]
    pts = balls.copy()
    pts[j] = pts[i]
    doc = copy.deepcopy(robot_request())
    del doc["frame"]
    doc["registration"] = {"fiducials_ct": pts.tolist(), "units": "mm"}
    detail = _post(plans, PLANS, doc)
    err = _domain(detail, "degenerate_fiducials")
    assert "coincide" in err["message"]
