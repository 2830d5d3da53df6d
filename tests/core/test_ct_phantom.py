"""The phantom (ppsr_core/ct/phantom.py) read back by an independent reader (SimpleITK), the
marker detection (ppsr_core/ct/detect.py) against its ground truth, and the markups files."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import SimpleITK as sitk

from ppsr_core import errors
from ppsr_core.ct.detect import detect_markers
from ppsr_core.ct.dicom import CTVolume, read_series
from ppsr_core.ct.markups import focus_points, read_markups, write_markups
from ppsr_core.ct.phantom import M2_RADIUS_M, make_phantom, render, write_phantom, write_series
from ppsr_core.ct.workflow import MarkerMovedError, balls_in_model_order, ct_plan_request
from ppsr_core.marker import BALL_RADIUS_M
from ppsr_core.registration import register


@pytest.fixture(scope="module")
def phantom_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("phantom")
    write_phantom(out, make_phantom(voxel_mm=(1.0, 1.0, 2.0), noise_hu=20.0, seed=3))
    return out


def _sitk_read(folder: Path) -> sitk.Image:
    reader = sitk.ImageSeriesReader()
    reader.SetFileNames(reader.GetGDCMSeriesFileNames(str(folder)))
    return reader.Execute()


def _assert_same_geometry(img: sitk.Image, vol: CTVolume) -> None:
    assert img.GetSize() == (vol.shape[2], vol.shape[1], vol.shape[0])
    np.testing.assert_allclose(img.GetSpacing(), vol.spacing_mm, atol=1e-6)
    np.testing.assert_allclose(np.array(img.GetOrigin()) * 1e-3, vol.affine[:3, 3], atol=1e-9)
    np.testing.assert_allclose(np.array(img.GetDirection()).reshape(3, 3), vol.rotation, atol=1e-6)
    # A voxel index maps to the same LPS point in both.
    idx = (vol.shape[2] - 2, 3, vol.shape[0] - 1)
    p_sitk = np.array(img.TransformIndexToPhysicalPoint(idx)) * 1e-3
    # (to 0.1 um: DICOM stores the direction cosines as decimal strings)
    np.testing.assert_allclose(p_sitk, vol.index_to_lps(np.array(idx, float)), atol=1e-7)
    np.testing.assert_array_equal(sitk.GetArrayFromImage(img).astype(np.float32), vol.hu)


def test_simpleitk_reads_the_phantom_with_the_same_geometry(phantom_dir: Path) -> None:
    for phase in ("expiration", "inhalation"):
        vol = read_series(phantom_dir / phase)
        _assert_same_geometry(_sitk_read(phantom_dir / phase), vol)


def test_simpleitk_agrees_on_an_oblique_series(tmp_path: Path) -> None:
    ph = make_phantom(voxel_mm=(1.0, 1.0, 2.5), noise_hu=10.0, seed=4, oblique_deg=20.0)
    vol = render(ph, "expiration")
    write_series(tmp_path, vol, series_uid="2.25.55", study_uid="2.25.56", frame_uid="2.25.57")
    got = read_series(tmp_path)
    np.testing.assert_allclose(got.affine, vol.affine, atol=1e-9)
    _assert_same_geometry(_sitk_read(tmp_path), got)
    # The detector works on the oblique grid too.
    det = detect_markers(got)
    ordered, _ = balls_in_model_order(det.balls_ct_m)
    assert np.max(np.linalg.norm(ordered - ph.balls_ct_m, axis=1)) < 1e-4


def test_ground_truth_and_lesion_markups(phantom_dir: Path) -> None:
    truth = json.loads((phantom_dir / "ground_truth.json").read_text())
    assert truth["frame"] == "LPS" and len(truth["balls_ct_m"]) == 4
    focus = focus_points(phantom_dir / "lesion.mrk.json")
    for phase in ("expiration", "inhalation"):
        np.testing.assert_allclose(focus[phase], truth["focus_ct_m"][phase], atol=1e-12)
    # The two focus positions differ by the liver's motion (15 mm cranio-caudal, 3 mm AP).
    d = np.array(truth["focus_ct_m"]["inhalation"]) - np.array(truth["focus_ct_m"]["expiration"])
    np.testing.assert_allclose(d, [0.0, -0.003, -0.015], atol=1e-9)
    # The two series differ (the patient breathed) but marker M is where the robot holds it.
    a = read_series(phantom_dir / "expiration")
    b = read_series(phantom_dir / "inhalation")
    assert a.series_uid != b.series_uid
    assert np.abs(a.hu - b.hu).max() > 500


@pytest.mark.parametrize(
    ("voxel", "noise", "seed"),
    [((1.0, 1.0, 2.5), 40.0, 11), ((0.6, 0.6, 2.5), 30.0, 12), ((0.8, 0.8, 0.6), 10.0, 13)],
)
def test_detection_accuracy_on_random_poses(voxel, noise, seed) -> None:
    # Targets of the issue (p95 over >= 50 phantoms in bench/ct.py): balls 0.1 mm, M2 0.2 mm,
    # focus in the robot frame 0.3 mm. Here, a few phantoms: every error under the target.
    ph = make_phantom(voxel_mm=voxel, noise_hu=noise, seed=seed, random_pose=True)
    vol = render(ph, "expiration")
    det = detect_markers(vol)
    ordered, reg = balls_in_model_order(det.balls_ct_m)
    ball_err = np.linalg.norm(ordered - ph.balls_ct_m, axis=1) * 1e3
    assert ball_err.max() <= 0.1, ball_err
    for b in det.balls:
        assert b.radius_mm == pytest.approx(BALL_RADIUS_M * 1e3, abs=0.2)
        assert b.quality is not None and b.quality < 0.05
    m2_err = np.linalg.norm(det.m2_ct_m - ph.m2_ct_m["expiration"]) * 1e3
    assert m2_err <= 0.2
    assert det.m2 is not None and det.m2.radius_mm == pytest.approx(M2_RADIUS_M * 1e3, abs=0.3)
    # End to end: CT -> T_robot_ct (from the detected balls and the joints) -> focus in robot.
    from ppsr_core.robot import default_robot

    T_est = reg.T_robot_ct(default_robot().T_robot_marker(ph.joint_positions_rad))
    f = ph.focus_ct_m["expiration"]
    f_est = T_est[:3, :3] @ f + T_est[:3, 3]
    f_true = ph.T_robot_ct[:3, :3] @ f + ph.T_robot_ct[:3, 3]
    assert np.linalg.norm(f_est - f_true) * 1e3 <= 0.3


def test_other_bright_objects_are_rejected() -> None:
    # A metal needle beside M2, the vertebra and the ribs: none is taken for a ball.
    ph = make_phantom(voxel_mm=(1.0, 1.0, 2.0), noise_hu=20.0, seed=5, needle=True)
    det = detect_markers(render(ph, "expiration"))
    others = [o for o in det.objects if o.kind == "other"]
    assert len(others) >= 2
    assert any(o.reason == "elongated" or o.reason == "too large for a ball" for o in others)
    ordered, _ = balls_in_model_order(det.balls_ct_m)
    assert np.max(np.linalg.norm(ordered - ph.balls_ct_m, axis=1)) < 1e-4


def test_missing_ball_says_what_was_found() -> None:
    ph = make_phantom(voxel_mm=(1.0, 1.0, 2.0), noise_hu=20.0, seed=6)
    vol = render(ph, "expiration")
    ijk = np.round(vol.lps_to_index(ph.balls_ct_m[2])).astype(int)
    hu = vol.hu.copy()
    hu[ijk[2] - 5 : ijk[2] + 6, ijk[1] - 9 : ijk[1] + 10, ijk[0] - 9 : ijk[0] + 10] = -1000.0
    broken = CTVolume(hu=hu, affine=vol.affine, spacing_mm=vol.spacing_mm, series_uid="x")
    with pytest.raises(errors.MarkerDetectionError) as exc:
        detect_markers(broken)
    assert "3 ball(s) of 5 mm radius" in exc.value.message
    assert "other bright object" in exc.value.message
    assert "needs 4 balls" in exc.value.message


def test_marker_moved_between_scans_is_refused() -> None:
    ph = make_phantom(voxel_mm=(1.0, 1.0, 2.0), noise_hu=20.0, seed=7)
    det = detect_markers(render(ph, "expiration"))
    ph2 = make_phantom(voxel_mm=(1.0, 1.0, 2.0), noise_hu=20.0, seed=8, random_pose=True)
    det2 = detect_markers(render(ph2, "inhalation"))
    focus = {k: v.tolist() for k, v in ph.focus_ct_m.items()}
    with pytest.raises(MarkerMovedError, match="marker M moved between the two scans"):
        ct_plan_request(det, det2, focus)
    request, detected = ct_plan_request(det, det, focus)
    assert max(detected["marker_disagreement_mm"]) == 0.0
    assert register(request["registration"]["fiducials_ct"]).fre_mm < 0.1


def test_markups_round_trip_lps_and_ras(tmp_path: Path) -> None:
    pts = {"a": np.array([0.01, -0.02, 0.3]), "b": np.array([-0.1, 0.05, -0.2])}
    for system in ("LPS", "RAS"):
        path = write_markups(tmp_path / f"p_{system}.mrk.json", pts, coordinate_system=system)
        doc = json.loads(path.read_text())
        assert doc["markups"][0]["coordinateSystem"] == system
        first = doc["markups"][0]["controlPoints"][0]["position"]
        sign = 1 if system == "LPS" else -1
        np.testing.assert_allclose(first, [sign * 10.0, sign * -20.0, 300.0])
        back = dict(read_markups(path))
        for k, p in pts.items():
            np.testing.assert_allclose(back[k], p, atol=1e-12)


def test_markups_refusals(tmp_path: Path) -> None:
    bad = tmp_path / "bad.mrk.json"
    bad.write_text("{")
    with pytest.raises(errors.MarkupsError, match="not JSON"):
        read_markups(bad)
    bad.write_text(json.dumps({"markups": [{"coordinateSystem": "XYZ", "controlPoints": []}]}))
    with pytest.raises(errors.MarkupsError, match="LPS or RAS"):
        read_markups(bad)
    bad.write_text(json.dumps({"markups": [{"controlPoints": [{"position": [1, "x", 3]}]}]}))
    with pytest.raises(errors.MarkupsError, match="3 finite numbers"):
        read_markups(bad)
    one = write_markups(tmp_path / "one.mrk.json", {"lesion": np.zeros(3)})
    with pytest.raises(errors.MarkupsError, match="end of expiration and of inhalation"):
        focus_points(one)
