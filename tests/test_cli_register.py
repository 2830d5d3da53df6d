"""``ppsr register``: exit codes, one-line errors, JSON output, the robot-frame transform."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ppsr_core.cli import main
from ppsr_core.marker import MARKER_BALLS_M

ROTATION = Rotation.from_euler("zyx", [40.0, -25.0, 70.0], degrees=True).as_matrix()
TRANSLATION_M = np.array([0.012, -0.087, 0.341])
PERM = [2, 0, 3, 1]


def balls_ct_m() -> np.ndarray:
    """Marker M seen by the CT (rotated, translated, shuffled). Shape: (4, 3) [m]."""
    return (MARKER_BALLS_M @ ROTATION.T + TRANSLATION_M)[PERM]


def write(tmp_path: Path, doc, name: str = "reg.json") -> str:
    path = tmp_path / name
    path.write_text(doc if isinstance(doc, str) else json.dumps(doc), encoding="utf-8")
    return str(path)


def run_cli(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(["register", *argv])
    out, err = capsys.readouterr()
    return code, out, err


def assert_one_line_error(code: int, out: str, err: str, fragment: str) -> None:
    assert code == 2
    assert out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("ppsr register: error: ")
    assert fragment in lines[0]
    assert "Traceback" not in err


# --- bad input: one line on stderr, exit 2 (no robot needed) ---------------------------------

BAD_DOCUMENTS = [
    ("missing-file", None, "cannot read"),
    ("bad-json", "{ not json", "not valid JSON"),
    ("nan-literal", '{"fiducials_ct": [[NaN, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]]}',
     "non-finite"),
    ("not-an-object", [[0, 0, 0]], "JSON object"),
    ("unknown-key", {"fiducials_ct": balls_ct_m().tolist(), "fiducial_ct": []}, "unknown key"),
    ("missing-ct", {"units": "m"}, "fiducials_ct is required"),
    ("wrong-shape", {"fiducials_ct": [[0, 0], [1, 1], [2, 2], [3, 3]]}, "shape (N, 3)"),
    ("ragged", {"fiducials_ct": [[0, 0, 0], [1, 1], [2, 2, 2], [3, 3, 3]]}, "rectangular"),
    ("strings", {"fiducials_ct": [["0", 0, 0], [1, 1, 1], [2, 2, 2], [3, 3, 3]]}, "numbers"),
    ("too-few", {"fiducials_ct": balls_ct_m()[:2].tolist(),
                 "fiducials_marker": MARKER_BALLS_M[:2].tolist()}, "at least 3"),
    ("count-mismatch", {"fiducials_ct": balls_ct_m()[:3].tolist()}, "counts must match"),
    ("collinear", {"fiducials_ct": [[0, 0, 0], [0.01, 0, 0], [0.03, 0, 0], [0.06, 0, 0]]},
     "collinear"),
    ("coincident", {"fiducials_ct": [[0, 0, 0], [0, 0, 0], [0.03, 0.01, 0], [0, 0.06, 0.02]]},
     "coincide"),
    ("unknown-unit", {"fiducials_ct": balls_ct_m().tolist(), "units": "cm"}, "unknown unit"),
    ("wrong-units", {"fiducials_ct": (balls_ct_m() * 1e3).tolist()}, "do not match"),
    ("mirrored", {"fiducials_ct": (balls_ct_m() * [1, 1, -1]).tolist()}, "exceeds the threshold"),
    ("bad-fle", {"fiducials_ct": balls_ct_m().tolist(), "fle_mm": -1}, "fle_mm"),
]  # fmt: skip


@pytest.mark.parametrize(("doc", "fragment"), [d[1:] for d in BAD_DOCUMENTS],
                         ids=[d[0] for d in BAD_DOCUMENTS])  # fmt: skip
def test_bad_input_exits_2_with_one_line(tmp_path, capsys, doc, fragment):
    path = str(tmp_path / "absent.json") if doc is None else write(tmp_path, doc)
    assert_one_line_error(*run_cli(capsys, path, "--json"), fragment)


def test_fre_threshold_option_refuses_a_poor_fit(tmp_path, capsys):
    rng = np.random.default_rng(5)
    noisy = balls_ct_m() + rng.normal(scale=4e-4, size=(4, 3))
    path = write(tmp_path, {"fiducials_ct": noisy.tolist()})
    code, out, err = run_cli(capsys, path, "--json", "--fre-threshold-mm", "0.05")
    assert_one_line_error(code, out, err, "threshold 0.050 mm")
    code, out, err = run_cli(capsys, path, "--json", "--fre-threshold-mm", "nan")
    assert_one_line_error(code, out, err, "fre_threshold_mm")
