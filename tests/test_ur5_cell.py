"""The second bundled arm: the UR5 description, its capsules against its public meshes,
and the ur5-shelf cell through sim and a roadmap build."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from controller.image_model import camera_mount
from planner.cell import load_cell
from planner.robot import Robot
from planner.shapes import Shape, load_mesh
from planner.transforms import inv_transform

UR5 = Path(str(resources.files("planner.robots").joinpath("ur5.urdf")))
REFERENCE = Path(__file__).parent / "data" / "example-robot-data" / "robots" / "ur_description" / "urdf" / "ur5_robot.urdf"


def _mesh_dir() -> Path | None:
    """The UR5 collision meshes of the installed example-robot-data package, if any."""
    import sysconfig

    for base in {sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]}:
        d = Path(base) / "cmeel.prefix" / "share" / "example-robot-data" / "robots" / "ur_description" / "meshes" / "ur5" / "collision"
        if d.is_dir():
            return d
    return None


def test_ur5_kinematics_are_the_descriptions() -> None:
    robot = Robot.from_urdf(UR5, "base_link", "tool0")
    ref = Robot.from_urdf(REFERENCE, "base_link", "tool0")
    for q in np.random.default_rng(5).uniform(robot.lower, robot.upper, (100, 6)):
        np.testing.assert_allclose(robot.fk(q), ref.fk(q), atol=1e-12)
    assert {bs.link for bs in robot.shapes} >= {"shoulder_link", "upper_arm_link", "forearm_link", "wrist_1_link", "wrist_2_link", "wrist_3_link", "camera", "tool"}


@pytest.mark.skipif(_mesh_dir() is None, reason="example-robot-data (pip) not installed: the UR5 meshes are not bundled")
def test_ur5_capsules_contain_the_public_meshes() -> None:
    robot = Robot.from_urdf(UR5, "base_link", "tool0")
    mesh_of = {"base_link": "base", "shoulder_link": "shoulder", "upper_arm_link": "upperarm", "forearm_link": "forearm",
               "wrist_1_link": "wrist1", "wrist_2_link": "wrist2", "wrist_3_link": "wrist3"}
    checked = 0
    for bs in robot.shapes:
        if bs.link not in mesh_of:
            continue
        verts, _ = load_mesh(_mesh_dir() / f"{mesh_of[bs.link]}.stl", (1.0, 1.0, 1.0))
        frame = robot.frames[bs.link][1]  # the link frame in its body's frame
        V = verts @ frame[:3, :3].T + frame[:3, 3]
        cap: Shape = bs.shape
        r, length = cap.size
        c, z = cap.origin[:3, 3], cap.origin[:3, 2]
        t = np.clip((V - c) @ z, -length / 2, length / 2)
        d = np.linalg.norm(V - (c + t[:, None] * z), axis=1)
        assert d.max() <= r, f"{bs.link}: a vertex is {d.max() - r:.2e} m outside its capsule"
        checked += 1
    assert checked == 7


def test_ur5_shelf_camera_link_is_the_cells_mount() -> None:
    cell = load_cell("ur5-shelf")
    robot = Robot.from_cell(cell)
    np.testing.assert_allclose(camera_mount(robot), inv_transform(cell.camera.mount.matrix()), atol=1e-12)


def test_ur5_shelf_sim_and_roadmap(tmp_path: Path) -> None:
    exe = Path(sys.executable).parent / "servoplan"
    js = tmp_path / "sim.json"
    r = subprocess.run([str(exe), "sim", "ur5-shelf", "--json", str(js)], check=False, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    summary = json.loads(js.read_text())
    assert summary["converged"] and not any(summary["violations"].values())
    out = tmp_path / "ur5.npz"
    r = subprocess.run([str(exe), "roadmap", "build", "ur5-shelf", "--milestones", "80", "--out", str(out)],
                       check=False, capture_output=True, text=True, timeout=900, env={**os.environ, "SERVOPLAN_CACHE": str(tmp_path)})
    assert r.returncode == 0, r.stderr[-2000:]
    assert out.stat().st_size > 0
