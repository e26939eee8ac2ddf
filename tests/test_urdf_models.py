"""Real robot descriptions against pinocchio (urdfdom's reading of the same files).

UR5, Franka Panda with its hand and fingers, and the 7-DOF xArm7 from example-robot-data
(tests/data/example-robot-data, licenses in its README): forward kinematics and the
geometric Jacobian at 200 random configurations each; the Panda's prismatic finger in the
chain, its mimic finger following it, and the fingers held when they are off the chain.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from planner.robot import Robot

pin = pytest.importorskip("pinocchio")

DATA = Path(__file__).parent / "data" / "example-robot-data" / "robots"
UR5 = DATA / "ur_description" / "urdf" / "ur5_robot.urdf"
PANDA = DATA / "panda_description" / "urdf" / "panda.urdf"
XARM7 = DATA / "xarm_description" / "urdf" / "xarm7.urdf"


class Reference:
    """pinocchio's model of a URDF, driven by our joint names."""

    def __init__(self, path: Path) -> None:
        self.model = pin.buildModelFromUrdf(str(path))
        self.data = self.model.createData()

    def q(self, values: dict[str, float]) -> np.ndarray:
        q = pin.neutral(self.model)
        for name, v in values.items():
            q[self.model.joints[self.model.getJointId(name)].idx_q] = v
        return q

    def frame(self, q: np.ndarray, link: str) -> tuple[np.ndarray, np.ndarray]:
        fid = self.model.getFrameId(link)
        pin.framesForwardKinematics(self.model, self.data, q)
        T = self.data.oMf[fid].homogeneous.copy()
        J = pin.computeFrameJacobian(self.model, self.data, q, fid, pin.LOCAL_WORLD_ALIGNED)
        return T, J

    def column(self, joint: str) -> int:
        return self.model.joints[self.model.getJointId(joint)].idx_v


def compare(robot: Robot, ref: Reference, rng: np.random.Generator, links: list[str], extra=lambda q: {}) -> float:
    worst = 0.0
    for q in rng.uniform(robot.lower, robot.upper, size=(200, robot.dof)):
        values = {**robot.held, **dict(zip(robot.joint_names, q)), **extra(q)}
        pq = ref.q(values)
        for link in links:
            T_ref, J_ref = ref.frame(pq, link)
            T, J = robot.pose_and_jacobian(q, link)
            np.testing.assert_allclose(T, T_ref, atol=1e-10)
            J_expect = np.zeros((6, robot.dof))
            for k, name in enumerate(robot.joint_names):
                J_expect[:, k] = J_ref[:, ref.column(name)]
            for name, (k, m) in mimics(robot).items():
                J_expect[:, k] += m * J_ref[:, ref.column(name)]
            np.testing.assert_allclose(J, J_expect, atol=1e-10)
            worst = max(worst, float(np.abs(T - T_ref).max()), float(np.abs(J - J_expect).max()))
    return worst


def mimics(robot: Robot) -> dict[str, tuple[int, float]]:
    """Mimic joints that move with a degree of freedom: name -> (dof index, multiplier)."""
    return {
        name: (int(robot.body_master[b]), float(robot.body_multiplier[b]))
        for b, name in enumerate(robot.body_joints)
        if name not in robot.joint_names
    }


def test_ur5_matches_pinocchio(rng: np.random.Generator) -> None:
    robot = Robot.from_urdf(UR5, "base_link", "tool0")
    assert robot.dof == 6
    compare(robot, Reference(UR5), rng, ["tool0", "wrist_2_link", "shoulder_link"])


def test_xarm7_matches_pinocchio(rng: np.random.Generator) -> None:
    robot = Robot.from_urdf(XARM7, tip_link="link_eef")
    assert robot.dof == 7
    compare(robot, Reference(XARM7), rng, ["link_eef", "link4"])


def test_panda_to_flange_holds_its_fingers(rng: np.random.Generator) -> None:
    """panda_link0 -> panda_link8: the prismatic fingers are off the chain, held at 0 (their
    lower limit) or at the cell's value; their geometry rides on the hand."""
    robot = Robot.from_urdf(PANDA, "panda_link0", "panda_link8", held={"panda_finger_joint1": 0.03})
    assert robot.dof == 7 and robot.held == {"panda_finger_joint1": 0.03, "panda_finger_joint2": 0.03}
    fingers = [bs for bs in robot.shapes if bs.link in ("panda_leftfinger", "panda_rightfinger")]
    assert len(fingers) == 8 and {bs.body for bs in fingers} == {6}
    compare(robot, Reference(PANDA), rng, ["panda_link8", "panda_hand_tcp", "panda_leftfinger", "panda_rightfinger"])
    default = Robot.from_urdf(PANDA, "panda_link0", "panda_link8")
    assert default.held == {"panda_finger_joint1": 0.0, "panda_finger_joint2": 0.0}


def test_panda_finger_in_the_chain_and_its_mimic(rng: np.random.Generator) -> None:
    """panda_link0 -> panda_leftfinger: 8 DOF, the last prismatic; panda_finger_joint2 mimics
    it, so the right finger is a moving body whose Jacobian column is the finger's."""
    robot = Robot.from_urdf(PANDA, "panda_link0", "panda_leftfinger")
    assert robot.dof == 8 and robot.joint_prismatic.tolist() == [False] * 7 + [True]
    assert robot.n_bodies == 9 and mimics(robot) == {"panda_finger_joint2": (7, 1.0)}
    compare(
        robot, Reference(PANDA), rng, ["panda_leftfinger", "panda_rightfinger", "panda_hand"],
        extra=lambda q: {"panda_finger_joint2": q[7]},
    )
