"""The CT slice of a plan made from CT (server/viewer/ct_layer.py, ppsr_core/ct/reslice.py)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from ppsr_core.ct.reslice import reslice_path
from server.ct import ensure_demo_ct_plan
from server.plans import PlanProvider, scenario_source
from server.store import Store
from server.viewer.ct_layer import BALLS_NODE, SLICE_NODE, CTLayer


@pytest.fixture(scope="module")
def ct_plan(tmp_path_factory: pytest.TempPathFactory):
    data = tmp_path_factory.mktemp("data")
    store = Store.open(data)
    provider = PlanProvider(store)
    record, created = ensure_demo_ct_plan(provider, Path(data))
    assert created
    yield provider, record
    store.close()


def test_slice_through_the_path_is_drawn(runtime, ct_plan) -> None:
    provider, record = ct_plan
    plan, spec = provider.get(record.id)
    layer = CTLayer(runtime.server)
    assert layer.show_plan(provider, record.id, plan) is True
    nodes = layer.nodes
    assert set(nodes) == {SLICE_NODE, BALLS_NODE}
    assert nodes[SLICE_NODE].visible
    # The image plane contains the planned path: M2 and the focus (robot frame, end of
    # expiration) lie on it, within the plane's extent.
    handle = nodes[SLICE_NODE]
    w, x, y, z = handle.wxyz
    from scipy.spatial.transform import Rotation

    R = Rotation.from_quat([x, y, z, w]).as_matrix()
    for p in (spec.points.skin_marker_expiration, spec.points.focus_expiration):
        local = R.T @ (np.asarray(p) - np.asarray(handle.position))
        assert abs(local[2]) < 1e-6
        assert abs(local[0]) < handle.render_width / 2 and abs(local[1]) < handle.render_height / 2
    # The detected balls, mapped into the robot frame, sit on the robot's own marker balls.
    from ppsr_core.robot import default_robot

    q = np.asarray(record.spec["request"]["registration"]["joint_positions_rad"])
    truth = default_robot().marker_balls_robot(q)
    got = np.asarray(nodes[BALLS_NODE].points, dtype=float)
    d = np.linalg.norm(got[:, None, :] - truth[None, :, :], axis=2).min(axis=1)
    assert d.max() < 5e-4
    # A plan that does not come from CT hides the layer.
    rec2, plan2 = provider.create(scenario_source("paper"), actor="test")
    assert layer.show_plan(provider, rec2.id, plan2) is False
    assert not nodes[SLICE_NODE].visible and layer.shown_plan is None


def test_reslice_window_and_overlays(ct_plan) -> None:
    from ppsr_core.ct.dicom import read_series

    provider, record = ct_plan
    ct = record.spec["ct"]
    series = provider.store.get_ct_series(ct["expiration_id"])
    vol = read_series(Path(provider.store.path).parent / series["folder"])
    m2 = np.asarray(ct["m2_ct_m"]["expiration"])
    focus = np.asarray(ct["focus_ct_m"]["expiration"])
    sl = reslice_path(vol, m2, focus)
    r, c, off = sl.pixel_of(focus)
    assert abs(off) < 1e-12
    assert tuple(sl.image[int(round(r)), int(round(c))]) == (255, 40, 40)  # the focus dot
    # Soft-tissue window: air is black, the lesion and the liver are mid-grey.
    assert tuple(sl.image[0, 0]) == (0, 0, 0)
    r2, c2, _ = sl.pixel_of(focus + 0.008 * sl.u)  # 8 mm aside, still in the 12 mm lesion
    assert 80 < sl.image[int(round(r2)), int(round(c2)), 0] < 200
