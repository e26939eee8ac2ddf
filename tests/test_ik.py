from __future__ import annotations

import time
import tomllib
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from planner.cell import Cell, load_cell, parse_cell
from planner.collision import CollisionWorld
from planner.ik import ORIENTATION_TOL, POSITION_TOL, goal_configuration, pose_error, rotation_vector, solve_ik
from planner.robot import Robot
from planner.transforms import Array, inv_transform, make_transform, rot_x


def _errors(A: Array, B: Array) -> tuple[float, float]:
    """Position distance and rotation angle between two poses, computed independently of planner.ik."""
    angle = Rotation.from_matrix(A[:3, :3] @ B[:3, :3].T).magnitude()
    return float(np.linalg.norm(A[:3, 3] - B[:3, 3])), float(angle)


def _assert_at(A: Array, B: Array) -> None:
    dp, da = _errors(A, B)
    assert dp <= POSITION_TOL * (1 + 1e-9), dp
    assert da <= ORIENTATION_TOL * (1 + 1e-9), da


@pytest.fixture(scope="module")
def robot(experiment_world: CollisionWorld) -> Robot:
    return experiment_world.robot


@pytest.fixture(scope="module")
def eTc(experiment_cell: Cell) -> Array:
    return inv_transform(experiment_cell.camera.mount.matrix())


@pytest.fixture(scope="module")
def free_configs(robot: Robot, experiment_world: CollisionWorld) -> Array:
    rng = np.random.default_rng(2024)
    out: list[Array] = []
    while len(out) < 30:
        q = rng.uniform(robot.lower, robot.upper)
        if experiment_world.distance(q) > experiment_world.margin:
            out.append(q)
    return np.array(out)


def _cell_with_desired(desired: dict, name: str) -> Cell:
    path = Path(str(load_cell("paper-experiment").source))
    data = tomllib.loads(path.read_text(encoding="utf-8"))
    data["desired"] = desired
    data["name"] = name
    data["robot"]["urdf"] = str(load_cell("paper-experiment").urdf_path())
    return parse_cell(data, f"<{name}>", base_dir=path.parent)


# ----------------------------------------------------------------- pose error
def test_rotation_vector_matches_scipy_including_near_pi() -> None:
    rng = np.random.default_rng(0)
    axes = rng.normal(size=(600, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    ends = np.logspace(-10, -0.3, 200)
    angles = np.concatenate([ends, rng.uniform(0, np.pi, 200), np.pi - ends])
    rv = axes * angles[:, None]
    got = rotation_vector(Rotation.from_rotvec(rv).as_matrix())
    off = (Rotation.from_rotvec(got) * Rotation.from_rotvec(rv).inv()).magnitude()
    assert off.max() < 1e-9
    assert np.allclose(np.linalg.norm(got, axis=1), angles, atol=1e-9)


def test_pose_error_is_position_difference_and_rotation_vector(robot: Robot) -> None:
    rng = np.random.default_rng(1)
    A, B = robot.fk(rng.uniform(robot.lower, robot.upper, (2, robot.dof)))
    e = pose_error(A, B)
    assert np.allclose(e[:3], A[:3, 3] - B[:3, 3])
    assert np.allclose(Rotation.from_rotvec(e[3:]).as_matrix() @ B[:3, :3], A[:3, :3], atol=1e-12)
    assert np.allclose(pose_error(A, B[None])[0], e)


# ----------------------------------------------------------------- round trips
def test_round_trip_tip(robot: Robot, free_configs: Array) -> None:
    for q in free_configs:
        T = robot.fk(q)
        res = solve_ik(robot, T)
        assert res.ok, (np.degrees(q), res)
        assert res.position_error <= POSITION_TOL and res.orientation_error <= ORIENTATION_TOL
        for s in res.solutions:
            _assert_at(robot.fk(s), T)
            assert robot.within_limits(s)
        assert res.q is not None and np.array_equal(res.q, res.solutions[0])


def test_round_trip_camera_offset(robot: Robot, free_configs: Array, eTc: Array) -> None:
    for q in free_configs:
        T = robot.fk(q) @ eTc
        res = solve_ik(robot, T, offset=eTc)
        assert res.ok, (np.degrees(q), res)
        for s in res.solutions:
            _assert_at(robot.fk(s) @ eTc, T)
            _assert_at(robot.pose_and_jacobian(s, offset=eTc)[0], T)
            assert robot.within_limits(s)


def test_round_trip_with_world_is_collision_free(
    robot: Robot, free_configs: Array, eTc: Array, experiment_world: CollisionWorld
) -> None:
    for q in free_configs:
        T = robot.fk(q) @ eTc
        res = solve_ik(robot, T, offset=eTc, world=experiment_world)
        assert res.ok, (np.degrees(q), res)
        assert res.clearance > experiment_world.margin
        for s in res.solutions:
            assert experiment_world.distance(s) > experiment_world.margin
            assert robot.within_limits(s)
            _assert_at(robot.fk(s) @ eTc, T)


def test_solutions_are_distinct_and_sorted_by_distance_to_prefer(robot: Robot, free_configs: Array) -> None:
    q = free_configs[0]
    prefer = free_configs[1]
    res = solve_ik(robot, robot.fk(q), prefer=prefer)
    assert res.ok
    d = [np.linalg.norm(s - prefer) for s in res.solutions]
    assert d == sorted(d)
    for i in range(len(res.solutions)):
        for j in range(i):
            assert np.max(np.abs(res.solutions[i] - res.solutions[j])) > 1e-2


def test_initial_seed_at_a_solution_is_kept(robot: Robot, free_configs: Array) -> None:
    q = free_configs[3]
    res = solve_ik(robot, robot.fk(q), seeds=0, initial=[q])
    assert res.ok and res.tried == 1
    assert np.allclose(res.q, q, atol=1e-6)


def test_unreachable_pose_fails_quickly_with_errors(robot: Robot, experiment_cell: Cell) -> None:
    T = robot.fk(experiment_cell.q0)
    T[:3, 3] += [2.0, 0.0, 0.0]
    t0 = time.perf_counter()
    res = solve_ik(robot, T)
    elapsed = time.perf_counter() - t0
    assert not res.ok and res.q is None and res.solutions == []
    assert res.tried == 32 and res.converged == 0
    assert 1.0 < res.position_error < np.inf
    assert np.isfinite(res.orientation_error)
    assert elapsed < 1.0


def test_pose_inside_an_obstacle_is_reached_but_rejected(robot: Robot, experiment_world: CollisionWorld) -> None:
    T = make_transform(rot_x(np.pi), [0.0, 0.45, 0.09])  # flange inside the table, tool pointing down
    free = solve_ik(robot, T)
    assert free.ok
    res = solve_ik(robot, T, world=experiment_world)
    assert not res.ok and res.solutions == []
    assert res.converged == len(free.solutions)
    assert res.clearance <= experiment_world.margin
    assert res.position_error <= POSITION_TOL and res.orientation_error <= ORIENTATION_TOL


def test_deterministic_for_a_given_seed(robot: Robot, free_configs: Array, eTc: Array) -> None:
    T = robot.fk(free_configs[5]) @ eTc
    a = solve_ik(robot, T, offset=eTc, rng=7)
    b = solve_ik(robot, T, offset=eTc, rng=7)
    assert a.ok and b.ok
    assert np.array_equal(a.q, b.q)
    assert len(a.solutions) == len(b.solutions)
    assert all(np.array_equal(x, y) for x, y in zip(a.solutions, b.solutions))
    assert (a.position_error, a.orientation_error, a.tried) == (b.position_error, b.orientation_error, b.tried)


# ----------------------------------------------------------------- goal configuration
@pytest.mark.parametrize("name", ["paper-experiment", "paper-simulation"])
def test_goal_configuration_bundled_cells(name: str) -> None:
    cell = load_cell(name)
    robot = Robot.from_cell(cell)
    world = CollisionWorld.from_cell(cell, robot)
    res = goal_configuration(cell, robot, world)
    assert res.ok and res.q is not None
    assert robot.within_limits(res.q)
    assert not world.collides(res.q)
    assert world.distance(res.q) > world.margin
    bTc_goal = cell.target.estimate.matrix() @ cell.desired.camera_pose.matrix()  # type: ignore[union-attr]
    eTc = inv_transform(cell.camera.mount.matrix())
    _assert_at(robot.fk(res.q) @ eTc, bTc_goal)
    # the goal is the valid solution nearest the start
    assert np.linalg.norm(res.q - cell.q0) == min(np.linalg.norm(s - cell.q0) for s in res.solutions)
    # the defaults build the same robot and world
    again = goal_configuration(cell)
    assert np.array_equal(again.q, res.q)


def test_goal_configuration_needs_a_desired_camera_pose() -> None:
    features = [[500.0 + 10 * i, 380.0 + 5 * i] for i in range(10)]
    cell = _cell_with_desired({"features": features}, "features-only")
    with pytest.raises(ValueError, match="features-only.*desired.features.*elsewhere"):
        goal_configuration(cell)


def test_goal_configuration_unreachable_names_cell_and_seeds() -> None:
    cell = _cell_with_desired({"camera_pose": {"xyz": [0.0, 0.0, 2.0], "rot": "Rx(180)"}}, "far-goal")
    with pytest.raises(ValueError, match=r"far-goal.*tried 33 seeds.*position error") as err:
        goal_configuration(cell)
    assert "orientation error" in str(err.value)
