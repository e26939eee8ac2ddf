"""Prismatic joints in the chain: the motion bound is a true bound and DCC stays sound.

A prismatic joint moves every distal point by at most |Δq_j|, and it changes the distance
of everything beyond it from the axes before it by up to its travel; both enter
``planner.bounds``. Checked against sampled surface points and against dense FCL along
random certified segments (0 misses allowed), on a telescoping arm and on the Panda with
its prismatic finger as the last joint (and the mimic finger following it).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from ground_truth import dense_segment

from planner.bounds import motion_bounds
from planner.collision import CollisionWorld
from planner.dcc import Dcc
from planner.robot import Robot
from planner.shapes import Shape
from planner.transforms import make_transform, rot_z

PANDA = Path(__file__).parent / "data" / "example-robot-data" / "robots" / "panda_description" / "urdf" / "panda.urdf"

TELESCOPE = """<?xml version="1.0"?>
<robot name="telescope">
  <link name="base"><collision><geometry><cylinder radius="0.06" length="0.2"/></geometry></collision></link>
  <link name="turret"><collision><origin xyz="0 0 0.15"/><geometry><box size="0.1 0.1 0.3"/></geometry></collision></link>
  <link name="boom"><collision><origin xyz="0.2 0 0"/><geometry><box size="0.4 0.06 0.06"/></geometry></collision></link>
  <link name="wrist"><collision><origin xyz="0.08 0 0"/><geometry><capsule radius="0.03" length="0.12"/></geometry></collision></link>
  <link name="tool"><collision><origin xyz="0 0 -0.05"/><geometry><sphere radius="0.035"/></geometry></collision></link>
  <joint name="yaw" type="revolute"><parent link="base"/><child link="turret"/><origin xyz="0 0 0.1"/><axis xyz="0 0 1"/>
    <limit lower="-2.5" upper="2.5" velocity="1"/></joint>
  <joint name="lift" type="prismatic"><parent link="turret"/><child link="boom"/><origin xyz="0.05 0 0.3"/><axis xyz="0 0 1"/>
    <limit lower="-0.2" upper="0.15" velocity="0.3"/></joint>
  <joint name="extend" type="prismatic"><parent link="boom"/><child link="wrist"/><origin xyz="0.3 0 0" rpy="0.3 0 0"/><axis xyz="1 0 0"/>
    <limit lower="0.0" upper="0.35" velocity="0.3"/></joint>
  <joint name="pitch" type="revolute"><parent link="wrist"/><child link="tool"/><origin xyz="0.2 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-1.5" upper="1.5" velocity="1"/></joint>
</robot>
"""


@pytest.fixture(scope="module")
def telescope(tmp_path_factory: pytest.TempPathFactory) -> Robot:
    path = tmp_path_factory.mktemp("telescope") / "telescope.urdf"
    path.write_text(TELESCOPE)
    return Robot.from_urdf(path)


def _obstacles(centre: np.ndarray, spread: float, rng: np.random.Generator, n: int = 6) -> list[Shape]:
    out = []
    for i in range(n):
        T = make_transform(rot_z(rng.uniform(0, np.pi)), centre + rng.uniform(-spread, spread, 3))
        kind = ("box", "sphere", "capsule")[i % 3]
        size = {"box": tuple(rng.uniform(0.05, 0.15, 3)), "sphere": (rng.uniform(0.03, 0.08),), "capsule": (0.04, 0.1)}[kind]
        out.append(Shape(kind, size, T, f"ob{i}"))
    return out


def _surface(world: CollisionWorld, rng: np.random.Generator) -> list[tuple[int, np.ndarray]]:
    return [(bs.body, bs.shape.sample_surface(rng, 40)) for bs in world.shapes]


def _points(robot: Robot, q: np.ndarray, surface) -> list[np.ndarray]:
    Tb = robot.body_transforms(q)
    return [P @ Tb[b, :3, :3].T + Tb[b, :3, 3] for b, P in surface]


def _check_bound(world: CollisionWorld, rng: np.random.Generator, n: int = 300) -> float:
    """Every sampled surface point moves no farther than Σ_j R[j, k]·|Δq_j| between two configurations."""
    robot = world.robot
    R = motion_bounds(robot, world.shapes)
    surface = _surface(world, rng)
    tight = 0.0
    for _ in range(n):
        qa = rng.uniform(robot.lower, robot.upper)
        qb = qa + rng.normal(0.0, 0.05, robot.dof) * (robot.upper - robot.lower)
        qb = np.clip(qb, robot.lower, robot.upper)
        bound = np.abs(qb - qa) @ R
        for (b, _), xa, xb in zip(surface, _points(robot, qa, surface), _points(robot, qb, surface)):
            moved = np.linalg.norm(xb - xa, axis=1).max()
            assert moved <= bound[b] + 1e-12, f"body {b} moved {moved} > bound {bound[b]}"
            if bound[b] > 0:
                tight = max(tight, moved / bound[b])
    return tight


def _dcc_sound(world: CollisionWorld, rng: np.random.Generator, n: int = 300) -> tuple[int, int]:
    robot = world.robot
    dcc = Dcc(world)
    free_starts = []
    while len(free_starts) < 60:
        q = rng.uniform(robot.lower, robot.upper)
        if world.distance(q) > world.margin:
            free_starts.append(q)
    tried = certified = 0
    for _ in range(n):
        a = free_starts[rng.integers(len(free_starts))]
        b = np.clip(a + rng.normal(0.0, 0.15, robot.dof) * (robot.upper - robot.lower), robot.lower, robot.upper)
        res = dcc.check(a, b)
        tried += 1
        if not res.free:
            continue
        certified += 1
        assert not world.collides(dense_segment(dcc, a, b)).any(), "DCC called a colliding segment free"
        for lo, hi in zip(res.boxes_lo, res.boxes_hi):
            assert not world.collides(rng.uniform(lo, hi, size=(4, robot.dof))).any(), "a certified box holds a collision"
    return tried, certified


def test_telescope_bound_holds(telescope: Robot, rng: np.random.Generator) -> None:
    world = CollisionWorld(telescope, [])
    assert telescope.joint_prismatic.tolist() == [False, True, True, False]
    R = motion_bounds(telescope, world.shapes)
    assert R[1, 1] == 1.0 and R[2, 3] == 1.0  # a prismatic joint moves distal points by |Δq| at most
    assert _check_bound(world, rng) > 0.5


def test_telescope_dcc_is_sound(telescope: Robot, rng: np.random.Generator) -> None:
    world = CollisionWorld(telescope, _obstacles(np.array([0.4, 0.0, 0.4]), 0.35, rng), margin=0.01)
    tried, certified = _dcc_sound(world, rng)
    assert certified >= 30, f"only {certified} of {tried} segments certified: the test would check nothing"


def test_dcc_refuses_segments_outside_the_limits(telescope: Robot) -> None:
    dcc = Dcc(CollisionWorld(telescope, []))
    q = np.zeros(4)
    res = dcc.check(q, np.array([0.0, 0.0, 0.5, 0.0]))  # extend beyond its 0.35 m travel
    assert not res.free and res.reason == "limits"
    assert dcc.check(q, np.array([0.0, 0.1, 0.3, 0.5])).free


def test_panda_finger_chain_bound_and_dcc(rng: np.random.Generator) -> None:
    robot = Robot.from_urdf(PANDA, "panda_link0", "panda_leftfinger")
    world = CollisionWorld(robot, _obstacles(np.array([0.45, 0.0, 0.5]), 0.3, rng), margin=0.01)
    finger_bodies = {bs.body for bs in world.shapes if bs.link.endswith("finger")}
    assert len(finger_bodies) == 2  # the left finger (joint 8) and the right one following it
    _check_bound(world, rng, 150)
    tried, certified = _dcc_sound(world, rng, 150)
    assert certified >= 15, f"only {certified} of {tried} segments certified"


def test_self_collision_on_a_tree_of_bodies_is_refused() -> None:
    """The mimic finger (body 8) hangs from the hand (body 6): the bodies form a tree, where
    DCC's per-pair motion bound (joints a+1..b move body b relative to body a) does not hold.
    Self-collision is refused for such a robot, with a message that says what to do, rather
    than certified on an unsound bound; obstacles still work."""
    from planner.collision import ObstacleError

    robot = Robot.from_urdf(PANDA, "panda_link0", "panda_leftfinger")
    assert robot.body_parent[8] == 6
    with pytest.raises(ObstacleError, match="self-collision is supported for serial chains"):
        CollisionWorld(robot, [], self_collision=True)
    world = CollisionWorld(robot, [], self_collision=False)
    q = np.r_[np.radians([0, -30, 0, -120, 0, 90, 45]), 0.03]
    assert not world.collides(q)


def test_telescope_kinematics_match_pinocchio(telescope: Robot, rng: np.random.Generator) -> None:
    """Two prismatic joints in the middle of the chain: FK and geometric Jacobian against pinocchio."""
    import re

    pin = pytest.importorskip("pinocchio")
    xml = re.sub(r"<collision.*?</collision>", "", TELESCOPE, flags=re.DOTALL).replace("velocity=", 'effort="10" velocity=')
    model = pin.buildModelFromXML(xml)  # urdfdom: no <capsule>, and <limit> needs an effort
    data = model.createData()
    fid = model.getFrameId("tool")
    idx = [model.joints[model.getJointId(n)].idx_q for n in telescope.joint_names]
    for q in rng.uniform(telescope.lower, telescope.upper, size=(200, telescope.dof)):
        x = pin.neutral(model)
        x[idx] = q
        pin.framesForwardKinematics(model, data, x)
        J_ref = pin.computeFrameJacobian(model, data, x, fid, pin.LOCAL_WORLD_ALIGNED)[:, idx]
        T, J = telescope.pose_and_jacobian(q, "tool")
        np.testing.assert_allclose(T, data.oMf[fid].homogeneous, atol=1e-12)
        np.testing.assert_allclose(J, J_ref, atol=1e-12)


def test_batch_distances_of_a_tree_robot_equal_row_by_row(rng: np.random.Generator) -> None:
    """The vectorised general-kinematics batch path (mimic finger, prismatic joint) gives the per-configuration answers."""
    robot = Robot.from_urdf(PANDA, "panda_link0", "panda_leftfinger")
    world = CollisionWorld(robot, _obstacles(np.array([0.45, 0.0, 0.5]), 0.3, rng), margin=0.01)
    Q = rng.uniform(robot.lower, robot.upper, (300, robot.dof))
    rows = np.array([world.body_distances(q).min() for q in Q])
    np.testing.assert_allclose(world.distance(Q), rows, rtol=0, atol=1e-12)
    assert np.array_equal(world.collides(Q), world.distance(Q) <= 0.0)
    assert 0 < int((rows <= 0.0).sum()) < len(Q)
