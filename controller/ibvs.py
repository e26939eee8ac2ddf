"""Classic image-based visual servoing, the baseline users have today.

    q̇ = −λ · (L · cVe · eJe)⁺ · (p − p*)

with L the point interaction matrix at the measured features and the depths the model
predicts, cVe · eJe the camera-frame Jacobian of the joints (``ImageModel`` gives the
product ∂p/∂q directly) and the result scaled down uniformly until every joint is within
its velocity limit. It knows nothing of joint limits, field of view or obstacles.
"""

from __future__ import annotations

import time

import numpy as np

from controller.step import StepResult
from controller.task import ServoTask
from planner.transforms import Array


class IbvsController:
    name = "ibvs"

    def __init__(self, task: ServoTask, gain: float = 0.5) -> None:
        """``gain`` is λ [1/s]."""
        self.task = task
        self.gain = gain

    def reset(self) -> None:
        pass

    def step(self, q: Array, features: Array, t: float = 0.0, features_t: float | None = None) -> StepResult:
        """Classical IBVS on the features as measured (``features_t`` is accepted for the
        servo interface and not used: the baseline does not compensate the image's age)."""
        t0 = time.perf_counter()
        task = self.task
        ok = np.all(np.isfinite(features), axis=1)
        error = task.image_error(features)
        if ok.sum() < 3:
            return StepResult.stop(q, "lost_features", f"only {int(ok.sum())} features tracked; IBVS needs 3", error)
        _, J = task.model.features_and_jacobian(q)
        rows = np.repeat(ok, 2)
        e = (features[ok] - task.desired[ok]).ravel()
        qdot = -self.gain * np.linalg.pinv(J[rows]) @ e
        vmax = task.robot.velocity_limit
        scale = float(np.max(np.abs(qdot) / vmax))
        if scale > 1.0:
            qdot = qdot / scale
        status = "converged" if error < task.cell.mpc.converged_px else "moving"
        return StepResult(qdot=qdot, q_ref=q + task.dt * qdot, status=status, reason="", error_px=error, timings={"total_ms": (time.perf_counter() - t0) * 1e3})
