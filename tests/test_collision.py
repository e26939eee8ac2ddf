"""The collision world against hand-computed distances, and on the paper's cell."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from planner.collision import CollisionWorld
from planner.robot import Robot
from planner.shapes import Shape
from planner.transforms import make_transform, rot_z

ONE_LINK = """<?xml version="1.0"?>
<robot name="one">
  <link name="base"/>
  <link name="arm"><collision name="geom"><origin xyz="{x} 0 0" rpy="{rpy}"/><geometry>{geom}</geometry></collision></link>
  <joint name="j" type="revolute"><parent link="base"/><child link="arm"/><axis xyz="0 0 1"/>
    <limit lower="-3" upper="3" velocity="1"/></joint>
</robot>
"""


def one_link(tmp_path: Path, geom: str, x: float = 0.0, rpy: str = "0 0 0") -> Robot:
    p = tmp_path / "one.urdf"
    p.write_text(ONE_LINK.format(geom=geom, x=x, rpy=rpy))
    return Robot.from_urdf(p)


def box_at(x: float, y: float = 0.0, z: float = 0.0, size: tuple[float, float, float] = (0.2, 0.2, 0.2), yaw: float = 0.0) -> Shape:
    return Shape("box", size, make_transform(rot_z(yaw), [x, y, z]))


R_BOX = float(np.hypot(0.1, 0.1))  # bounding-capsule radius of a 0.2 m cube


@pytest.mark.parametrize(
    "obstacle_x, expected",
    [(1.0, 1.0 - 0.1 - 0.1 - R_BOX), (0.5, 0.5 - 0.1 - 0.1 - R_BOX)],
)
def test_robot_box_is_bounded_by_its_capsule(tmp_path: Path, obstacle_x: float, expected: float) -> None:
    robot = one_link(tmp_path, '<box size="0.2 0.2 0.2"/>')
    world = CollisionWorld(robot, [box_at(obstacle_x)])
    d = world.distance(np.zeros(1))
    assert d == pytest.approx(expected, abs=1e-4)
    assert d <= obstacle_x - 0.2  # never more than the box-box distance


def test_robot_box_overlap_is_a_collision(tmp_path: Path) -> None:
    robot = one_link(tmp_path, '<box size="0.2 0.2 0.2"/>')
    world = CollisionWorld(robot, [box_at(0.15)])
    assert world.collides(np.zeros(1)) and world.distance(np.zeros(1)) < 0


def test_box_distance_follows_the_joint(tmp_path: Path) -> None:
    robot = one_link(tmp_path, '<sphere radius="0.1"/>', x=0.5)
    world = CollisionWorld(robot, [box_at(0.0, 1.0)])
    assert world.distance(np.array([np.pi / 2])) == pytest.approx(0.3, abs=1e-5)
    # at q = 0 the sphere is at (0.5, 0): nearest box point is its corner (0.1, 0.9)
    assert world.distance(np.zeros(1)) == pytest.approx(np.hypot(0.4, 0.9) - 0.1, abs=1e-5)


def test_fcl_flat_pair_degeneracy() -> None:
    """Why the robot gets swept-sphere shapes: FCL over-estimates box-box distance at 45 deg."""
    import fcl

    req = fcl.DistanceRequest(enable_signed_distance=True)
    a = fcl.CollisionObject(fcl.Box(0.2, 0.2, 0.2), fcl.Transform(rot_z(np.pi / 4), np.array([0.0, 0.5, 0.0])))
    b = fcl.CollisionObject(fcl.Box(0.2, 0.2, 0.2), fcl.Transform(np.eye(3), np.array([0.0, 1.0, 0.0])))
    true = 0.4 - 0.1 * np.sqrt(2.0)
    raw = fcl.distance(a, b, req, fcl.DistanceResult())
    assert raw > true + 0.01, "FCL fixed this; swept_sphere() may no longer be needed"
    for yaw in (0.0, np.pi / 4, np.pi / 2, np.pi, np.pi / 4 + 1e-6, 0.3):
        robot_box = Shape("box", (0.2, 0.2, 0.2), make_transform(rot_z(yaw), [0.0, 0.5, 0.0]))
        cap = robot_box.swept_sphere()
        obj = fcl.CollisionObject(cap.fcl_geometry(), fcl.Transform(cap.origin[:3, :3], cap.origin[:3, 3]))
        d = fcl.distance(obj, b, req, fcl.DistanceResult())
        assert d <= 0.4 - 0.1 * (abs(np.cos(yaw)) + abs(np.sin(yaw))) + 1e-6


@pytest.mark.parametrize(
    "obstacle_x, expected",
    [(0.5, 0.5 - 0.1 - 0.05), (0.2, 0.05), (0.13, -0.02)],
)
def test_capsule_box_distance(tmp_path: Path, obstacle_x: float, expected: float) -> None:
    # capsule along the world y axis (rpy rotates its z onto y): radius 0.05, cylinder part 0.4
    robot = one_link(tmp_path, '<capsule radius="0.05" length="0.4"/>', rpy="1.5707963267948966 0 0")
    world = CollisionWorld(robot, [box_at(obstacle_x)])
    assert world.distance(np.zeros(1)) == pytest.approx(expected, abs=1e-4)
    assert world.collides(np.zeros(1)) == (expected < 0)


def test_capsule_end_cap_distance(tmp_path: Path) -> None:
    robot = one_link(tmp_path, '<capsule radius="0.05" length="0.4"/>', rpy="1.5707963267948966 0 0")
    # box centred beyond the capsule's end on y: cap centre at y = 0.2, box face at y = 0.5 - 0.1
    world = CollisionWorld(robot, [box_at(0.0, 0.5)])
    assert world.distance(np.zeros(1)) == pytest.approx(0.4 - 0.2 - 0.05, abs=1e-4)


def test_no_obstacles_is_infinitely_far(tmp_path: Path) -> None:
    robot = one_link(tmp_path, '<sphere radius="0.1"/>')
    world = CollisionWorld(robot, [])
    assert world.distance(np.zeros(1)) == np.inf and not world.collides(np.zeros(1))


def test_body_distances_are_per_body(experiment_world: CollisionWorld, experiment_cell) -> None:
    d = experiment_world.body_distances(experiment_cell.q0)
    assert d.shape == (6,)
    assert d.min() == pytest.approx(experiment_world.distance(experiment_cell.q0))


def test_paper_cell_start_is_free_and_the_table_is_hard(experiment_world: CollisionWorld, experiment_cell) -> None:
    assert not experiment_world.collides(experiment_cell.q0)
    assert experiment_world.distance(experiment_cell.q0) > 0.05
    # shoulder forward, elbow bent down: the wrist goes into the table
    q = np.radians([90, 45, 90, 0, 0, 0])
    assert experiment_world.collides(q) and experiment_world.distance(q) < 0


def test_batched_queries_match(experiment_world: CollisionWorld, rng: np.random.Generator) -> None:
    robot = experiment_world.robot
    Q = rng.uniform(robot.lower, robot.upper, size=(40, 6))
    d = experiment_world.distance(Q)
    c = experiment_world.collides(Q)
    assert d.shape == (40,) and c.dtype == bool
    for i, q in enumerate(Q):
        assert d[i] == experiment_world.distance(q)
        assert c[i] == experiment_world.collides(q)
        assert c[i] == (d[i] <= 0)


def test_self_collision_option(experiment_cell, rng: np.random.Generator) -> None:
    free = CollisionWorld.from_cell(experiment_cell)
    selfw = CollisionWorld(free.robot, free.obstacles, self_collision=True)
    hits = [selfw.collides(x) for x in rng.uniform(free.robot.lower, free.robot.upper, size=(300, 6))]
    assert any(hits)
    for x in rng.uniform(free.robot.lower, free.robot.upper, size=(50, 6)):
        assert selfw.distance(x) <= free.distance(x) + 1e-12
    ignored = CollisionWorld(free.robot, free.obstacles, self_collision=True, ignore_pairs=[["link2", "gripper"]])
    assert len(ignored._self_pairs) < len(selfw._self_pairs)


def _capsule_box_truth(T: np.ndarray, r: float, length: float, box_T: np.ndarray, size: np.ndarray) -> float:
    """Exact capsule-box distance: the segment-to-box distance is convex along the segment."""
    from scipy.optimize import minimize_scalar

    h = size / 2.0

    def seg(t: float) -> float:
        p = T[:3, 3] + t * T[:3, 2]
        local = (p - box_T[:3, 3]) @ box_T[:3, :3]
        return float(np.linalg.norm(np.maximum(np.abs(local) - h, 0.0)))

    half = length / 2.0
    res = minimize_scalar(seg, bounds=(-half, half), method="bounded", options={"xatol": 1e-12})
    return min(res.fun, seg(-half), seg(half)) - r


def test_fcl_capsule_box_is_accurate_robot_first(rng: np.random.Generator) -> None:
    """The order the world calls FCL in is accurate to its distance tolerance; the other is not."""
    import fcl
    from scipy.spatial.transform import Rotation

    from planner.collision import DISTANCE_TOLERANCE

    req = fcl.DistanceRequest(enable_signed_distance=True)
    worst_first, worst_second, tried = 0.0, 0.0, 0
    for i in range(1500):
        size = rng.uniform(0.02, 0.4, 3)
        box_T = make_transform(Rotation.random(random_state=i).as_matrix() if i % 2 else np.eye(3), [0, 0, 0])
        r, length = rng.uniform(0.01, 0.08), rng.uniform(0.0, 0.35)
        T = make_transform(Rotation.random(random_state=5000 + i).as_matrix() if i % 3 else np.eye(3), rng.uniform(-0.4, 0.4, 3))
        truth = _capsule_box_truth(T, r, length, box_T, size)
        if truth <= 1e-3:
            continue
        cap = fcl.CollisionObject(fcl.Capsule(r, length), fcl.Transform(T[:3, :3], T[:3, 3]))
        box = fcl.CollisionObject(fcl.Box(*size), fcl.Transform(box_T[:3, :3], box_T[:3, 3]))
        worst_first = max(worst_first, fcl.distance(cap, box, req, fcl.DistanceResult()) - truth)
        worst_second = max(worst_second, fcl.distance(box, cap, req, fcl.DistanceResult()) - truth)
        tried += 1
    print(f"capsule-box: {tried} pairs, worst over-estimate capsule-first {worst_first:.2e} m, box-first {worst_second:.2e} m")
    assert tried > 1000 and worst_first <= DISTANCE_TOLERANCE


def test_world_matches_exhaustive_fcl(experiment_world: CollisionWorld, rng: np.random.Generator) -> None:
    """The pruned broad phase gives FCL's minimum over all pairs, and the same collisions."""
    import fcl

    w = experiment_world
    req = fcl.DistanceRequest(enable_signed_distance=True)
    robot = w.robot
    for q in rng.uniform(robot.lower, robot.upper, size=(300, robot.dof)):
        poses = w.shape_poses(q)
        full = np.full(robot.dof, np.inf)
        for s, bs in enumerate(w.shapes):
            w._pose_one(s, poses[s])
            for ob in w._obstacle_objs:
                full[bs.body] = min(full[bs.body], fcl.distance(w._objs[s], ob, req, fcl.DistanceResult()))
        got = w.body_distances(q)
        apart = full > 0
        np.testing.assert_allclose(got[apart], full[apart], atol=1e-12)
        assert np.all(got[~apart] <= 0)
        assert w.collides(q) == w.collides(q, exhaustive=True) == bool((full <= 0).any())
        lb = w.lower_bounds(poses)
        for s in range(len(w.shapes)):
            for o, ob in enumerate(w._obstacle_objs):
                d = fcl.distance(w._objs[s], ob, req, fcl.DistanceResult())
                assert lb[s, o] <= max(d, 0.0) + 1e-9


def _round_world(experiment_cell, rng: np.random.Generator) -> CollisionWorld:
    """The paper robot among random spheres, capsules and cylinders (distances in closed form
    or, for cylinders, FCL when apart) near its workspace."""
    from scipy.spatial.transform import Rotation

    obstacles = []
    for i in range(12):
        kind = ("sphere", "capsule", "cylinder")[i % 3]
        size = (rng.uniform(0.02, 0.2),) if kind == "sphere" else (rng.uniform(0.02, 0.15), rng.uniform(0.05, 0.5))
        T = make_transform(Rotation.random(random_state=int(rng.integers(1 << 30))).as_matrix(), rng.uniform([-0.8, -0.8, 0.0], [0.8, 0.8, 1.2]))
        obstacles.append(Shape(kind, size, T, f"{kind}_{i}"))
    return CollisionWorld(Robot.from_cell(experiment_cell), obstacles)


def _point_segment(P: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    d = b - a
    t = np.clip(((P - a) @ d) / max(float(d @ d), 1e-300), 0.0, 1.0)
    return np.linalg.norm(P - (a + t[:, None] * d), axis=1)


def test_round_obstacles_match_an_independent_truth(experiment_cell, rng: np.random.Generator) -> None:
    """Sphere and capsule obstacles are computed in closed form (FCL's penetration solver spins on
    nested curved shapes). Independent truth: the robot shape's core segment sampled at 4001
    points, each point's exact distance to the obstacle's core, minus both radii; the sampled
    minimum is above the truth by at most half the spacing. Where FCL's collision test says a
    pair touches, the distance is <= 0; where apart, FCL's own distance is at most 0.5 mm off."""
    import fcl

    from planner.collision import _core

    w = _round_world(experiment_cell, rng)
    req, creq = fcl.DistanceRequest(enable_signed_distance=True), fcl.CollisionRequest()
    robot = w.robot
    t = np.linspace(0.0, 1.0, 4001)[:, None]
    n_apart = n_touch = 0
    for q in rng.uniform(robot.lower, robot.upper, size=(60, robot.dof)):
        poses = w.shape_poses(q)
        for s, bs in enumerate(w.shapes):
            w._pose_one(s, poses[s])
            a, b, r = _core(bs.shape, poses[s])
            P = a + t * (b - a)
            for o, ob in enumerate(w._obstacle_objs):
                got = w._pair_distance(s, o, poses[s])
                touch = fcl.collide(w._objs[s], ob, creq, fcl.CollisionResult())
                if touch:
                    n_touch += 1
                    assert got <= 1e-6, (bs.link, w.obstacles[o].name, got)
                if w.obstacles[o].kind == "cylinder":
                    continue
                oa, ob_, orad = w._ob_core[o]
                sampled = float(_point_segment(P, oa, ob_).min()) - r - orad
                if sampled > 0:
                    spacing = float(np.linalg.norm(b - a)) / 4000
                    assert sampled - spacing / 2 - 1e-12 <= got <= sampled + 1e-12, (bs.link, w.obstacles[o].name, got, sampled)
                if not touch:
                    n_apart += 1
                    assert abs(got - fcl.distance(w._objs[s], ob, req, fcl.DistanceResult())) < 5e-4
    assert n_apart > 500 and n_touch > 5, (n_apart, n_touch)


def test_round_penetration_depth_is_exact_for_spheres(tmp_path: Path) -> None:
    robot = one_link(tmp_path, '<sphere radius="0.1"/>', x=0.5)
    for x, expected in ((0.5, -0.4), (0.6, -0.3), (1.0, 0.1), (0.5 + 0.35, -0.05)):
        w = CollisionWorld(robot, [Shape("sphere", (0.3,), make_transform(None, [x, 0.0, 0.0]), "ball")])
        assert w.distance(np.zeros(1)) == pytest.approx(expected, abs=1e-12)


NESTED = """
import numpy as np
from planner.collision import CollisionWorld
from planner.robot import Robot
from planner.cell import load_cell
from planner.shapes import Shape
from planner.transforms import make_transform
cell = load_cell("paper-experiment")
robot = Robot.from_cell(cell)
rng = np.random.default_rng(0)
for kind, size in (("sphere", (1.0,)), ("capsule", (0.5, 0.5)), ("capsule", (10.0, 10.0)), ("cylinder", (1.07, 2.42)), ("cylinder", (10.0, 10.0)), ("sphere", (10.0,))):
    w = CollisionWorld(robot, [Shape(kind, size, np.eye(4), "nest")])
    for q in [cell.q0, np.zeros(robot.dof), *rng.uniform(robot.lower, robot.upper, (20, robot.dof))]:
        assert w.distance(q) < 0 and w.collides(q)
print("ok")
"""


def test_nested_curved_obstacles_do_not_spin() -> None:
    """FCL's signed distance ran for seconds to forever for a robot capsule coaxial with a capsule
    obstacle, or inside a sphere or cylinder centred on the base: the world answers (checked in
    a subprocess with a generous timeout, so a regression fails instead of hanging the suite)."""
    import os
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", NESTED], capture_output=True, text=True, timeout=300, env={**os.environ})
    assert out.returncode == 0 and "ok" in out.stdout, out.stderr[-2000:]
