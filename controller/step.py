"""What one servo step answers: the command, or a stop with a machine-readable reason."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from planner.transforms import Array

STOP_REASONS = (
    "lost_features",  # too few features tracked to servo on
    "infeasible",  # the MPC found no command within the constraints
    "not_certified",  # no part of the commanded motion could be certified collision-free
    "no_region",  # q is in no certified box and has no clearance
    "out_of_limits",  # the measured q is outside the joint limits
    "halted",  # the session was halted (watchdog, client)
    "converged",  # the task is done: the command is zero on purpose
)
MOVING = ("moving", "recovering")  # statuses whose command is to be executed (and is certified)


@dataclass(kw_only=True)
class StepResult:
    qdot: Array  # commanded joint velocities (rad/s), held for dt
    q_ref: Array  # q_start + dt·qdot: the reference the joint loop reaches after dt (stop: the measured q)
    status: str  # "moving", "recovering" (a certified retreat into the margin / the limits), "converged", "stopped"
    reason: str  # why stopped (STOP_REASONS) or why the command was shortened; "" otherwise
    error_px: float  # mean pixel error of the tracked features
    region: tuple[Array, Array] | None = None  # the certified box around q the MPC planned in
    region_source: str = ""  # "roadmap", "clearance", "bisection", "certified-path", "execution", ""
    prediction_q: Array | None = None  # (Np, dof) predicted joints, q first
    prediction_uv: Array | None = None  # (Np, n, 2) predicted (corrected) features
    cost: float = float("nan")
    iterations: int = 0
    certified_fraction: float = 1.0  # share of the optimised step that was kept after DCC
    timings: dict[str, float] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)
    boxes: tuple[Array, Array] | None = None  # (B, dof) lo, hi: certified boxes whose union holds all the arm occupies until valid_until
    valid_until: float | None = None  # cell-controller time by which a new command must take effect, else stop the arm
    q_start: Array | None = None  # the measured q extrapolated to when the command takes effect

    @classmethod
    def stop(cls, q: Array, reason: str, detail: str = "", error_px: float = float("nan"), **kw: Any) -> StepResult:
        q = np.asarray(q, dtype=float)
        status = "converged" if reason == "converged" else "stopped"
        return cls(qdot=np.zeros_like(q), q_ref=q.copy(), status=status, reason=reason, error_px=error_px, extra={"detail": detail, **kw.pop("extra", {})}, **kw)

    @property
    def stopped(self) -> bool:
        return self.status not in MOVING
