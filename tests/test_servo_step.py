"""The MPC servo step obeys the safety invariant, step after step, near obstacles and limits."""

from __future__ import annotations

import numpy as np
import pytest

from ground_truth import dense_segment

from controller.mpc_servo import MpcServo, kept_fraction
from controller.task import ServoTask
from planner.cell import load_cell
from planner.dcc import Dcc


@pytest.fixture(scope="module")
def task() -> ServoTask:
    return ServoTask.from_cell(load_cell("paper-experiment"))


def _check_invariant(task: ServoTask, dcc: Dcc, q: np.ndarray, r) -> None:  # noqa: ANN001
    robot = task.robot
    if r.stopped:
        assert np.all(r.qdot == 0) and r.reason
        return
    assert np.all(np.abs(r.qdot) <= robot.velocity_limit * (1 + 1e-9))
    q1 = r.q_ref
    np.testing.assert_allclose(q1, q + task.dt * r.qdot, atol=1e-12)
    assert np.all(q1 >= robot.lower) and np.all(q1 <= robot.upper)
    assert not task.world.collides(dense_segment(dcc, q, q1)).any(), "commanded segment collides"
    assert task.world.distance(q1) > task.world.margin - 1e-3
    uv = task.model.features(q1)
    umin, umax, vmin, vmax = task.camera.bounds
    assert np.all((uv[:, 0] >= umin) & (uv[:, 0] <= umax) & (uv[:, 1] >= vmin) & (uv[:, 1] <= vmax))


def test_converges_on_the_model(task: ServoTask) -> None:
    ctrl = MpcServo(task)
    dcc = Dcc(task.world)
    q = task.cell.q0.copy()
    for _ in range(800):
        r = ctrl.step(q, task.model.features(q))
        _check_invariant(task, dcc, q, r)
        if r.stopped:
            break
        q = r.q_ref
    assert r.status == "converged" and r.error_px < task.cell.mpc.converged_px


def test_invariant_from_hard_starts(task: ServoTask, rng: np.random.Generator) -> None:
    """Starts near obstacles and at joint limits; hundreds of steps, every one checked."""
    dcc = Dcc(task.world)
    robot = task.robot
    starts = []
    base = task.cell.q0
    while len(starts) < 6:
        q = base + rng.normal(0, 0.25, 6)
        q = np.clip(q, robot.lower, robot.upper)
        d = task.world.distance(q)
        uv = task.model.features(q)
        ok = np.all((uv > 30) & (uv < [990, 740])) and np.all(task.model.depths(q) > 0.05)
        if ok and task.world.margin < d < 0.06:
            starts.append(q)
    q_lim = base.copy()
    q_lim[4] = robot.lower[4] + 0.3
    starts.append(q_lim)
    steps = stops = 0
    for q in starts:
        ctrl = MpcServo(task)
        for _ in range(60):
            r = ctrl.step(q, task.model.features(q))
            _check_invariant(task, dcc, q, r)
            steps += 1
            if r.stopped:
                stops += 1
                break
            q = r.q_ref
    print(f"servo invariant: {steps} steps from {len(starts)} hard starts, {stops} stops, 0 violations")
    assert steps > 200


def test_stops_with_reasons(task: ServoTask) -> None:
    ctrl = MpcServo(task)
    q = task.cell.q0
    f = task.model.features(q)
    lost = np.full_like(f, np.nan)
    lost[:2] = f[:2]
    assert ctrl.step(q, lost).reason == "lost_features"
    far = q.copy()
    far[1] = task.robot.upper[1] + 0.1
    assert ctrl.step(far, f).reason == "out_of_limits"
    done = ctrl.step(q, task.desired)
    assert done.status == "converged" and np.all(done.qdot == 0)
    inside = np.radians([90, 60, 60, 0, 0, 0])  # in the table: no certified box
    r = ctrl.step(inside, task.model.features(inside))
    assert r.stopped and r.reason in ("no_region", "not_certified", "infeasible")


def test_kept_fraction() -> None:
    q, end = np.zeros(2), np.array([2.0, 1.0])
    assert kept_fraction(q, end, np.array([-1, -1]), np.array([1, 1])) == pytest.approx(0.5)
    assert kept_fraction(q, end, np.array([-1, -1]), np.array([3, 3])) == 1.0


def test_obstacle_across_the_path_is_respected(task: ServoTask) -> None:
    """Put a box where the free run's gripper goes: the servo must work inside certified
    boxes (not just the certified path), never touch it, and keep the invariant."""
    import tomllib
    from importlib import resources

    from planner.cell import parse_cell

    free = MpcServo(task)
    q = task.cell.q0.copy()
    for _ in range(12):
        q = free.step(q, task.model.features(q)).q_ref
    tool = task.robot.frame(q, "tool")[:3, 3]
    data = tomllib.loads(resources.files("planner.cells").joinpath("paper_experiment.toml").read_text())
    data["obstacles"].append({"name": "intruder", "shape": "box", "size": [0.06, 0.06, 0.06], "pose": {"xyz": (tool + [0.0, 0.0, -0.08]).tolist(), "rot": ""}})
    cell = parse_cell(data, "intruder cell")
    blocked = ServoTask.from_cell(cell)
    assert blocked.world.distance(blocked.cell.q0) > 0.02
    ctrl = MpcServo(blocked)
    dcc = Dcc(blocked.world)
    q = blocked.cell.q0.copy()
    sources: dict[str, int] = {}
    for _ in range(150):
        r = ctrl.step(q, blocked.model.features(q))
        _check_invariant(blocked, dcc, q, r)
        sources[r.region_source or r.reason] = sources.get(r.region_source or r.reason, 0) + 1
        if r.stopped:
            break
        q = r.q_ref
    print("region sources used:", sources)
    assert set(sources) - {"certified-path"}, "the boxes were never needed"
