"""Robot kinematics against independent truths: the DH table, finite differences, a planar arm."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from planner.robot import Robot
from planner.urdf import UrdfError

# docs/paper.md (the robot): standard DH (a [m], alpha [deg], d [m], theta offset [deg]), A = Rz Tz Tx Rx
A465_DH = [(0, -90, 0.330, 0), (0.305, 0, 0, -90), (0, -90, 0, -90), (0, 90, 0.330, 0), (0, -90, 0, 0), (0, 0, 0.076, 180)]


def dh_fk(q: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    for (a, alpha, d, off), qi in zip(A465_DH, q):
        th, al = qi + math.radians(off), math.radians(alpha)
        ct, st, ca, sa = math.cos(th), math.sin(th), math.cos(al), math.sin(al)
        T = T @ np.array([[ct, -st * ca, st * sa, a * ct], [st, ct * ca, -ct * sa, a * st], [0, sa, ca, d], [0, 0, 0, 1]])
    return T


def numeric_jacobian(robot: Robot, q: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    J = np.zeros((6, robot.dof))
    for k in range(robot.dof):
        dq = np.zeros(robot.dof)
        dq[k] = eps
        Tp, Tm = robot.fk(q + dq), robot.fk(q - dq)
        J[:3, k] = (Tp[:3, 3] - Tm[:3, 3]) / (2 * eps)
        J[3:, k] = Rotation.from_matrix(Tp[:3, :3] @ Tm[:3, :3].T).as_rotvec() / (2 * eps)
    return J


def test_a465_matches_dh_table(a465: Robot, rng: np.random.Generator) -> None:
    assert a465.dof == 6 and a465.tip_link == "flange"
    np.testing.assert_allclose(a465.fk(np.zeros(6))[:3, 3], [0, 0, 1.041], atol=1e-12)
    for q in rng.uniform(a465.lower, a465.upper, size=(200, 6)):
        np.testing.assert_allclose(a465.fk(q), dh_fk(q), atol=1e-9)


def test_a465_limits_from_reference(a465: Robot) -> None:
    np.testing.assert_allclose(np.degrees(a465.upper), [175, 90, 110, 180, 105, 180], atol=1e-6)
    np.testing.assert_allclose(a465.lower, -a465.upper)
    np.testing.assert_allclose(a465.velocity_limit, [3.14159, 3.14159, 3.14159, 2.98451, 3.01942, 2.98451])


def test_cell_scales_velocity_limits(experiment_cell) -> None:
    robot = Robot.from_cell(experiment_cell)
    np.testing.assert_allclose(robot.velocity_limit, 0.05 * np.array([3.14159, 3.14159, 3.14159, 2.98451, 3.01942, 2.98451]))


def test_jacobian_matches_finite_differences(a465: Robot, rng: np.random.Generator) -> None:
    for q in rng.uniform(a465.lower, a465.upper, size=(50, 6)):
        np.testing.assert_allclose(a465.jacobian(q), numeric_jacobian(a465, q), atol=1e-7)


def test_jacobian_of_other_frames(a465: Robot, rng: np.random.Generator) -> None:
    q = rng.uniform(a465.lower, a465.upper)
    eps = 1e-6
    J = a465.jacobian(q, "camera")
    for k in range(6):
        dq = np.zeros(6)
        dq[k] = eps
        dp = (a465.frame(q + dq, "camera")[:3, 3] - a465.frame(q - dq, "camera")[:3, 3]) / (2 * eps)
        np.testing.assert_allclose(J[:3, k], dp, atol=1e-7)


def test_batched_equals_single(a465: Robot, rng: np.random.Generator) -> None:
    Q = rng.uniform(a465.lower, a465.upper, size=(17, 6))
    Tb, Jb = a465.fk(Q), a465.jacobian(Q)
    for i, q in enumerate(Q):
        np.testing.assert_allclose(Tb[i], a465.fk(q), atol=1e-12)
        np.testing.assert_allclose(Jb[i], a465.jacobian(q), atol=1e-12)


def test_camera_frame_is_the_papers_cte(a465: Robot, experiment_cell) -> None:
    q = np.radians([10, 20, 30, 40, 50, 60])
    eTc = np.linalg.inv(a465.fk(q)) @ a465.frame(q, "camera")
    np.testing.assert_allclose(np.linalg.inv(eTc), experiment_cell.camera.mount.matrix(), atol=1e-9)


def test_every_link_has_collision_geometry(a465: Robot) -> None:
    bodies = {bs.body for bs in a465.shapes}
    assert bodies == {-1, 0, 1, 2, 3, 4, 5}
    names = {bs.shape.name for bs in a465.shapes if bs.body == 5}
    assert {"camera_body", "camera_lens", "gripper_body", "finger_left", "finger_right"} <= names


PLANAR = """<?xml version="1.0"?>
<robot name="planar3">
  <link name="world"/>
  <link name="a"><collision><origin xyz="0.2 0 0"/><geometry><box size="0.4 0.05 0.05"/></geometry></collision></link>
  <link name="b"><collision><origin xyz="0.15 0 0" rpy="0 1.5707963 0"/><geometry><cylinder radius="0.02" length="0.3"/></geometry></collision></link>
  <link name="c"><collision><geometry><sphere radius="0.03"/></geometry></collision></link>
  <link name="ee"/>
  <joint name="j1" type="revolute"><parent link="world"/><child link="a"/><origin xyz="0 0 0.1"/><axis xyz="0 0 1"/>
    <limit lower="-3" upper="3" velocity="1"/></joint>
  <joint name="j2" type="revolute"><parent link="a"/><child link="b"/><origin xyz="0.4 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-2" upper="2" velocity="2"/></joint>
  <joint name="j3" type="continuous"><parent link="b"/><child link="c"/><origin xyz="0.3 0 0"/><axis xyz="0 0 1"/><limit effort="1" velocity="3"/></joint>
  <joint name="tip" type="fixed"><parent link="c"/><child link="ee"/><origin xyz="0.1 0 0"/></joint>
</robot>
"""


def test_an_angle_of_a_full_turn_rounded_up_is_legal(tmp_path: Path) -> None:
    path = tmp_path / "turn.urdf"
    path.write_text(PLANAR.replace('<origin xyz="0.4 0 0"/>', '<origin xyz="0.4 0 0" rpy="0 0 6.28318530718"/>'))
    assert Robot.from_urdf(path).dof == 3


def test_foreign_planar_urdf(tmp_path: Path, rng: np.random.Generator) -> None:
    path = tmp_path / "planar3.urdf"
    path.write_text(PLANAR)
    robot = Robot.from_urdf(path)
    assert robot.dof == 3 and robot.tip_link == "ee"
    np.testing.assert_allclose(robot.velocity_limit[:2], [1, 2])
    for q in rng.uniform(robot.lower, robot.upper, size=(50, 3)):
        a1, a12, a123 = q[0], q[0] + q[1], q.sum()
        x = 0.4 * np.cos(a1) + 0.3 * np.cos(a12) + 0.1 * np.cos(a123)
        y = 0.4 * np.sin(a1) + 0.3 * np.sin(a12) + 0.1 * np.sin(a123)
        T = robot.fk(q)
        np.testing.assert_allclose(T[:3, 3], [x, y, 0.1], atol=1e-12)
        np.testing.assert_allclose(Rotation.from_matrix(T[:3, :3]).as_rotvec(), [0, 0, np.angle(np.exp(1j * a123))], atol=1e-9)
        np.testing.assert_allclose(robot.jacobian(q), numeric_jacobian(robot, q), atol=1e-7)
    sub = Robot.from_urdf(path, tip_link="b")
    assert sub.dof == 2


@pytest.mark.parametrize(
    "text, needle",
    [
        ("<robot", "not well-formed"),
        ("<notarobot/>", "expected <robot>"),
        (PLANAR.replace('<limit lower="-3" upper="3" velocity="1"/>', ""), "has no <limit>"),
        (PLANAR.replace('lower="-2" upper="2"', 'lower="2" upper="-2"'), "lower limit"),
        (PLANAR.replace('<child link="b"/>', '<child link="zz"/>'), "unknown link 'zz'"),
        (PLANAR.replace('type="continuous"', 'type="prismatic"').replace('<limit effort="1" velocity="3"/>', ""), "prismatic"),
        (PLANAR.replace(' velocity="1"', ""), "joint 'j1' has no velocity limit"),
        (PLANAR.replace('xyz="0.4 0 0"', 'xyz="1e300 0 0"'), "must be at most 20 m in magnitude"),
        (PLANAR.replace('<box size="0.4 0.05 0.05"/>', '<box size="4e5 0.05 0.05"/>'), "must be at most 10 m in magnitude"),
        (PLANAR.replace('velocity="2"', 'velocity="1e9"'), "must be at most 1000 rad/s (m/s) in magnitude"),
        (PLANAR.replace('<axis xyz="0 0 1"/>', '<axis xyz="1e200 1e200 0"/>', 1), "axis"),
        (PLANAR.replace('<sphere radius="0.03"/>', '<sphere radius="-1"/>'), "must be positive"),
        (PLANAR.replace('xyz="0.4 0 0"', 'xyz="0.4 0"'), "3 finite number"),
        (PLANAR.replace('<axis xyz="0 0 1"/>', '<axis xyz="0 0 0"/>', 1), "zero axis"),
        (PLANAR.replace("<sphere", "<torus"), "unsupported geometry"),
    ],
)
def test_malformed_urdf_is_named(tmp_path: Path, text: str, needle: str) -> None:
    path = tmp_path / "bad.urdf"
    path.write_text(text)
    with pytest.raises(UrdfError) as err:
        Robot.from_urdf(path)
    assert str(path) in str(err.value) and needle in str(err.value)


def test_missing_urdf(tmp_path: Path) -> None:
    with pytest.raises(UrdfError, match="not found"):
        Robot.from_urdf(tmp_path / "nope.urdf")
