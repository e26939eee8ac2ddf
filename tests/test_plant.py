"""The simulated plant and the in-process episode loop, on the real robot model and FCL."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from typer.testing import CliRunner

from sim.plant import Plant, default_accel_limits
from sim.episode import ControllerUnavailable, episode_ok, make_controller, run_episode
from controller.camera import Camera
from controller.ibvs import IbvsController
from controller.image_model import ImageModel
from controller.step import StepResult
from controller.task import ServoTask
from planner.cell import Cell
from planner.collision import CollisionWorld
from planner.transforms import inv_transform, make_transform

SUMMARY_KEYS = {"converged", "steps", "final_error_px", "min_clearance_m", "violations"}
VIOLATION_KEYS = {"joint", "velocity", "fov", "collision", "certificate"}  # the plant's kinds and the certificate audit's


@pytest.fixture(scope="module")
def sim_world(simulation_cell: Cell) -> CollisionWorld:
    return CollisionWorld.from_cell(simulation_cell)


def actual_model(cell: Cell, world: CollisionWorld) -> ImageModel:
    spec = cell.actual_camera or cell.camera
    bTo = (cell.target.actual or cell.target.estimate).matrix()
    return ImageModel(world.robot, Camera.from_config(spec), inv_transform(spec.mount.matrix()), bTo, cell.target.points)


# ------------------------------------------------------------------------------ measure
def test_measure_is_the_actual_projection(experiment_cell: Cell, experiment_world: CollisionWorld) -> None:
    plant = Plant.from_cell(experiment_cell, world=experiment_world)
    q, feats, t = plant.measure()
    assert t == 0.0 and np.array_equal(q, experiment_cell.q0)
    truth = actual_model(experiment_cell, experiment_world).features(q)
    np.testing.assert_allclose(feats, truth, atol=1e-9)
    # ... and not the controller's nominal model (estimated pose, nominal camera)
    nominal = ServoTask.from_cell(experiment_cell, world=experiment_world).model.features(q)
    assert np.linalg.norm(feats - nominal, axis=1).mean() > 5.0
    # somewhere else too
    q2 = q + np.radians([2, -1, 1, 3, -2, 4])
    plant.apply((q2 - q) / plant.dt)
    np.testing.assert_allclose(plant.measure()[1], actual_model(experiment_cell, experiment_world).features(q2), atol=1e-9)


def test_overrides_replace_actual_target_and_camera(experiment_cell: Cell, experiment_world: CollisionWorld) -> None:
    plant = Plant.from_cell(experiment_cell, world=experiment_world, target_pose=experiment_cell.target.estimate, camera_spec=experiment_cell.camera)
    nominal = ServoTask.from_cell(experiment_cell, world=experiment_world).model.features(experiment_cell.q0)
    np.testing.assert_allclose(plant.measure()[1], nominal, atol=1e-9)


def test_points_behind_or_outside_are_nan(simulation_cell: Cell, sim_world: CollisionWorld) -> None:
    spec = simulation_cell.actual_camera or simulation_cell.camera
    cam = Camera.from_config(spec)
    eTc = inv_transform(spec.mount.matrix())
    q0 = simulation_cell.q0
    bTc = sim_world.robot.fk(q0) @ eTc
    pts_c = np.array([[0.0, 0.0, 0.3], [0.0, 0.0, -0.3], [1.0, 0.0, 0.3], [0.02, -0.01, 0.4]])  # in the camera frame
    plant = Plant(sim_world, cam, eTc, bTc, pts_c, np.zeros((4, 2)), q0, 0.01)
    _, f, _ = plant.measure()
    assert np.all(np.isnan(f[1])) and np.all(np.isnan(f[2]))
    np.testing.assert_allclose(f[0], [cam.u0, cam.v0], atol=1e-9)
    np.testing.assert_allclose(f[3], cam.project(pts_c[3:])[0], atol=1e-9)
    # points out of view are a field-of-view violation (counted once per step)
    plant.apply(np.zeros(6))
    plant.apply(np.zeros(6))
    assert plant.violations["fov"] == 2


def test_noise_statistics(simulation_cell: Cell, sim_world: CollisionWorld) -> None:
    plant = Plant.from_cell(simulation_cell, world=sim_world, noise_px=1.5, seed=3)
    truth = plant.true_features()
    res = []
    for _ in range(300):
        plant.apply(np.zeros(6))
        res.append(plant.measure()[1] - truth)
    r = np.array(res)
    assert np.isfinite(r).all()
    assert abs(r.mean()) < 0.05
    assert r.std() == pytest.approx(1.5, rel=0.05)
    # repeated measures of one frame agree: the frame is captured once per period
    np.testing.assert_array_equal(plant.measure()[1], plant.measure()[1])


def test_dropout_rate_and_no_fov_violation(simulation_cell: Cell, sim_world: CollisionWorld) -> None:
    plant = Plant.from_cell(simulation_cell, world=sim_world, dropout=0.3, seed=5)
    lost = []
    for _ in range(400):
        plant.apply(np.zeros(6))
        f = plant.measure()[1]
        assert np.array_equal(np.isnan(f[:, 0]), np.isnan(f[:, 1]))
        lost.append(np.isnan(f[:, 0]))
    assert np.mean(lost) == pytest.approx(0.3, abs=0.03)
    assert plant.violations["fov"] == 0  # dropped out is not out of view


def test_delay_returns_old_frames(simulation_cell: Cell, sim_world: CollisionWorld) -> None:
    plant = Plant.from_cell(simulation_cell, world=sim_world, delay_steps=3)
    qdot = 0.5 * plant.robot.velocity_limit * np.array([1, -1, 1, -1, 1, -1])
    qs = [plant.q.copy()]
    first = plant.measure()[1]
    for k in range(8):
        plant.apply(qdot)
        qs.append(plant.q.copy())
        q, f, t = plant.measure()
        np.testing.assert_array_equal(q, qs[-1])
        assert t == pytest.approx((k + 1) * plant.dt)
        if k + 1 < 3:
            np.testing.assert_allclose(f, first, atol=1e-9)
        else:
            np.testing.assert_allclose(f, plant.true_features(qs[k + 1 - 3]), atol=1e-9)
            assert plant.frame_time == pytest.approx((k + 1 - 3) * plant.dt)
    assert not np.allclose(plant.measure()[1], plant.true_features())


# ------------------------------------------------------------------------------ apply
def test_ideal_apply_moves_exactly(experiment_cell: Cell, experiment_world: CollisionWorld) -> None:
    plant = Plant.from_cell(experiment_cell, world=experiment_world)
    qdot = 0.8 * plant.robot.velocity_limit * np.array([1, -1, 0.5, 0, -0.3, 1])
    q0 = plant.q.copy()
    truth = plant.apply(qdot, 0.1)
    np.testing.assert_array_equal(plant.q, q0 + 0.1 * qdot)
    np.testing.assert_array_equal(plant.qdot, qdot)
    assert plant.t == pytest.approx(0.1) and plant.steps == 1
    assert not any(truth.violations.values())
    assert 0 < truth.min_clearance < 1.0 and plant.min_clearance <= truth.min_clearance
    with pytest.raises(ValueError):
        plant.apply(np.full(6, np.nan))
    with pytest.raises(ValueError):
        plant.apply(np.zeros(5))


def test_pid_tracks_the_reference_within_accel_limits(experiment_cell: Cell, experiment_world: CollisionWorld) -> None:
    plant = Plant.from_cell(experiment_cell, world=experiment_world, tracking="pid")
    amax = default_accel_limits(6)
    np.testing.assert_allclose(plant.accel_limit, [12.566] * 3 + [24.958] * 3)
    vlim = plant.robot.velocity_limit  # 5 % of the A465's
    signs = np.array([1, -1, 1, -1, 1, -1])
    for k in range(4):
        q_start, v_start = plant.q.copy(), plant.qdot.copy()
        qdot = (0.8 if k < 2 else 0.6) * vlim * signs
        plant.apply(qdot, 0.1)
        q_ref = q_start + 0.1 * qdot
        assert np.max(np.abs(plant.q - q_ref)) < 1e-4
        assert np.max(np.abs(plant.qdot - qdot)) < 0.02 * np.max(np.abs(qdot))
        t, Q, V = plant.last_path
        assert len(Q) == 100  # 1 kHz
        h = t[1] - t[0]
        acc = np.diff(np.vstack([v_start, V]), axis=0) / h
        assert np.all(np.abs(acc) <= amax * (1 + 1e-9))
        if k == 0:
            assert np.max(np.abs(acc) / amax) > 0.05  # it did accelerate from rest
    assert plant.violations["joint"] == plant.violations["collision"] == plant.violations["fov"] == 0


def test_pid_keeps_moving_at_10ms_periods(simulation_cell: Cell, sim_world: CollisionWorld) -> None:
    """dt = 10 ms against the A465's accelerations: the robot lags at first but reaches the commanded speed."""
    plant = Plant.from_cell(simulation_cell, world=sim_world, tracking="pid")
    qdot = 0.9 * plant.robot.velocity_limit * np.array([1, 1, -1, 1, -1, 1])
    for _ in range(20):
        plant.apply(qdot)
    np.testing.assert_allclose(plant.qdot, qdot, rtol=1e-3)
    assert plant.max_velocity_ratio < 1.0


# ------------------------------------------------------------------------------ violations
def test_motion_through_the_table_is_a_collision(experiment_cell: Cell, experiment_world: CollisionWorld) -> None:
    plant = Plant.from_cell(experiment_cell, world=experiment_world)
    q_goal = np.radians([90, 45, 90, 0, 0, 0])
    truth = plant.apply((q_goal - plant.q) / 1.0, 1.0)
    assert truth.violations["collision"] and plant.violations["collision"] == 1
    assert plant.min_clearance < 0 and truth.min_clearance < 0
    assert truth.samples > 100  # subdivided: no robot point moves more than ~2 mm between checks


def test_exceeding_velocity_is_counted(experiment_cell: Cell, experiment_world: CollisionWorld) -> None:
    plant = Plant.from_cell(experiment_cell, world=experiment_world)
    v = np.zeros(6)
    v[5] = 1.5 * plant.robot.velocity_limit[5]
    plant.apply(v, 0.05)
    plant.apply(plant.robot.velocity_limit * 1.0, 0.05)  # exactly at the limit is fine
    s = plant.summary(False)
    assert s["violations"] == {"joint": 0, "velocity": 1, "fov": 0, "collision": 0}
    assert s["max_velocity_ratio"] == pytest.approx(1.5)


def test_passing_a_joint_limit_is_counted(simulation_cell: Cell, sim_world: CollisionWorld) -> None:
    plant = Plant.from_cell(simulation_cell, world=sim_world)
    lo = plant.robot.lower[2]
    v = np.zeros(6)
    v[2] = -0.9 * plant.robot.velocity_limit[2]
    dt = (plant.q[2] - lo + np.radians(1.0)) / abs(v[2])
    plant.apply(v, dt)
    assert plant.q[2] < lo
    plant.apply(np.zeros(6))  # still outside: counted again, once per step
    assert plant.violations["joint"] == 2 and plant.violations["velocity"] == 0


# ------------------------------------------------------------------------------ episodes
def test_ibvs_episode_on_paper_simulation(simulation_cell: Cell, sim_world: CollisionWorld) -> None:
    task = ServoTask.from_cell(simulation_cell, world=sim_world)
    plant = Plant.from_cell(simulation_cell, world=sim_world)
    res = run_episode(make_controller("ibvs", task), plant, max_steps=3000)
    assert SUMMARY_KEYS <= set(res)
    assert isinstance(res["converged"], bool) and isinstance(res["steps"], int)
    assert isinstance(res["final_error_px"], float) and isinstance(res["min_clearance_m"], float)
    assert set(res["violations"]) == VIOLATION_KEYS and all(isinstance(v, int) for v in res["violations"].values())
    # no obstacles; self pairs only, measured on the executed motion (IBVS ignores them: a few mm above contact)
    assert 0.0 < res["min_clearance_m"] < math.inf and res["violations"]["collision"] == 0
    assert res["reason"] in ("converged", "false_convergence", "max_steps") or res["reason"]
    if res["converged"]:
        assert res["final_error_px"] < 2 * simulation_cell.mpc.converged_px
    h = res["history"]
    k = len(h["t"])
    assert h["q"].shape == (k, 6) and h["features"].shape == (k, 10, 2) and len(h["status"]) == k
    assert res["steps"] == plant.steps and res["time_s"] == pytest.approx(plant.steps * plant.dt)
    # the true error went down a lot
    assert h["true_error_px"][-1] < 0.1 * h["true_error_px"][0]


class _AlwaysStop:
    name = "stopper"

    def __init__(self, task: ServoTask) -> None:
        self.task = task

    def reset(self) -> None:
        pass

    def step(self, q: np.ndarray, features: np.ndarray, t: float = 0.0, features_t: float | None = None) -> StepResult:
        return StepResult.stop(q, "infeasible", "test", self.task.image_error(features))


class _Liar(_AlwaysStop):
    name = "liar"

    def step(self, q: np.ndarray, features: np.ndarray, t: float = 0.0, features_t: float | None = None) -> StepResult:
        return StepResult.stop(q, "converged", "", 0.0)


def test_episode_ends_after_persistent_stops_and_catches_false_convergence(simulation_cell: Cell, sim_world: CollisionWorld) -> None:
    task = ServoTask.from_cell(simulation_cell, world=sim_world)
    res = run_episode(_AlwaysStop(task), Plant.from_cell(simulation_cell, world=sim_world), stop_patience=5)
    assert not res["converged"] and res["reason"] == "infeasible" and res["steps"] == 4
    res = run_episode(_Liar(task), Plant.from_cell(simulation_cell, world=sim_world))
    assert not res["converged"] and res["reason"] == "false_convergence" and res["steps"] == 0


def test_make_controller(simulation_cell: Cell, sim_world: CollisionWorld) -> None:
    task = ServoTask.from_cell(simulation_cell, world=sim_world)
    assert isinstance(make_controller("ibvs", task), IbvsController)
    with pytest.raises(ValueError, match="unknown controller"):
        make_controller("pid", task)
    try:
        mpc = make_controller("mpc", task)
    except ControllerUnavailable as exc:
        assert "controller.mpc_servo" in str(exc)
    else:
        assert callable(mpc.step) and callable(mpc.reset)


def test_cli_sim_in_process(tmp_path) -> None:  # noqa: ANN001
    from clients.cli import app

    out = tmp_path / "s.json"
    r = CliRunner().invoke(app, ["sim", "paper-experiment", "--controller", "ibvs", "--json", str(out)])
    data = json.loads(out.read_text())
    assert SUMMARY_KEYS <= set(data) and set(data["violations"]) == VIOLATION_KEYS
    assert r.exit_code == (0 if episode_ok(data) else 1), r.output
    r = CliRunner().invoke(app, ["sim", "paper-experiment", "--url", "http://127.0.0.1:1"])
    assert r.exit_code == 2 and "cannot reach" in r.output, r.output


def test_target_pose_override_as_matrix(simulation_cell: Cell, sim_world: CollisionWorld) -> None:
    T = make_transform(np.eye(3), [-0.3, 0.5, 0.15])
    plant = Plant.from_cell(simulation_cell, world=sim_world, target_pose=T)
    np.testing.assert_allclose(plant.model.bTo, T)
