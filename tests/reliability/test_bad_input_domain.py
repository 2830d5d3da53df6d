"""Property tests (Hypothesis, derandomized) of bad registration and planning input at the
domain level: ``ppsr_core.registration.register`` and ``ppsr_core.planning`` request parsing
(``spec_from_request``), ``PlanSpec`` and ``build_plan``.

Every bad input -- NaN or infinity anywhere, huge and tiny magnitudes, duplicate and collinear
points, wrong shapes and types, unknown or wrong units -- must end in a typed
:class:`~ppsr_core.errors.PPSRError` whose message names the offending field (or says which
property is violated), never another exception, never a result with NaN in it.
"""

from __future__ import annotations

import math
import warnings
from typing import Any

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from reliability_support import MARKER, POINT_FIELDS, marker_in_ct_mm, rigid_poses, robot_request

from ppsr_core.errors import (
    DegenerateFiducialsError,
    FiducialMatchError,
    InvalidInputError,
    PlanningError,
    PPSRError,
)
from ppsr_core.planning import PlanSpec, build_plan, spec_from_request
from ppsr_core.registration import Registration, register

PROPS = settings(
    derandomize=True,
    deadline=None,
    database=None,
    max_examples=60,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much],
)
NON_FINITE = st.sampled_from([math.nan, math.inf, -math.inf])


def _typed(fn, *args, **kwargs) -> PPSRError | Any:
    """Call ``fn``; return the PPSRError it raises (any other exception fails the test) or its
    result. RuntimeWarnings (overflow, invalid value: NaN being computed) fail the test too."""
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        try:
            return fn(*args, **kwargs)
        except PPSRError as exc:
            return exc


def _assert_finite_registration(reg: Registration) -> None:
    for arr in (reg.T_marker_ct, reg.residuals_mm, reg.model_points):
        assert np.all(np.isfinite(arr))
    assert math.isfinite(reg.fre_mm)


# --- registration ---------------------------------------------------------------------------


def test_the_strategy_itself_registers() -> None:
    """Control: the generator of good CT balls is good (else the refusals prove nothing)."""

    @PROPS
    @given(balls=marker_in_ct_mm())
    def check(balls):
        reg = register(balls, units="mm")
        assert reg.fre_mm < 1e-6

    check()


@PROPS
@given(balls=marker_in_ct_mm(), data=st.data(), bad=NON_FINITE, field=st.sampled_from(["ct", "m"]))
def test_non_finite_coordinate_anywhere_is_refused(balls, data, bad, field) -> None:
    i = data.draw(st.integers(0, 3), label="ball")
    j = data.draw(st.integers(0, 2), label="axis")
    pts = balls.copy() if field == "ct" else MARKER.copy() * 1000.0
    pts[i, j] = bad
    if field == "ct":
        err = _typed(register, pts.tolist(), units="mm")
        name = "fiducials_ct"
    else:
        err = _typed(register, balls.tolist(), pts.tolist(), units="mm")
        name = "fiducials_marker"
    assert isinstance(err, InvalidInputError), err
    assert name in err.message and "non-finite" in err.message
    assert [i, j] in err.details["indices"]


def _bad_shapes() -> st.SearchStrategy[Any]:
    num = st.floats(-1.0, 1.0)
    return st.one_of(
        st.lists(st.lists(num, min_size=0, max_size=6).filter(lambda r: len(r) != 3), min_size=1),
        # flat; 3 numbers are a valid point (and 12 are 4 valid balls' worth only as (4, 3))
        st.lists(num, min_size=0, max_size=12).filter(lambda r: len(r) != 3),
        st.lists(st.lists(st.lists(num, min_size=3, max_size=3), min_size=1, max_size=3)),
        st.just([[0.0, 0.0, 0.0], [1.0, 0.0]]),  # ragged
        st.just([]),
        num,
        st.text(max_size=5),
        st.none(),
        st.just([[True, False, True]] * 4),
        st.just([["1", "2", "3"]] * 4),
        st.just([[{"x": 1}, 2, 3]] * 4),
    )


@PROPS
@given(bad=_bad_shapes())
def test_wrong_shape_or_type_is_refused(bad) -> None:
    err = _typed(register, bad)
    assert isinstance(err, InvalidInputError), (bad, err)
    assert "fiducials_ct" in err.message
    assert any(w in err.message for w in ("shape", "numbers", "rectangular", "at least 3"))


@PROPS
@given(units=st.one_of(st.text(max_size=6), st.integers(), st.none(), st.just("MM"), st.just("cm")))
def test_unknown_units_are_refused(units) -> None:
    if units in ("m", "mm"):
        return
    err = _typed(register, (MARKER * 1000).tolist(), units=units)
    assert isinstance(err, InvalidInputError), err
    assert "unit" in err.message and repr(units) in err.message


@PROPS
@given(balls=marker_in_ct_mm(), wrong=st.sampled_from([("m", 1.0), ("mm", 1e-3)]))
def test_wrong_units_are_refused_and_the_message_suspects_them(balls, wrong) -> None:
    """Millimetre data declared as metres (and metres as millimetres) cannot match marker M."""
    units, factor = wrong
    err = _typed(register, (balls * factor).tolist(), units=units)
    assert isinstance(err, FiducialMatchError | DegenerateFiducialsError), err
    assert "units" in err.message or "coincide" in err.message


@PROPS
@given(balls=marker_in_ct_mm(), data=st.data())
def test_duplicate_balls_are_refused(balls, data) -> None:
    i, j = data.draw(st.permutations(range(4)), label="pair")[:2]
    pts = balls.copy()
    offset = data.draw(st.floats(0.0, 0.1), label="offset_mm")  # < 1 % of the ~70 mm extent
    pts[j] = pts[i] + offset
    err = _typed(register, pts.tolist(), units="mm")
    assert isinstance(err, DegenerateFiducialsError), err
    assert "fiducials_ct" in err.message and "coincide" in err.message
    assert sorted(err.details["pair"]) == sorted([i, j])


@PROPS
@given(
    n=st.integers(3, 8),
    pose=rigid_poses(),
    data=st.data(),
)
def test_collinear_balls_are_refused(n, pose, data) -> None:
    rot, shift = pose
    s = np.asarray(data.draw(st.lists(st.floats(-50, 50), min_size=n, max_size=n, unique=True)))
    s = np.sort(s)
    if np.min(np.diff(s)) < 2.0:  # keep them apart: collinear, not coincident
        s = np.arange(n) * 10.0
    noise = data.draw(st.floats(0.0, 1e-3), label="off_line_mm")
    line = np.stack([s, noise * np.cos(s), noise * np.sin(s)], axis=1)
    pts = line @ rot.T + shift * 1000.0
    err = _typed(register, pts.tolist(), pts.tolist(), units="mm")
    assert isinstance(err, DegenerateFiducialsError), err
    assert "collinear" in err.message


@PROPS
@given(balls=marker_in_ct_mm(), exponent=st.integers(-320, 307))
def test_any_magnitude_gives_a_typed_error_or_a_finite_result(balls, exponent) -> None:
    """Huge (up to 1e307 m), tiny and subnormal coordinates: never an untyped error or NaN."""
    pts = balls * 1e-3 * 10.0**exponent
    out = _typed(register, pts.tolist(), units="m")
    if isinstance(out, Registration):
        _assert_finite_registration(out)
    else:
        assert isinstance(out, PPSRError), out
        assert "nan" not in out.message.lower()


def test_huge_coordinates_are_refused_as_out_of_range() -> None:
    balls = MARKER * 1.0
    for exponent in (160, 200, 250, 307):
        pts = balls.copy()
        pts[0] = pts[0] + [10.0**exponent, 0.0, 0.0]
        err = _typed(register, pts.tolist(), units="m")
        assert isinstance(err, InvalidInputError), (exponent, err)
        assert "fiducials_ct" in err.message and "inf" not in err.message, err.message


# --- planning -------------------------------------------------------------------------------


def test_the_robot_request_itself_plans() -> None:
    """Control: the valid request builds a finite plan."""
    plan = build_plan(spec_from_request(robot_request()))
    assert np.all(np.isfinite(plan.q_d)) and np.all(np.isfinite(plan.tip_d))


@PROPS
@given(where=st.sampled_from(POINT_FIELDS), axis=st.integers(0, 2), bad=NON_FINITE)
def test_plan_request_non_finite_point_is_refused(where, axis, bad) -> None:
    doc = robot_request()
    phase, key = where
    doc["scans"][phase][key][axis] = bad
    err = _typed(spec_from_request, doc)
    assert isinstance(err, InvalidInputError), err
    assert f"scans.{phase}.{key}" in err.message and "finite" in err.message


@PROPS
@given(where=st.sampled_from(POINT_FIELDS), bad=_bad_shapes())
def test_plan_request_wrong_point_shape_is_refused(where, bad) -> None:
    doc = robot_request()
    phase, key = where
    doc["scans"][phase][key] = bad
    err = _typed(spec_from_request, doc)
    assert isinstance(err, InvalidInputError), err
    assert f"scans.{phase}.{key}" in err.message


NUMERIC_FIELDS = ["standoff_m", "control_rate_hz", "trigger_delay_s", "insertion_cycles"]


@PROPS
@given(
    field=st.sampled_from([*NUMERIC_FIELDS, "cycles"]),
    bad=st.one_of(NON_FINITE, st.booleans(), st.text(max_size=3), st.none(), st.just([1.0])),
)
def test_plan_request_non_numeric_or_non_finite_field_is_refused(field, bad) -> None:
    err = _typed(spec_from_request, robot_request(**{field: bad}))
    assert isinstance(err, InvalidInputError), err
    assert field in err.message


@PROPS
@given(
    field=st.sampled_from([*NUMERIC_FIELDS, "breathing.period_s", "breathing.phase_rad"]),
    magnitude=st.integers(-320, 307),
    sign=st.sampled_from([1.0, -1.0]),
)
def test_plan_request_any_magnitude_gives_a_typed_error_or_a_spec(field, magnitude, sign):
    value = sign * 10.0**magnitude
    doc = robot_request()
    if field.startswith("breathing."):
        doc["breathing"] = {field.split(".")[1]: value}
    else:
        doc[field] = value
    out = _typed(spec_from_request, doc)
    if isinstance(out, PPSRError):
        assert isinstance(out, InvalidInputError), out
        assert field.split(".")[-1] in out.message or "insertion" in out.message, out.message
    else:
        assert isinstance(out, PlanSpec)


@PROPS
@given(where=st.sampled_from(["expiration", "inhalation"]), offset_mm=st.floats(0.0, 0.05))
def test_focus_on_the_skin_point_is_refused(where, offset_mm) -> None:
    """Duplicate points: the focus at the skin marker leaves no needle axis."""
    doc = robot_request()
    skin = doc["scans"][where]["skin_marker"]
    doc["scans"][where]["focus"] = [skin[0] + offset_mm * 1e-3, skin[1], skin[2]]
    err = _typed(lambda: build_plan(spec_from_request(doc)))
    assert isinstance(err, PlanningError), err
    assert "focus" in err.message and "skin" in err.message


@PROPS
@given(units=st.one_of(st.text(max_size=4), st.just("cm"), st.just("M"), st.integers()))
def test_plan_request_unknown_units_are_refused(units) -> None:
    if units in ("m", "mm"):
        return
    err = _typed(spec_from_request, robot_request(units=units))
    assert isinstance(err, InvalidInputError), err
    assert "units" in err.message


@settings(PROPS, max_examples=10)
@given(factor=st.sampled_from([1000.0, 1e-3]))
def test_plan_request_wrong_units_give_a_typed_refusal(factor) -> None:
    """Metres given as mm (or mm declared as m): the geometry is absurd, the refusal typed."""
    doc = robot_request(units="mm" if factor == 1.0e-3 else "m")
    if factor == 1000.0:
        for phase, key in POINT_FIELDS:
            doc["scans"][phase][key] = [v * 1000.0 for v in doc["scans"][phase][key]]
    err = _typed(lambda: build_plan(spec_from_request(doc)))
    assert isinstance(err, PlanningError), err


@settings(PROPS, max_examples=12)
@given(
    where=st.sampled_from(POINT_FIELDS),
    delta=st.lists(st.floats(-0.4, 0.4), min_size=3, max_size=3),
)
def test_perturbed_geometry_plans_finitely_or_refuses_typed(where, delta) -> None:
    """Random geometry near the paper's: a finite plan, or a typed refusal (unreachable, depth
    beyond the stroke, no needle axis), never NaN and never an untyped error."""
    doc = robot_request()
    phase, key = where
    doc["scans"][phase][key] = [a + b for a, b in zip(doc["scans"][phase][key], delta, strict=True)]
    out = _typed(lambda: build_plan(spec_from_request(doc)))
    if isinstance(out, PPSRError):
        assert out.message
    else:
        for arr in (out.q_d, out.qd_d, out.qdd_d, out.tip_d, out.depth_d):
            assert np.all(np.isfinite(arr))


def test_oversized_plan_is_refused_with_a_typed_error() -> None:
    err = _typed(lambda: build_plan(PlanSpec.scenario("paper", cycles=10**12)))
    assert isinstance(err, InvalidInputError), err
    assert "cycles" in err.message or "samples" in err.message


def test_huge_coordinates_are_refused_without_overflow() -> None:
    doc = robot_request()
    doc["scans"]["expiration"]["focus"] = [1e300, 0.0, 0.0]
    err = _typed(lambda: build_plan(spec_from_request(doc)))
    assert isinstance(err, PPSRError), err
    assert "scans.expiration.focus" in err.message or err.details.get("reason") == "distance"
