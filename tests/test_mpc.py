"""The MPC: analytic gradients, solver agreement, every constraint honoured."""

from __future__ import annotations

import numpy as np
import pytest

from controller.constraints import FieldOfView, JointLimits
from controller.mpc import Mpc, MpcSettings
from controller.task import ServoTask
from planner.cell import load_cell


@pytest.fixture(scope="module")
def task() -> ServoTask:
    return ServoTask.from_cell(load_cell("paper-experiment"))


def _start(task: ServoTask) -> tuple[np.ndarray, np.ndarray]:
    q = task.cell.q0
    return q, task.model.features(q) + np.array([4.0, -3.0])  # a disturbance d != 0


def _disturbed(task: ServoTask, dropped: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(q, d, tracked) at the start: point ``dropped`` untracked, d the measured disturbance of the others."""
    q, meas = _start(task)
    tracked = np.ones(task.n_points, bool)
    tracked[dropped] = False
    return q, np.where(tracked[:, None], meas - task.model.features(q), 0.0), tracked


@pytest.mark.parametrize("nc", [1, 3])
def test_cost_gradient_matches_finite_differences(task: ServoTask, nc: int, rng: np.random.Generator) -> None:
    mpc = Mpc(task, MpcSettings.from_task(task, Nc=nc))
    q, d, tracked = _disturbed(task, 3)
    for _ in range(5):
        u = rng.uniform(-1, 1, mpc.nu) * np.tile(task.robot.velocity_limit, nc)
        it = mpc.iterate(u, q, d, tracked)
        g = mpc.gradient(it, task.desired)
        eps = 1e-7
        num = np.array([(mpc.cost(mpc.iterate(u + eps * e, q, d, tracked), task.desired) - mpc.cost(mpc.iterate(u - eps * e, q, d, tracked), task.desired)) / (2 * eps) for e in np.eye(mpc.nu)])
        np.testing.assert_allclose(g, num, rtol=1e-5, atol=1e-3)
        # constraint Jacobian: the field-of-view rows are ∂uv/∂u
        J = it.duv.reshape(-1, mpc.nu)
        num_J = np.array([(mpc.iterate(u + eps * e, q, d, tracked).uv - mpc.iterate(u - eps * e, q, d, tracked).uv).ravel() / (2 * eps) for e in np.eye(mpc.nu)]).T
        np.testing.assert_allclose(J, num_J, rtol=1e-5, atol=1e-4)


def _eq12(task: ServoTask, u: np.ndarray, q0: np.ndarray, d: np.ndarray, tracked: np.ndarray, Np: int, Nc: int, dt: float, Q: float, W: float) -> float:
    """Eq. 12 as the paper writes it, one predicted step at a time: the velocity held over
    step i - 1 -> i is u_{min(i-1, Nc-1)} (inputs held after the control horizon, eq. 9),
    ε_i = P(q_i) - p* + d (eq. 10-11), and C = ½ Σ_{i=1}^{Np-1} (ε_iᵀQε_i + q̇ᵀWq̇)."""
    dof = len(q0)
    inputs = u.reshape(Nc, dof)
    q = q0.copy()
    total = 0.0
    for i in range(1, Np):
        qdot = inputs[min(i - 1, Nc - 1)]
        q = q + dt * qdot
        eps = (task.model.features(q) + d - task.desired)[tracked].ravel()
        total += Q * eps @ eps + W * qdot @ qdot
    return 0.5 * total


@pytest.mark.parametrize("nc", [1, 2, 3, 9])
def test_cost_is_eq12(task: ServoTask, nc: int, rng: np.random.Generator) -> None:
    """The code's cost against eq. 12 evaluated straight from the paper (a plain loop over
    the horizon). The old weighting counted every (step, earlier input) pair: 45·W instead of
    9·W for Nc = 1."""
    s = MpcSettings.from_task(task, Nc=nc)
    mpc = Mpc(task, s)
    q, d, tracked = _disturbed(task, 2)
    for _ in range(4):
        u = rng.uniform(-1, 1, mpc.nu) * np.tile(task.robot.velocity_limit, nc)
        want = _eq12(task, u, q, d, tracked, s.Np, nc, s.dt, s.Q, s.W)
        assert mpc.cost(mpc.iterate(u, q, d, tracked), task.desired) == pytest.approx(want, rel=1e-9)
    # and the weights themselves: [1, ..., 1, H - Nc + 1]·W
    H = s.Np - 1
    expect = [1.0] * (nc - 1) + [H - nc + 1.0]
    np.testing.assert_allclose(mpc.w_diag.reshape(nc, -1)[:, 0], np.array(expect) * s.W)


def test_sqp_agrees_with_slsqp(task: ServoTask) -> None:
    q, meas = _start(task)
    a = Mpc(task, MpcSettings.from_task(task, solver="sqp")).solve(q, meas)
    b = Mpc(task, MpcSettings.from_task(task, solver="slsqp")).solve(q, meas)
    assert a.status == b.status == "ok"
    assert a.cost == pytest.approx(b.cost, rel=1e-4)
    np.testing.assert_allclose(a.qdot, b.qdot, atol=2e-3)


def test_disturbance_makes_prediction_match_measurement(task: ServoTask) -> None:
    q, meas = _start(task)
    r = Mpc(task).solve(q, meas)
    np.testing.assert_allclose(r.uv_pred[0], meas, atol=1e-9)
    assert r.q_pred.shape == (task.cell.mpc.Np, 6)


def test_constraints_hold_on_the_prediction(task: ServoTask) -> None:
    q, meas = _start(task)
    lo = q - 0.01
    hi = q + np.array([0.003, 0.02, 0.02, 0.02, 0.02, 0.02])
    r = Mpc(task).solve(q, meas, region=(lo, hi))
    assert r.status == "ok"
    assert np.all(np.abs(r.qdot) <= task.robot.velocity_limit + 1e-12)
    assert np.all(r.q_pred >= lo - 1e-9) and np.all(r.q_pred <= hi + 1e-9)
    assert "region" in r.active
    assert np.all(r.q_pred >= task.robot.lower) and np.all(r.q_pred <= task.robot.upper)


def test_joint_limit_is_never_crossed(task: ServoTask) -> None:
    q = task.cell.q0.copy()
    q[4] = task.robot.lower[4] + 0.005  # joint 5 right at its limit
    meas = task.model.features(q)
    r = Mpc(task).solve(q, meas, desired=task.model.features(q - np.array([0, 0, 0, 0, 0.3, 0])))
    assert r.status == "ok"
    assert np.all(r.q_pred[:, 4] >= task.robot.lower[4] - 1e-12)
    assert "joint" in r.active


def test_field_of_view_is_kept(task: ServoTask) -> None:
    """Asked for an image that puts points outside the margin, the MPC stops at the margin."""
    q = task.cell.q0
    meas = task.model.features(q)
    desired = meas.copy()
    desired[:, 0] -= 400.0  # everything far to the left: some points would leave the image
    r = Mpc(task).solve(q, meas, desired=desired)
    assert r.status == "ok"
    umin = task.camera.bounds[0] + task.cell.mpc.fov_margin_px
    assert r.uv_pred[..., 0].min() >= umin - 1.0
    assert "fov" in r.active


def test_lost_features_drop_out(task: ServoTask) -> None:
    q, meas = _start(task)
    lost = meas.copy()
    lost[[1, 4, 7]] = np.nan
    r = Mpc(task).solve(q, lost)
    assert r.status == "ok" and np.all(np.isfinite(r.qdot))
    none = np.full_like(meas, np.nan)
    assert Mpc(task).solve(q, none).status == "no_features"


def test_infeasible_region_is_reported(task: ServoTask) -> None:
    q, meas = _start(task)
    r = Mpc(task).solve(q, meas, region=(q + 0.1, q + 0.2))
    assert r.status == "infeasible" and np.all(r.qdot == 0)


def test_box_constraint_rows_for_long_control_horizon(task: ServoTask) -> None:
    """With Nc > 1 boxes become rows, not bounds, and still hold."""
    mpc = Mpc(task, MpcSettings.from_task(task, Nc=3))
    q, meas = _start(task)
    lo, hi = q - 0.02, q + 0.02
    r = mpc.solve(q, meas, region=(lo, hi))
    assert r.status == "ok"
    assert np.all(r.q_pred >= lo - 1e-7) and np.all(r.q_pred <= hi + 1e-7)
    assert JointLimits(lo, hi, 3).bounds(mpc.iterate(np.zeros(mpc.nu), q, 0 * meas, np.ones(10, bool))) is None


def test_fov_relaxes_for_features_already_outside(task: ServoTask) -> None:
    fov = FieldOfView(task.camera.bounds, 10.0, current=np.array([[5.0, 300.0]]))
    assert fov.lo[0] == task.camera.bounds[0] + 10.0
    mpc = Mpc(task)
    q, meas = _start(task)
    meas[0] = [5.0, meas[0, 1]]  # inside the image but inside the margin
    r = mpc.solve(q, meas)
    assert r.status == "ok"
