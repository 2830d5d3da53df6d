"""CT-marker registration: transform recovery, ball matching, TRE prediction, refusals."""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest
from hypothesis import assume, given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from ppsr_core.errors import (
    DegenerateFiducialsError,
    FiducialMatchError,
    FiducialRangeError,
    FREThresholdError,
    InvalidInputError,
)
from ppsr_core.marker import MARKER_BALLS_M
from ppsr_core.registration import (
    MAX_COORDINATE_M,
    MAX_MATCH_POINTS,
    Registration,
    match_fiducials,
    predict_tre_mm,
    register,
    rigid_transform,
)

seeds = st.integers(min_value=0, max_value=2**32 - 1)
translations_m = st.lists(
    st.floats(min_value=-0.5, max_value=0.5, allow_nan=False), min_size=3, max_size=3
)


def make_T(rotation: np.ndarray, translation) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = rotation
    T[:3, 3] = translation
    return T


def apply(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ T[:3, :3].T + T[:3, 3]


def naive_svd_rotation(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Arun's SVD solution WITHOUT the reflection correction (what must not be returned)."""
    cov = (src - src.mean(0)).T @ (dst - dst.mean(0))
    u, _, vt = np.linalg.svd(cov)
    return vt.T @ u.T


def random_config(rng: np.random.Generator, n: int, size_m: float = 0.1) -> np.ndarray:
    return rng.uniform(-size_m / 2, size_m / 2, size=(n, 3))


# --- rigid_transform --------------------------------------------------------------------------


@given(seed=seeds, n=st.integers(min_value=3, max_value=10), translation=translations_m)
def test_rigid_transform_recovers_known_transform(seed, n, translation):
    rng = np.random.default_rng(seed)
    src = random_config(rng, n)
    spreads = np.linalg.svd(src - src.mean(0), compute_uv=False)
    assume(spreads[1] > 0.05 * spreads[0])  # well away from collinear
    rot = Rotation.random(random_state=seed)
    T_true = make_T(rot.as_matrix(), translation)
    dst = apply(T_true, src)

    T = rigid_transform(src, dst)

    np.testing.assert_allclose(T, T_true, atol=1e-9)
    assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(T[3], [0, 0, 0, 1])


@given(seed=seeds, noise_m=st.floats(min_value=1e-5, max_value=2e-3))
def test_rigid_transform_agrees_with_scipy_kabsch_under_noise(seed, noise_m):
    rng = np.random.default_rng(seed)
    src = random_config(rng, 6)
    spreads = np.linalg.svd(src - src.mean(0), compute_uv=False)
    assume(spreads[1] > 0.05 * spreads[0])
    T_true = make_T(Rotation.random(random_state=rng).as_matrix(), rng.normal(size=3))
    dst = apply(T_true, src) + rng.normal(scale=noise_m, size=src.shape)

    T = rigid_transform(src, dst)
    # Independent oracle: scipy's Kabsch on the centred point sets (dst_c ~ R src_c).
    rot_ref, _ = Rotation.align_vectors(dst - dst.mean(0), src - src.mean(0))

    np.testing.assert_allclose(T[:3, :3], rot_ref.as_matrix(), atol=1e-8)
    np.testing.assert_allclose(T[:3, 3], dst.mean(0) - T[:3, :3] @ src.mean(0), atol=1e-12)
    assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0, abs=1e-12)


def _planar_case_where_naive_svd_reflects():
    """Coplanar fiducials + noise: search the first seed whose naive SVD is a reflection."""
    src = np.array([[0.0, 0.0, 0.0], [0.06, 0.0, 0.0], [0.0, 0.04, 0.0], [0.05, 0.05, 0.0]])
    for seed in range(200):
        rng = np.random.default_rng(seed)
        T_true = make_T(Rotation.random(random_state=rng).as_matrix(), [0.1, 0.2, -0.3])
        dst = apply(T_true, src) + rng.normal(scale=2e-4, size=src.shape)
        if np.linalg.det(naive_svd_rotation(src, dst)) < 0:
            return src, dst, T_true
    raise AssertionError("no reflecting case found in 200 seeds")  # pragma: no cover


def test_planar_noisy_points_never_give_a_reflection():
    src, dst, T_true = _planar_case_where_naive_svd_reflects()
    assert np.linalg.det(naive_svd_rotation(src, dst)) == pytest.approx(-1.0)

    T = rigid_transform(src, dst)

    assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0, abs=1e-12)
    # ... and it is the right rotation, not merely a proper one.
    angle_err = Rotation.from_matrix(T[:3, :3] @ T_true[:3, :3].T).magnitude()
    assert angle_err < np.deg2rad(1.0)
    rms = np.sqrt(np.mean(np.sum((apply(T, src) - dst) ** 2, axis=1)))
    assert rms < 5e-4


def test_mirrored_points_give_a_proper_rotation_with_a_large_residual():
    mirrored = MARKER_BALLS_M * np.array([1.0, 1.0, -1.0])
    assert np.linalg.det(naive_svd_rotation(MARKER_BALLS_M, mirrored)) == pytest.approx(-1.0)

    T = rigid_transform(MARKER_BALLS_M, mirrored)

    assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0, abs=1e-12)
    rms = np.sqrt(np.mean(np.sum((apply(T, MARKER_BALLS_M) - mirrored) ** 2, axis=1)))
    assert rms > 5e-3  # a mirror image cannot be fitted by a rotation


# --- register: property tests -----------------------------------------------------------------


@given(
    seed=seeds,
    translation=translations_m,
    perm=st.permutations(range(4)),
    units=st.sampled_from(["m", "mm"]),
)
def test_register_noise_free_recovers_transform_and_order(seed, translation, perm, units):
    T_ct_marker = make_T(Rotation.random(random_state=seed).as_matrix(), translation)
    balls_ct = apply(T_ct_marker, MARKER_BALLS_M)
    shuffled = balls_ct[list(perm)] * (1e3 if units == "mm" else 1.0)

    reg = register(shuffled, units=units)

    np.testing.assert_allclose(reg.T_marker_ct, np.linalg.inv(T_ct_marker), atol=1e-9)
    assert reg.fre_mm < 1e-6
    assert np.all(reg.residuals_mm < 1e-6)
    assert list(reg.matched_order) == np.argsort(perm).tolist()  # the inverse permutation
    assert np.linalg.det(reg.T_marker_ct[:3, :3]) == pytest.approx(1.0, abs=1e-12)


@given(
    seed=seeds,
    translation=translations_m,
    perm=st.permutations(range(4)),
    fle_mm=st.floats(min_value=0.01, max_value=0.4),
)
def test_register_with_noise_stays_within_predicted_error(seed, translation, perm, fle_mm):
    rng = np.random.default_rng(seed)
    T_ct_marker = make_T(Rotation.random(random_state=rng).as_matrix(), translation)
    noise_m = rng.normal(scale=fle_mm * 1e-3 / np.sqrt(3), size=(4, 3))
    balls_ct = apply(T_ct_marker, MARKER_BALLS_M) + noise_m

    reg = register(balls_ct[list(perm)], fre_threshold_mm=10.0, fle_mm=fle_mm)

    assert list(reg.matched_order) == np.argsort(perm).tolist()
    assert np.linalg.det(reg.T_marker_ct[:3, :3]) == pytest.approx(1.0, abs=1e-12)
    # A target 15 cm from the marker: the error of the mapped target stays within 5x the
    # predicted RMS TRE (a 3-D Gaussian error exceeds 5x its RMS with probability ~1e-9).
    target_marker = np.array([0.05, 0.1, 0.15])
    target_ct = apply(T_ct_marker, target_marker[None])[0]
    err_mm = np.linalg.norm(apply(reg.T_marker_ct, target_ct[None])[0] - target_marker) * 1e3
    assert err_mm < 5.0 * reg.tre_mm(target_ct)
    # FRE is the RMS of the residuals, which are of the order of the noise.
    assert reg.fre_mm == pytest.approx(np.sqrt(np.mean(reg.residuals_mm**2)))
    assert reg.fre_mm < 5.0 * fle_mm


@given(seed=seeds, n=st.integers(min_value=3, max_value=6), data=st.data())
def test_match_fiducials_returns_inverse_permutation(seed, n, data):
    rng = np.random.default_rng(seed)
    model = random_config(rng, n, size_m=0.12)
    # Oracle, independent of the implementation: every wrong assignment must be clearly worse.
    d = np.linalg.norm(model[:, None] - model[None], axis=2)
    identity = tuple(range(n))
    runner_up = min(
        max(abs(d[p[i], p[j]] - d[i, j]) for i in range(n) for j in range(i + 1, n))
        for p in itertools.permutations(range(n))
        if p != identity
    )
    assume(runner_up > 6e-3)
    perm = data.draw(st.permutations(range(n)))
    T = make_T(Rotation.random(random_state=rng).as_matrix(), rng.normal(size=3))
    points_ct = apply(T, model)[list(perm)] + rng.normal(scale=1e-4, size=(n, 3))

    order = match_fiducials(points_ct, model)

    assert order == np.argsort(perm).tolist()
    np.testing.assert_allclose(points_ct[order], apply(T, model), atol=1e-3)


# --- Fitzpatrick TRE ------------------------------------------------------------------------


def test_tre_closed_form_for_a_cross_configuration():
    a, h, fle = 0.05, 0.12, 0.3
    pts = np.array([[a, 0, 0], [-a, 0, 0], [0, a, 0], [0, -a, 0]])
    # f_x^2 = f_y^2 = a^2/2, f_z^2 = a^2; a target on the z axis has d_x = d_y = h, d_z = 0.
    expected = fle * np.sqrt((1 + (2 * h**2 / a**2 + 2 * h**2 / a**2) / 3) / 4)
    assert predict_tre_mm(pts, [0, 0, h], fle) == pytest.approx(expected, rel=1e-12)
    # At the centroid the TRE is FLE / sqrt(N).
    assert predict_tre_mm(pts, [0, 0, 0], fle) == pytest.approx(fle / 2, rel=1e-12)


@given(seed=seeds)
def test_tre_is_invariant_under_rigid_motion_and_vectorised(seed):
    rng = np.random.default_rng(seed)
    targets = rng.uniform(-0.2, 0.2, size=(5, 3))
    T = make_T(Rotation.random(random_state=rng).as_matrix(), rng.normal(size=3))
    tre = predict_tre_mm(MARKER_BALLS_M, targets, 0.25)
    moved = predict_tre_mm(apply(T, MARKER_BALLS_M), apply(T, targets), 0.25)
    singles = [predict_tre_mm(MARKER_BALLS_M, t, 0.25) for t in targets]

    assert tre.shape == (5,)
    np.testing.assert_allclose(moved, tre, rtol=1e-9)
    np.testing.assert_allclose(singles, tre, rtol=1e-12)
    assert all(isinstance(s, float) for s in singles)
    assert np.all(tre >= 0.25 / 2 - 1e-12)  # never below FLE / sqrt(N)
    np.testing.assert_allclose(predict_tre_mm(MARKER_BALLS_M, targets, 0.5), 2 * tre)


def simulate_rms_tre_mm(model, targets, fle_mm, trials, rng):
    """Monte-Carlo: perturb the 'CT' fiducials by isotropic FLE, register, measure TRE."""
    sq_err = np.zeros(len(targets))
    sq_fre = 0.0
    sigma_m = fle_mm * 1e-3 / np.sqrt(3.0)  # per-axis std of an RMS-3D error fle_mm
    for _ in range(trials):
        noisy = model + rng.normal(scale=sigma_m, size=model.shape)
        T = rigid_transform(noisy, model)  # ground truth is the identity
        sq_err += np.sum((apply(T, targets) - targets) ** 2, axis=1)
        sq_fre += np.mean(np.sum((apply(T, noisy) - model) ** 2, axis=1))
    return np.sqrt(sq_err / trials) * 1e3, np.sqrt(sq_fre / trials) * 1e3


@pytest.mark.parametrize(
    ("name", "model"),
    [
        ("marker M", MARKER_BALLS_M),
        ("6 random balls", random_config(np.random.default_rng(7), 6, size_m=0.08)),
    ],
)
def test_tre_prediction_matches_monte_carlo(name, model):
    fle_mm, trials = 0.25, 2000
    centroid = model.mean(0)
    _, _, axes = np.linalg.svd(model - centroid)
    targets = np.vstack(
        [
            centroid,
            centroid + 0.1 * axes[0],
            centroid + 0.1 * axes[2],
            centroid + np.array([0.05, 0.1, 0.15]),  # a lesion ~19 cm away
        ]
    )
    predicted = predict_tre_mm(model, targets, fle_mm)
    simulated, fre_rms = simulate_rms_tre_mm(
        model, targets, fle_mm, trials, np.random.default_rng(2024)
    )

    np.testing.assert_allclose(simulated, predicted, rtol=0.15, err_msg=name)
    # Fitzpatrick's companion result: <FRE^2> = (1 - 2/N) FLE^2.
    n = len(model)
    assert fre_rms == pytest.approx(fle_mm * np.sqrt(1 - 2 / n), rel=0.15)


# --- refusals -------------------------------------------------------------------------------

LINE = np.array([[0, 0, 0], [0.01, 0.01, 0.01], [0.03, 0.03, 0.03], [0.05, 0.05, 0.05]])
NEAR_LINE = LINE + np.array([[0, 0, 0], [1e-5, 0, 0], [0, -1e-5, 0], [0, 0, 2e-5]])
COINCIDENT = np.array([[0, 0, 0], [0.05, 0, 0], [0, 0.04, 0.01], [0.05, 1e-5, 0]])


@pytest.mark.parametrize("bad", [LINE, NEAR_LINE, COINCIDENT, MARKER_BALLS_M[:2]])
def test_degenerate_configurations_refused_everywhere(bad):
    with pytest.raises(DegenerateFiducialsError):
        register(bad, bad)
    with pytest.raises(DegenerateFiducialsError):
        rigid_transform(bad, bad)
    with pytest.raises(DegenerateFiducialsError):
        predict_tre_mm(bad, [0, 0, 0], 0.25)


def test_degenerate_ct_against_the_default_marker():
    with pytest.raises(DegenerateFiducialsError, match="coincide"):
        register(COINCIDENT)
    with pytest.raises(DegenerateFiducialsError, match="collinear"):
        register(NEAR_LINE)
    with pytest.raises(DegenerateFiducialsError, match="at least 3"):
        match_fiducials(MARKER_BALLS_M[:2], MARKER_BALLS_M[:2])


def test_counts_that_differ_refused():
    with pytest.raises(DegenerateFiducialsError, match="counts must match") as exc:
        register(MARKER_BALLS_M[:3])
    assert exc.value.details["counts"] == [3, 4]
    with pytest.raises(DegenerateFiducialsError):
        rigid_transform(MARKER_BALLS_M, MARKER_BALLS_M[:3])
    with pytest.raises(DegenerateFiducialsError):
        match_fiducials(MARKER_BALLS_M, MARKER_BALLS_M[:3])


@pytest.mark.parametrize(
    "bad",
    [
        np.where(np.arange(12).reshape(4, 3) == 5, np.nan, MARKER_BALLS_M),
        np.where(np.arange(12).reshape(4, 3) == 0, np.inf, MARKER_BALLS_M),
        MARKER_BALLS_M[:, :2],
        MARKER_BALLS_M.ravel(),
        [[0, 0, 0], [1, 2], [3, 4, 5], [6, 7, 8]],
        [[0, 0, "x"], [1, 2, 3], [3, 4, 5], [6, 7, 8]],
        [[True, 0, 0], [1, 2, 3], [3, 4, 5], [6, 7, 8]],
        np.array([["a", "b", "c"]] * 4),
        None,
    ],
    ids=["nan", "inf", "2d", "flat", "ragged", "string", "bool", "str-array", "none"],
)
def test_malformed_points_raise_invalid_input(bad):
    with pytest.raises(InvalidInputError) as exc:
        register(bad)
    assert not isinstance(exc.value, DegenerateFiducialsError)
    with pytest.raises(InvalidInputError):
        rigid_transform(bad, MARKER_BALLS_M)


@pytest.mark.parametrize("units", ["cm", "MM", "", None, 1e-3])
def test_unknown_unit_refused(units):
    with pytest.raises(InvalidInputError, match="unknown unit"):
        register(MARKER_BALLS_M, units=units)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"fre_threshold_mm": 0.0},
        {"fre_threshold_mm": -1.0},
        {"fre_threshold_mm": float("nan")},
        {"fre_threshold_mm": True},
        {"fle_mm": -0.1},
        {"fle_mm": float("inf")},
        {"match_tolerance_mm": 0.0},
    ],
)
def test_bad_numeric_options_refused(kwargs):
    with pytest.raises(InvalidInputError):
        register(MARKER_BALLS_M, **kwargs)


def test_fre_above_threshold_carries_the_data():
    moved = MARKER_BALLS_M.copy()
    moved[2] += [0.0015, 0.0, 0.0]  # one ball 1.5 mm off: still matchable, poor fit
    reg = register(moved, fre_threshold_mm=5.0)
    assert 0.3 < reg.fre_mm < 1.5

    with pytest.raises(FREThresholdError) as exc:
        register(moved, fre_threshold_mm=0.3)
    details = exc.value.details
    assert details["fre_mm"] == pytest.approx(reg.fre_mm)
    assert details["threshold_mm"] == 0.3
    np.testing.assert_allclose(details["residuals_mm"], reg.residuals_mm)
    assert int(np.argmax(details["residuals_mm"])) == 2  # the moved ball stands out
    json.dumps(exc.value.to_dict(), allow_nan=False)


def test_mirrored_marker_refused_by_fre():
    mirrored = MARKER_BALLS_M * np.array([1.0, -1.0, 1.0])  # e.g. a flipped DICOM axis
    with pytest.raises(FREThresholdError) as exc:
        register(mirrored)
    assert exc.value.details["fre_mm"] > 5.0
    assert exc.value.details["threshold_mm"] == 1.0


def test_wrong_marker_or_wrong_units_refused_by_matching():
    with pytest.raises(FiducialMatchError, match="do not match") as exc:
        register(MARKER_BALLS_M * 1.1)  # a different (larger) marker
    assert exc.value.details["best_mismatch_mm"] > 2.0
    with pytest.raises(FiducialMatchError):
        register(MARKER_BALLS_M * 1e3)  # millimetres given as metres
    with pytest.raises(FiducialMatchError):
        register(MARKER_BALLS_M * 1e-3, units="mm")  # metres given as millimetres


def test_symmetric_model_is_ambiguous():
    rectangle = np.array([[0, 0, 0], [0.05, 0, 0], [0.05, 0.03, 0], [0, 0.03, 0]])
    with pytest.raises(FiducialMatchError, match="ambiguous") as exc:
        register(rectangle[[2, 0, 3, 1]], rectangle)
    assert exc.value.details["runner_up_mismatch_mm"] < 1e-9


def test_too_many_points_for_matching():
    many = random_config(np.random.default_rng(0), MAX_MATCH_POINTS + 1)
    with pytest.raises(InvalidInputError, match="at most"):
        match_fiducials(many, many)
    np.testing.assert_allclose(rigid_transform(many, many), np.eye(4), atol=1e-12)


# --- the Registration object ----------------------------------------------------------------


def _example_registration() -> tuple[Registration, np.ndarray]:
    rng = np.random.default_rng(3)
    T_ct_marker = make_T(Rotation.random(random_state=rng).as_matrix(), [0.02, -0.15, 0.4])
    balls_ct = apply(T_ct_marker, MARKER_BALLS_M) + rng.normal(scale=1e-4, size=(4, 3))
    return register(balls_ct[[3, 1, 0, 2]] * 1e3, units="mm", fle_mm=0.3), T_ct_marker


def test_mm_and_m_inputs_give_the_same_metric_result():
    reg_mm, _ = _example_registration()
    reg_m = register(reg_mm.fiducials_ct, fle_mm=0.3)
    np.testing.assert_allclose(reg_m.T_marker_ct, reg_mm.T_marker_ct, atol=1e-12)
    assert reg_m.fre_mm == pytest.approx(reg_mm.fre_mm)
    assert np.abs(reg_mm.T_marker_ct[:3, 3]).max() < 1.0  # metres, not millimetres
    reg_model_mm = register(reg_mm.fiducials_ct * 1e3, MARKER_BALLS_M * 1e3, units="mm")
    np.testing.assert_allclose(reg_model_mm.model_points, MARKER_BALLS_M, atol=1e-15)


def test_registration_is_immutable_and_serialisable():
    reg, _ = _example_registration()
    for arr in (reg.T_marker_ct, reg.residuals_mm, reg.model_points, reg.fiducials_ct):
        assert not arr.flags.writeable
        with pytest.raises(ValueError):
            arr[0] = 0.0
    with pytest.raises(AttributeError):
        reg.fre_mm = 0.0  # type: ignore[misc]
    d = reg.to_dict()
    text = json.dumps(d, allow_nan=False)
    assert json.loads(text)["matched_order"] == list(reg.matched_order)
    assert set(d) >= {"T_marker_ct", "fre_mm", "residuals_mm", "matched_order", "fle_mm"}
    assert np.array(d["T_marker_ct"]).shape == (4, 4)


def test_registration_constructor_validates():
    reg, _ = _example_registration()
    with pytest.raises(InvalidInputError):
        Registration(np.eye(3), 0.1, reg.residuals_mm, (0, 1, 2, 3), 0.25, reg.model_points)
    with pytest.raises(InvalidInputError):
        Registration(reg.T_marker_ct, 0.1, reg.residuals_mm, (0, 0, 2, 3), 0.25, MARKER_BALLS_M)
    with pytest.raises(InvalidInputError):
        Registration(reg.T_marker_ct, float("nan"), reg.residuals_mm, (0, 1, 2, 3), 0.25,
                     MARKER_BALLS_M)  # fmt: skip


def test_T_robot_ct_composes_and_maps_ct_into_robot_frame():
    reg, T_ct_marker = _example_registration()
    T_robot_marker = make_T(Rotation.from_euler("xyz", [0.3, -1.0, 2.0]).as_matrix(), [0.4, 0, 1])

    T_robot_ct = reg.T_robot_ct(T_robot_marker)

    np.testing.assert_allclose(T_robot_ct, T_robot_marker @ reg.T_marker_ct)
    # A lesion seen in the CT lands where the marker geometry says it is (within ~TRE).
    lesion_marker = np.array([0.03, 0.08, 0.12])
    lesion_ct = apply(T_ct_marker, lesion_marker[None])[0]
    expected_robot = apply(T_robot_marker, lesion_marker[None])[0]
    err_mm = np.linalg.norm(apply(T_robot_ct, lesion_ct[None])[0] - expected_robot) * 1e3
    assert err_mm < 5 * reg.tre_mm(lesion_ct)
    np.testing.assert_allclose(reg.T_ct_marker @ reg.T_marker_ct, np.eye(4), atol=1e-12)
    np.testing.assert_allclose(reg.to_marker(lesion_ct), apply(reg.T_marker_ct, lesion_ct[None])[0])
    with pytest.raises(InvalidInputError, match="rigid"):
        reg.T_robot_ct(np.diag([2.0, 1.0, 1.0, 1.0]))
    with pytest.raises(InvalidInputError):
        reg.T_robot_ct(np.eye(3))


# --- coordinate range -------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("units", "far"),
    [("m", 100.001), ("m", 1e154), ("m", -1.7e308), ("mm", 100_001.0), ("mm", 1e300)],
)
def test_far_ball_is_refused_as_out_of_range_naming_it(units, far):
    scale = 1e3 if units == "mm" else 1.0
    balls = MARKER_BALLS_M[[2, 0, 3, 1]] * scale
    balls[1, 2] = far
    with pytest.raises(FiducialRangeError) as exc:
        register(balls, units=units)
    err = exc.value
    assert isinstance(err, InvalidInputError) and err.code == "fiducial_match_failed"
    assert err.message.startswith("fiducials_ct[1] is out of range: z = "), err.message
    assert "inf" not in err.message and "nan" not in err.message
    assert err.details["point"] == 1 and err.details["axis"] == 2
    assert err.details["limit_m"] == MAX_COORDINATE_M == 100.0
    assert err.details["value_m"] == pytest.approx(far / scale)
    json.dumps(err.to_dict(), allow_nan=False)


def test_far_model_and_points_are_refused_everywhere():
    near = MARKER_BALLS_M + [0.0, 0.0, 99.9]  # in range: matched and fitted as usual
    reg = register(near, near)
    assert reg.fre_mm < 1e-6
    far = MARKER_BALLS_M + [0.0, 0.0, 100.1]
    with pytest.raises(
        FiducialRangeError, match=r"fiducials_marker\[1\] is out of range: z = 100.133 m"
    ):
        register(MARKER_BALLS_M, far)
    with pytest.raises(FiducialRangeError, match=r"points_ct\[1\]"):
        match_fiducials(far, MARKER_BALLS_M)
    with pytest.raises(InvalidInputError, match=r"src\[1\] is out of range"):
        rigid_transform(far, MARKER_BALLS_M)
    with pytest.raises(InvalidInputError, match="target is out of range: x = 1e\\+200 m"):
        predict_tre_mm(MARKER_BALLS_M, [1e200, 0.0, 0.0], 0.25)
    with pytest.raises(InvalidInputError, match="points_ct is out of range"):
        reg.to_marker([0.0, -5e3, 0.0])
