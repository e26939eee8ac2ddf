"""The certificate covers what the arm executes: latency, the quintic-PID inner loop at
1 kHz, encoder error, the brake; the executed velocity stays within the limits.

Every check here is against the plant's executed 1 kHz trajectory (ground truth the
controller never sees) or dense FCL distances, not against the controller's own model.
"""

from __future__ import annotations

import numpy as np
import pytest

from controller.execution import H_ACC, H_POS, H_VEL_MIN, ExecutionModel
from controller.mpc import MpcSettings
from controller.mpc_servo import MpcServo
from controller.step import MOVING
from controller.task import ServoTask
from planner.cell import ExecutionSpec, QuinticPidGains, load_cell
from planner.collision import CollisionWorld
from planner.dcc import Dcc
from sim.plant import Plant, _quintic, _quintic_eval, make_plant


def run_and_check(cell, steps: int, settings: MpcSettings | None = None, seed: int = 3, q0=None, blackout: range = range(0), **plant_kw):
    """Run the MPC against the realistic plant of ``cell`` and check, for every moving
    answer, that all executed 1 kHz samples from the q reading to valid_until (and, when
    stops follow, through the brake until the next command) lie in the answer's boxes.
    During ``blackout`` steps the tracker loses every feature: the controller stops and
    the arm brakes, the hardest case for the tolerance.
    Returns (samples outside, worst per-joint excursion outside [rad], plant, answers)."""
    task = ServoTask.from_cell(cell)
    ctrl = MpcServo(task, settings=settings)
    plant = make_plant(cell, "realistic", world=task.world, noise_px=0.3, dropout=0.01, seed=seed, q0=q0, **plant_kw)
    ex = cell.execution
    times, samples = [np.array([0.0])], [plant.q[None].copy()]
    answers = []
    for _ in range(steps):
        q, f, t = plant.measure()
        if len(answers) in blackout:
            f = np.full_like(f, np.nan)
        r = ctrl.step(q, f, t)
        answers.append((t, r))
        if r.status == "converged":
            break
        plant.apply(r.qdot, plant.dt, q_ref=r.q_ref if r.status in MOVING else None)
        tt, Q, _ = plant.last_path
        times.append(tt)
        samples.append(Q)
    T, Q = np.concatenate(times), np.vstack(samples)
    outside, worst = 0, 0.0
    for i, (t, r) in enumerate(answers):
        if r.boxes is None:
            continue
        assert r.valid_until == pytest.approx(t + ex.command_latency_s + plant.dt)
        end = r.valid_until
        j = i + 1
        while j < len(answers) and answers[j][1].boxes is None:  # stops: the arm brakes inside this certificate
            j += 1
            end = answers[j][0] if j < len(answers) else T[-1]
        m = (T >= t - ex.q_latency_s - 1e-9) & (T <= end + 1e-9)
        lo, hi = r.boxes
        P = Q[m]
        inside = np.all((P[:, None, :] >= lo[None]) & (P[:, None, :] <= hi[None]), axis=2).any(axis=1)
        outside += int((~inside).sum())
        if (~inside).any():
            gap = np.maximum(lo[None] - P[~inside][:, None, :], P[~inside][:, None, :] - hi[None]).max(axis=2).min(axis=1)
            worst = max(worst, float(gap.max()))
    return outside, worst, plant, answers
