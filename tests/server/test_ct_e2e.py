"""The CT-based plan end to end through the real ``ppsr serve`` (``bench/_serve.py``).

``--demo`` preloads ``demo-ct`` beside ``demo``; a phantom's two series are uploaded as zips,
a plan is made from them, a headless simulation runs on it; after a restart on the same data
dir the series and the plan are still there.
"""

from __future__ import annotations

import io
import json
import time
import urllib.error
import urllib.request
import zipfile
from pathlib import Path

import numpy as np
import pytest

from bench._serve import ServeProcess
from ppsr_core.ct.phantom import make_phantom, write_phantom

TOKEN = "e2e-ct-token-0123456789abcdef"

pytestmark = pytest.mark.timeout(240)


def _upload(server: ServeProcess, folder: Path) -> tuple[int, dict]:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for p in sorted(folder.iterdir()):
            zf.write(p, f"series/{p.name}")
    req = urllib.request.Request(
        server.url + "/api/v1/ct-series", data=buf.getvalue(), method="POST"
    )
    req.add_header("Content-Type", "application/zip")
    req.add_header("Authorization", f"Bearer {TOKEN}")
    try:
        with urllib.request.urlopen(req, timeout=120) as resp:
            return resp.status, json.loads(resp.read())
    except urllib.error.HTTPError as exc:
        return exc.code, json.loads(exc.read())


def test_ct_plan_through_ppsr_serve(tmp_path: Path) -> None:
    phantom = tmp_path / "phantom"
    write_phantom(phantom, make_phantom(voxel_mm=(1.0, 1.0, 2.0), noise_hu=20.0, seed=31))
    truth = json.loads((phantom / "ground_truth.json").read_text())
    data = tmp_path / "data"
    server = ServeProcess(data, TOKEN, "--demo", viewer=False, start_timeout_s=120)
    try:
        names = {p["name"] for p in server.get("/api/v1/plans?limit=50")["items"]}
        assert {"demo", "demo-ct"} <= names
        ids = {}
        for phase in ("expiration", "inhalation"):
            status, body = _upload(server, phantom / phase)
            assert status == 201, body
            ids[phase] = body["id"]
        status, plan = server.request(
            "POST",
            "/api/v1/ct-series/plans",
            {
                "expiration_id": ids["expiration"],
                "inhalation_id": ids["inhalation"],
                "focus_expiration": truth["focus_ct_m"]["expiration"],
                "focus_inhalation": truth["focus_ct_m"]["inhalation"],
                "joint_positions_rad": truth["joint_positions_rad"],
                "name": "ct-e2e",
            },
        )
        assert status == 201, plan
        assert plan["summary"]["feasible"] is True
        focus = plan["summary"]["points_robot_m"]["focus"]["inhalation"]
        np.testing.assert_allclose(focus, [0.370, 0.215, 0.068], atol=3e-4)
        status, sim = server.request(
            "POST", f"/api/v1/plans/{plan['id']}/simulations", {"iterations": 2}
        )
        assert status == 202, sim
        deadline = time.monotonic() + 150
        while sim["status"] in ("queued", "running"):
            assert time.monotonic() < deadline, sim
            time.sleep(0.5)
            sim = server.get(f"/api/v1/simulations/{sim['id']}")
        assert sim["status"] == "done", sim.get("error")
        assert sim["result"]["puncture"]["outcome"] in ("done", "deferred")
    finally:
        assert server.stop()
    server = ServeProcess(data, TOKEN, viewer=False, start_timeout_s=120)
    try:
        for phase in ("expiration", "inhalation"):
            rec = server.get(f"/api/v1/ct-series/{ids[phase]}")
            assert rec["series_uid"] == truth["series"][phase]["series_uid"]
        again = server.get(f"/api/v1/plans/{plan['id']}")
        assert again["summary"]["points_robot_m"] == plan["summary"]["points_robot_m"]
        assert again["source"]["ct"]["inhalation_id"] == ids["inhalation"]
    finally:
        assert server.stop()
