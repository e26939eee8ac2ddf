"""URDF reading: package:// through a search path, mesh collision geometry as capsules that
contain their meshes, off-chain joints held with their geometry kept, mimic joints, refusals."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import trimesh

from planner.collision import CollisionWorld
from planner.robot import Robot
from planner.urdf import UrdfError, parse_urdf

DATA = Path(__file__).parent / "data" / "example-robot-data"
PANDA = DATA / "robots" / "panda_description" / "urdf" / "panda.urdf"


def _panda_elsewhere(tmp_path: Path) -> Path:
    """The Panda's URDF alone in a directory, so package:// can only resolve through a search path."""
    dst = tmp_path / "urdf_only" / "panda.urdf"
    dst.parent.mkdir()
    shutil.copy(PANDA, dst)
    return dst


def test_package_uri_through_the_package_path(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = _panda_elsewhere(tmp_path)
    monkeypatch.delenv("ROS_PACKAGE_PATH", raising=False)
    with pytest.raises(UrdfError) as err:
        parse_urdf(path)
    msg = str(err.value)
    assert str(path) in msg and "panda_link0" in msg and "package 'example-robot-data'" in msg
    model = parse_urdf(path, package_path=[DATA.parent])
    assert model.links["panda_link0"][0].mesh_path == DATA / "robots/panda_description/meshes/collision/link0.stl"
    monkeypatch.setenv("ROS_PACKAGE_PATH", f"/nonexistent:{DATA.parent}")
    assert parse_urdf(path).links["panda_hand"][0].kind == "mesh"


def test_package_found_above_the_urdf() -> None:
    """The usual ROS layout (pkg/urdf/x.urdf, pkg/meshes/...) works without a search path."""
    assert parse_urdf(PANDA).links["panda_link3"][0].mesh is not None


def test_panda_loads_with_its_fingers_geometry() -> None:
    robot = Robot.from_urdf(PANDA, "panda_link0", "panda_link8")
    world = CollisionWorld(robot, [])
    links = {bs.link for bs in world.shapes}
    assert {"panda_hand", "panda_leftfinger", "panda_rightfinger"} <= links
    assert sum(bs.link.endswith("finger") for bs in robot.shapes) == 8
    assert sum(bs.link.endswith("finger") for bs in world.shapes) == sum(len(bs.shape.swept_spheres()) for bs in robot.shapes if bs.link.endswith("finger"))


def _mesh_file(tmp_path: Path, ext: str) -> Path:
    mesh = trimesh.creation.annulus(r_min=0.02, r_max=0.05, height=0.2)
    mesh.apply_transform(trimesh.transformations.rotation_matrix(0.7, [1, 1, 0]))
    mesh.apply_translation([0.03, -0.02, 0.1])
    path = tmp_path / f"part.{ext}"
    mesh.export(path)
    return path


@pytest.mark.parametrize("ext", ["stl", "obj", "dae"])
def test_mesh_capsule_contains_the_mesh(tmp_path: Path, ext: str) -> None:
    mesh_path = _mesh_file(tmp_path, ext)
    urdf = tmp_path / "arm.urdf"
    urdf.write_text(f"""<robot name="m"><link name="a"/><link name="b"><collision><origin xyz="0.1 0 0" rpy="0.2 0.1 0"/>
      <geometry><mesh filename="{mesh_path.name}" scale="1.5 1 1"/></geometry></collision></link>
      <joint name="j" type="revolute"><parent link="a"/><child link="b"/><axis xyz="0 0 1"/><limit lower="-1" upper="1" velocity="1"/></joint></robot>""")
    robot = Robot.from_urdf(urdf)
    (bs,) = robot.shapes
    cap = bs.shape.swept_sphere()
    assert cap.kind == "capsule"
    # mesh vertices in the body frame, and the capsule's axis segment in the body frame
    V = bs.shape.support_points()
    r, length = cap.size
    a = cap.origin[:3, 3] + cap.origin[:3, 2] * (length / 2)
    b = cap.origin[:3, 3] - cap.origin[:3, 2] * (length / 2)
    t = np.clip((V - b) @ (a - b) / ((a - b) @ (a - b)), 0.0, 1.0)
    dist = np.linalg.norm(V - (b + t[:, None] * (a - b)), axis=1)
    assert dist.max() <= r + 1e-12
    assert dist.max() > 0.9 * r  # and is not needlessly fat
    raw = trimesh.load(mesh_path, force="mesh")
    assert len(V) == len(raw.vertices)


def test_real_panda_meshes_are_inside_their_capsules() -> None:
    robot = Robot.from_urdf(PANDA, "panda_link0", "panda_link8")
    meshes = [bs.shape for bs in robot.shapes if bs.shape.kind == "mesh"]
    assert len(meshes) == 9
    for s in meshes:
        cap = s.swept_sphere()
        V = s.support_points()
        r, length = cap.size
        c, z = cap.origin[:3, 3], cap.origin[:3, 2]
        t = np.clip((V - c) @ z, -length / 2, length / 2)
        assert np.linalg.norm(V - (c + t[:, None] * z), axis=1).max() <= r + 1e-12, s.name


HAND = """<?xml version="1.0"?>
<robot name="hand">
  <link name="base"/>
  <link name="l1"><collision><geometry><box size="0.05 0.05 0.3"/></geometry></collision></link>
  <link name="palm"><collision><geometry><box size="0.1 0.1 0.02"/></geometry></collision></link>
  <link name="f1"><collision><origin xyz="0 0 0.03"/><geometry><box size="0.01 0.01 0.06"/></geometry></collision></link>
  <link name="f2"><collision><origin xyz="0 0 0.03"/><geometry><box size="0.01 0.01 0.06"/></geometry></collision></link>
  <link name="tcp"/>
  <joint name="j1" type="revolute"><parent link="base"/><child link="l1"/><axis xyz="0 0 1"/><limit lower="-3" upper="3" velocity="1"/></joint>
  <joint name="j2" type="revolute"><parent link="l1"/><child link="palm"/><origin xyz="0 0 0.3"/><axis xyz="0 1 0"/><limit lower="-2" upper="2" velocity="1"/></joint>
  <joint name="tcp" type="fixed"><parent link="palm"/><child link="tcp"/><origin xyz="0 0 0.1"/></joint>
  <joint name="finger1" type="revolute"><parent link="palm"/><child link="f1"/><origin xyz="0.04 0 0"/><axis xyz="0 1 0"/><limit lower="0.2" upper="1" velocity="1"/></joint>
  <joint name="finger2" type="continuous"><parent link="palm"/><child link="f2"/><origin xyz="-0.04 0 0"/><axis xyz="0 1 0"/>
    <mimic joint="finger1" multiplier="-1" offset="0.1"/></joint>
</robot>
"""


def test_off_chain_revolute_fingers_are_held_not_dropped(tmp_path: Path) -> None:
    path = tmp_path / "hand.urdf"
    path.write_text(HAND)
    robot = Robot.from_urdf(path, tip_link="tcp")
    assert robot.dof == 2 and {bs.link for bs in robot.shapes} == {"l1", "palm", "f1", "f2"}
    assert robot.held == {"finger1": 0.2, "finger2": -0.1}  # 0 clipped into [0.2, 1]; the mimic follows
    f1 = robot.frame(np.zeros(2), "f1")
    np.testing.assert_allclose(f1[:3, 2], [np.sin(0.2), 0, np.cos(0.2)], atol=1e-12)
    held = Robot.from_urdf(path, tip_link="tcp", held={"finger1": 0.5})
    np.testing.assert_allclose(held.frame(np.zeros(2), "f2")[:3, 2], [np.sin(-0.4), 0, np.cos(-0.4)], atol=1e-12)
    with pytest.raises(UrdfError, match="held joint 'finger1' value 2.0 outside its limits"):
        Robot.from_urdf(path, tip_link="tcp", held={"finger1": 2.0})
    with pytest.raises(UrdfError, match="held joint 'j2' is on the chain"):
        Robot.from_urdf(path, tip_link="tcp", held={"j2": 0.0})
    with pytest.raises(UrdfError, match="mimics 'finger1'; hold the master"):
        Robot.from_urdf(path, tip_link="tcp", held={"finger2": 0.0})


def test_mimic_in_the_chain_follows_its_master(tmp_path: Path) -> None:
    path = tmp_path / "hand.urdf"
    path.write_text(HAND)
    robot = Robot.from_urdf(path, tip_link="f2")  # chain j1, j2, finger2 (mimic of off-chain finger1: held)
    assert robot.dof == 2 and robot.held["finger2"] == pytest.approx(-0.1)
    robot = Robot.from_urdf(path, tip_link="f1")  # finger1 is a DOF; finger2 follows it as a moving body
    assert robot.dof == 3 and robot.n_bodies == 4
    for q in np.random.default_rng(3).uniform(robot.lower, robot.upper, (20, 3)):
        z = robot.frame(q, "f2")[:3, 2]
        R = robot.frame(q, "palm")[:3, :3]
        np.testing.assert_allclose(R.T @ z, [np.sin(-q[2] + 0.1), 0, np.cos(-q[2] + 0.1)], atol=1e-12)


@pytest.mark.parametrize(
    "old, new, needle",
    [
        ('type="continuous"', 'type="floating"', "joint 'finger2' has type 'floating'"),
        ('<mimic joint="finger1"', '<mimic joint="nope"', "joint 'finger2' mimics unknown joint 'nope'"),
        ('<mimic joint="finger1" multiplier="-1" offset="0.1"/>', '<mimic joint="finger2"/>', "cycle"),
        ('type="continuous"', 'type="prismatic"', "no <limit>"),
        ('<child link="f2"/>', '<child link="f1"/>', "link 'f1' has more than one parent joint"),
        ('<box size="0.1 0.1 0.02"/>', '<mesh filename="package://nopkg/palm.stl"/>', "link 'palm' collision 'palm_0': package 'nopkg'"),
        ('<box size="0.1 0.1 0.02"/>', '<mesh filename="missing.stl"/>', "link 'palm' collision 'palm_0': 'missing.stl': file"),
        ('<box size="0.1 0.1 0.02"/>', '<mesh filename="x.stl" scale="1 nan 1"/>', "finite"),
        ('xyz="0.04 0 0"', 'xyz="0.04 0 inf"', "joint 'finger1': <origin> attribute xyz"),
        ('multiplier="-1"', 'multiplier="1e300"', "<mimic> attribute multiplier='1e300': each value must be at most 100"),
        ('offset="0.1"', 'offset="1e300"', "<mimic> attribute offset='1e300': each value must be at most 20"),
    ],
)
def test_unrepresentable_urdf_is_refused_with_file_element_and_reason(tmp_path: Path, old: str, new: str, needle: str) -> None:
    assert old in HAND
    path = tmp_path / "bad.urdf"
    path.write_text(HAND.replace(old, new, 1))
    with pytest.raises(UrdfError) as err:
        Robot.from_urdf(path, tip_link="tcp")
    assert str(path) in str(err.value) and needle in str(err.value), str(err.value)


def test_cell_values_of_a_prismatic_joint_are_millimetres(tmp_path: Path) -> None:
    """start.q_deg / lower_deg / upper_deg: degrees for revolute joints, millimetres for prismatic ones."""
    import tomllib

    from planner.cell import CellError, parse_cell

    cell_file = Path(__file__).parent / "data" / "cells" / "panda_table.toml"
    data = tomllib.loads(cell_file.read_text())
    data["robot"].update(tip_link="panda_leftfinger", held={}, upper_deg=[166, 101, 166, -4, 166, 215, 166, 35])
    data["start"]["q_deg"] = [*data["start"]["q_deg"], 30.0]
    cell = parse_cell(data, str(cell_file), base_dir=cell_file.parent)
    robot = Robot.from_cell(cell)
    np.testing.assert_allclose(cell.q0[-1], 0.030)
    np.testing.assert_allclose(cell.q0[0], np.radians(data["start"]["q_deg"][0]))
    np.testing.assert_allclose([robot.lower[-1], robot.upper[-1]], [0.0, 0.035])
    data["start"]["q_deg"][-1] = 36.0  # beyond the 35 mm upper limit
    with pytest.raises(CellError, match=r"start.q_deg: joint\(s\) \[8\] outside"):
        parse_cell(data, str(cell_file), base_dir=cell_file.parent)
