"""``ExecutionModel.stoppable``: a short MPC horizon cannot see the brake, so the first
input is bounded to one from which the arm can still slow down within the execution
budget without its constant-input prediction leaving the joint bounds.

The checks replay the discrete motion independently of the bound's derivation: a period
travels dt·command (the quintic's end point), the next command must lie in the next budget,
and the MPC's joint constraint for a constant input held for H periods must stay feasible.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from controller.execution import H_ACC, H_VEL_MIN, STOP_SHARE, ExecutionModel
from controller.mpc_servo import MpcServo
from controller.task import ServoTask
from planner.cell import load_cell
from sim.plant import controller_cell


def _model(name: str) -> tuple[ExecutionModel, int]:
    cell = controller_cell(load_cell(name), "realistic")
    ctrl = MpcServo(ServoTask.from_cell(cell))
    return ctrl.execution, ctrl.mpc.H


def _feasible_interval(ex: ExecutionModel, H: int, d: float, qp: np.ndarray, use_stoppable: bool) -> tuple[float, float]:
    """The QP's interval for joint 0's first input toward a lower bound at distance d:
    the budget (tightened by ``stoppable`` or not) intersected with the horizon constraint
    q + H·dt·u >= lower, i.e. u >= −d / (H·dt)."""
    dof = len(qp)
    q = np.zeros(dof)
    lo_q, hi_q = np.full(dof, -d), np.full(dof, 10.0)
    lo, hi = ex.budget(qp)
    if use_stoppable:
        lo, hi = ex.stoppable(q, lo_q, hi_q, lo, hi, H)
    return max(lo[0], -d / (H * ex.dt)), hi[0]


def _approach(ex: ExecutionModel, H: int, d0: float, use_stoppable: bool, rng: np.random.Generator | None = None) -> tuple[bool, float]:
    """Drive joint 0 toward its bound, greedily (the fastest allowed command) or with
    random commands inside the allowed interval; returns (always feasible, smallest d)."""
    dof = len(ex.velocity_limit)
    qp = np.zeros(dof)
    d, d_min = d0, d0
    for _ in range(600):
        a, b = _feasible_interval(ex, H, d, qp, use_stoppable)
        if a > b + 1e-12:
            return False, d_min
        u = a if rng is None or rng.random() < 0.5 else rng.uniform(a, b)
        qp = np.zeros(dof)
        qp[0] = u
        d += ex.dt * u
        d_min = min(d_min, d)
    return True, d_min


@pytest.mark.parametrize("cell", ["paper-simulation", "paper-experiment"])
def test_full_speed_approach_stays_feasible(cell: str) -> None:
    ex, H = _model(cell)
    for d0 in (0.001, 0.02, 0.1, 0.3, 1.0):
        ok, d_min = _approach(ex, H, d0, use_stoppable=True)
        assert ok, f"{cell}: the QP became infeasible approaching a bound {d0} rad away"
        assert d_min >= -1e-12
    rng = np.random.default_rng(4)
    for _ in range(20):
        ok, d_min = _approach(ex, H, float(rng.uniform(0.0, 0.5)), use_stoppable=True, rng=rng)
        assert ok and d_min >= -1e-12


def test_without_the_bound_the_short_horizon_runs_into_its_limit() -> None:
    """The failure the bound removes (paper-simulation, 100 Hz, Np = 5): at full speed the
    4-step prediction sees the limit too late to brake within the budget."""
    ex, H = _model("paper-simulation")
    assert H * ex.dt < 0.1
    ok, _ = _approach(ex, H, 0.3, use_stoppable=False)
    assert not ok


def test_bound_never_narrower_than_the_budget_allows() -> None:
    ex, H = _model("paper-simulation")
    rng = np.random.default_rng(0)
    v = ex.velocity_limit
    for _ in range(200):
        qp = rng.uniform(-v, v)
        q = rng.uniform(-1.0, 1.0, len(v))
        lo, hi = ex.budget(qp)
        lo2, hi2 = ex.stoppable(q, q - rng.uniform(0, 0.05, len(v)), q + rng.uniform(0, 0.05, len(v)), lo, hi, H)
        assert np.all(lo2 >= lo - 1e-15) and np.all(hi2 <= hi + 1e-15) and np.all(lo2 <= hi2 + 1e-15)
    ideal = dataclasses.replace(ex, pid=False)
    lo, hi = ideal.budget(np.zeros(len(v)))
    assert all(np.array_equal(a, b) for a, b in zip(ideal.stoppable(np.zeros(len(v)), -np.ones(len(v)) * 1e-3, np.ones(len(v)), lo, hi, H), (lo, hi)))


def _numpy_forms(ex: ExecutionModel):  # noqa: ANN202
    """``budget``, ``shape`` and ``stoppable`` as numpy expressions (what the compiled loops replaced)."""
    v = (1.0 - ex.velocity_margin) * ex.velocity_limit
    k = -H_VEL_MIN
    dv = (1.0 - ex.velocity_margin) * ex.accel * ex.dt / H_ACC
    delta = STOP_SHARE * (1.0 - ex.velocity_margin) * ex.accel * ex.dt / H_ACC

    def budget(qp):  # noqa: ANN001, ANN202
        qp = np.clip(qp, -v, v)
        return np.maximum(np.maximum(-v, (-v + k * qp) / (1.0 + k)), qp - dv), np.minimum(np.minimum(v, (v + k * qp) / (1.0 + k)), qp + dv)

    def shape(qdot, qp):  # noqa: ANN001, ANN202
        lo, hi = budget(qp)
        base = np.clip(qp, lo, hi)
        d = qdot - base
        with np.errstate(divide="ignore", invalid="ignore"):
            s_hi = np.where(d > 0, (hi - base) / d, np.inf)
            s_lo = np.where(d < 0, (lo - base) / d, np.inf)
        s = float(np.clip(min(s_hi.min(), s_lo.min(), 1.0), 0.0, 1.0))
        return base + s * d, s

    def stoppable(q, lo_q, hi_q, lo, hi, H):  # noqa: ANN001, ANN202
        kk = np.arange(int(np.ceil(np.max(ex.velocity_limit / delta))) + 2, dtype=float)[:, None]
        ramp = delta * (H * kk + kk * (kk - 1.0) / 2.0)

        def bound(d):  # noqa: ANN001, ANN202
            return np.min((np.maximum(d, 0.0) / ex.dt + ramp) / (H + kk), axis=0)

        v_lo, v_hi = bound(q - lo_q), bound(hi_q - q)
        return np.minimum(np.maximum(lo, -v_lo), hi), np.maximum(np.minimum(hi, v_hi), lo)

    return budget, shape, stoppable


@pytest.mark.parametrize("cell_name", ["paper-experiment", "ur5-shelf"])
def test_compiled_execution_arithmetic_is_numpys_bit_for_bit(cell_name: str) -> None:
    """The servo step's budget, shaping and stopping bounds run as compiled per-joint loops;
    they must give numpy's results to the last bit (the step's answers are compared bit for
    bit across refactors), also at ties, zeros and velocities past the limits."""
    ex, H = _model(cell_name)
    budget, shape, stoppable = _numpy_forms(ex)
    rng = np.random.default_rng(5)
    v = ex.velocity_limit
    n = len(v)

    def same(a, b) -> bool:  # noqa: ANN001
        return np.asarray(a, dtype=float).tobytes() == np.asarray(b, dtype=float).tobytes()

    for i in range(3000):
        qp = rng.uniform(-1.5 * v, 1.5 * v)
        if i % 3 == 1:
            qp[rng.integers(0, n)] = 0.0
        if i % 3 == 2:
            qp = np.round(qp, 2)
        qdot = qp.copy() if i % 7 == 0 else rng.uniform(-2 * v, 2 * v)
        lo, hi = budget(qp)
        assert all(same(a, b) for a, b in zip(ex.budget(qp), (lo, hi)))
        cmd, s = ex.shape(qdot, qp)
        cmd0, s0 = shape(qdot, qp)
        assert same(cmd, cmd0) and same(s, s0)
        q = rng.uniform(-1.0, 1.0, n)
        lo_q, hi_q = q - rng.uniform(0, 0.05, n) * (rng.random(n) < 0.8), q + rng.uniform(0, 0.05, n)
        assert all(same(a, b) for a, b in zip(ex.stoppable(q, lo_q, hi_q, lo, hi, H), stoppable(q, lo_q, hi_q, lo, hi, H)))
