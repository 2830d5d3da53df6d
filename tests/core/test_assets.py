"""The committed URDF and meshes: locations, contents, deterministic regeneration."""

from __future__ import annotations

import importlib.util
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
import trimesh

from ppsr_core import assets
from ppsr_core._build_assets import ACTUATOR, build_actuator_meshes, build_assets
from ppsr_core.robot import FRAME_NAMES, JOINT_NAMES


def _mesh_files(urdf_file: Path) -> list[Path]:
    root = ET.parse(urdf_file).getroot()
    return [(urdf_file.parent / m.get("filename")).resolve() for m in root.iter("mesh")]


def test_assets_dir_default_and_env_override(monkeypatch, tmp_path):
    monkeypatch.delenv(assets.ASSETS_ENV_VAR, raising=False)
    default = assets.assets_dir()
    assert default.name == "ui_assets"
    assert assets.urdf_path() == default / "urdf" / "ppsr.urdf"
    assert assets.urdf_path().is_file()
    monkeypatch.setenv(assets.ASSETS_ENV_VAR, str(tmp_path))
    assert assets.assets_dir() == tmp_path.resolve()
    assert assets.urdf_path() == tmp_path.resolve() / "urdf" / "ppsr.urdf"


def test_urdf_mesh_paths_are_relative_and_exist():
    urdf_file = assets.urdf_path()
    root = ET.parse(urdf_file).getroot()
    filenames = [m.get("filename") for m in root.iter("mesh")]
    assert len(filenames) == 10  # 7 UR5 links + housing, carriage, marker
    for name in filenames:
        assert name.startswith("../meshes/") and name.endswith(".glb"), name
    for path in _mesh_files(urdf_file):
        assert path.is_file(), path
        assert len(trimesh.load(path, force="scene").geometry) >= 1


def test_urdf_structure_is_simple_and_named():
    root = ET.parse(assets.urdf_path()).getroot()
    joints = {j.get("name"): j for j in root.findall("joint")}
    moving = [n for n, j in joints.items() if j.get("type") != "fixed"]
    assert moving == list(JOINT_NAMES)
    assert joints["needle_insertion"].get("type") == "prismatic"
    assert joints["needle_insertion"].find("axis").get("xyz") == "0 0 1"
    links = {link.get("name") for link in root.findall("link")}
    assert set(FRAME_NAMES) <= links
    # a tree rooted at world: every link but world is the child of exactly one joint
    children = [j.find("child").get("link") for j in joints.values()]
    assert sorted(children) == sorted(links - {"world"})
    model = pin.buildModelFromUrdf(str(assets.urdf_path()))
    assert model.nq == 7


def test_housing_and_carriage_meshes_match_the_geometry():
    meshes = build_actuator_meshes()
    hx, hy, hz = ACTUATOR.housing_size_m
    housing = meshes["housing"].geometry["housing"]
    np.testing.assert_allclose(housing.bounds, [[-hx / 2, -hy / 2, 0], [hx / 2, hy / 2, hz]])
    needle = meshes["carriage"].geometry["needle"]
    # the needle ends at the carriage frame origin (= needle_tip)
    assert needle.bounds[1, 2] == pytest.approx(0.0)
    assert needle.bounds[0, 2] == pytest.approx(-ACTUATOR.needle_length_m)
    assert ACTUATOR.needle_length_m > ACTUATOR.stroke_m  # carriage stays behind the guide


def _same_geometry(a: Path, b: Path) -> None:
    sa, sb = trimesh.load(a, force="scene"), trimesh.load(b, force="scene")
    assert sorted(sa.geometry) == sorted(sb.geometry)
    for key in sa.geometry:
        np.testing.assert_allclose(sa.geometry[key].vertices, sb.geometry[key].vertices, atol=1e-7)
        np.testing.assert_array_equal(sa.geometry[key].faces, sb.geometry[key].faces)


def test_assets_regenerate_deterministically(tmp_path):
    with_ur5 = importlib.util.find_spec("collada") is not None  # pycollada: build-time only
    written = build_assets(tmp_path, ur5_meshes=with_ur5)
    committed = assets.assets_dir()
    assert (tmp_path / "urdf" / "ppsr.urdf").read_bytes() == assets.urdf_path().read_bytes()
    for path in written:
        rel = path.relative_to(tmp_path)
        if path.suffix == ".glb":
            _same_geometry(path, committed / rel)
    # twice in a row: byte-identical
    again = build_assets(tmp_path / "again", ur5_meshes=False)
    for path in again:
        rel = path.relative_to(tmp_path / "again")
        assert path.read_bytes() == (tmp_path / rel).read_bytes()
