"""RAS <-> LPS and metre <-> millimetre conversions at the Slicer boundary (ppsr_core.frames)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ppsr_core import frames
from ppsr_core.errors import InvalidInputError


def test_known_point_ras_lps() -> None:
    # A point 10 mm to the patient's right, 20 mm anterior, 30 mm superior of the origin is
    # RAS (10, 20, 30) mm and LPS (-10, -20, 30) mm = (-0.010, -0.020, 0.030) m.
    np.testing.assert_allclose(frames.ras_mm_to_lps_m([10.0, 20.0, 30.0]), [-0.01, -0.02, 0.03])
    np.testing.assert_allclose(frames.lps_m_to_ras_mm([-0.01, -0.02, 0.03]), [10.0, 20.0, 30.0])
    np.testing.assert_allclose(frames.ras_to_lps([1.0, -2.0, 3.0]), [-1.0, 2.0, 3.0])
    np.testing.assert_allclose(frames.lps_to_ras([-1.0, 2.0, 3.0]), [1.0, -2.0, 3.0])


def test_round_trips() -> None:
    rng = np.random.default_rng(3)
    for _ in range(20):
        p = rng.uniform(-0.5, 0.5, 3)
        np.testing.assert_allclose(frames.ras_mm_to_lps_m(frames.lps_m_to_ras_mm(p)), p)
        T = np.eye(4)
        T[:3, :3] = Rotation.random(random_state=rng).as_matrix()
        T[:3, 3] = rng.uniform(-0.5, 0.5, 3)
        np.testing.assert_allclose(frames.transform_to_m(frames.transform_to_mm(T)), T)
        np.testing.assert_allclose(frames.invert(T) @ T, np.eye(4), atol=1e-12)


def test_transform_to_ras_maps_points_consistently() -> None:
    """T_ct_robot in LPS and its RAS form map a robot point to the same place, each in its frame."""
    rng = np.random.default_rng(7)
    T_ct_robot = np.eye(4)
    T_ct_robot[:3, :3] = Rotation.from_rotvec([0.2, -0.4, 1.1]).as_matrix()
    T_ct_robot[:3, 3] = [0.05, -0.12, 0.3]
    T_ras = frames.to_ras(T_ct_robot, target_is_ct=True, source_is_ct=False)
    for _ in range(10):
        p_robot = rng.uniform(-0.4, 0.4, 3)
        p_lps = frames.apply(T_ct_robot, p_robot)
        np.testing.assert_allclose(frames.apply(T_ras, p_robot), frames.lps_to_ras(p_lps))
    # CT on both sides: conjugation (a CT -> CT map keeps its meaning in RAS)
    T_ct_ct = frames.to_ras(T_ct_robot, target_is_ct=True, source_is_ct=True)
    p_lps = rng.uniform(-0.4, 0.4, 3)
    np.testing.assert_allclose(
        frames.apply(T_ct_ct, frames.lps_to_ras(p_lps)),
        frames.lps_to_ras(frames.apply(T_ct_robot, p_lps)),
    )
    # the rotation stays a rotation (det +1)
    assert np.linalg.det(T_ras[:3, :3]) == pytest.approx(1.0)


def test_millimetres_scale_translation_only() -> None:
    T = frames.translation([0.1, 0.2, 0.3])
    T[:3, :3] = Rotation.from_rotvec([0, 0, 0.5]).as_matrix()
    mm = frames.transform_to_mm(T)
    np.testing.assert_allclose(mm[:3, 3], [100.0, 200.0, 300.0])
    np.testing.assert_allclose(mm[:3, :3], T[:3, :3])


@pytest.mark.parametrize(
    "bad",
    [[[1, 0, 0]], np.full((4, 4), np.nan), [[1, 0, 0, 0]] * 4, "x"],
)
def test_bad_transforms_refused(bad) -> None:
    with pytest.raises(InvalidInputError):
        frames.transform_to_mm(bad)


def test_bad_points_refused() -> None:
    with pytest.raises(InvalidInputError):
        frames.ras_mm_to_lps_m([1.0, np.inf, 2.0])
    with pytest.raises(InvalidInputError):
        frames.ras_to_lps([1.0, 2.0])
