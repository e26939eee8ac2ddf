"""The view set: configurations at which the target's points lie inside the camera image.

For a batch of configurations Q the camera pose is bTc(q) = FK(q) · eTc (eTc = inv(cTe),
the cell's ``camera.mount``); the target's points p_j (object frame) sit at
bP_j = bTo · p_j (``target.estimate`` by default) and project by the pinhole of the
paper's eq. 1 (skew β)::

    (X, Y, Z) = cTb · bP_j,   u = f·ku·(X − cot β · Y)/Z + u0,   v = f·kv/sin β · Y/Z + v0.

q is in the view set with margin m [px] when every point has Z > ``min_depth`` and
umin + m < u < umax − m, vmin + m < v < vmax − m. This is planning only (which roadmap
milestones to draw, which corridor waypoints keep the features in view); nothing rests on
it: the servo checks the image at every step with its own model.
"""

from __future__ import annotations

import math

import numpy as np

from planner.cell import CameraSpec, Cell
from planner.robot import Robot
from planner.transforms import Array, inv_transform


class ViewSet:
    """Which configurations see every target point (see the module docstring)."""

    def __init__(self, robot: Robot, camera: CameraSpec, bTo: Array, points: Array, margin_px: float = 20.0, min_depth: float = 0.05) -> None:
        if not (math.isfinite(margin_px) and margin_px >= 0.0):
            raise ValueError(f"margin_px must be finite and >= 0, got {margin_px}")
        self.robot = robot
        self.camera = camera
        self.eTc = inv_transform(camera.mount.matrix())
        P = np.asarray(points, dtype=float)
        self.points_b = (np.asarray(bTo, dtype=float) @ np.c_[P, np.ones(len(P))].T)[:3].T
        self.margin_px = float(margin_px)
        self.min_depth = float(min_depth)
        beta = math.radians(camera.skew_deg)
        self._fu, self._cot = camera.f * camera.ku, math.cos(beta) / math.sin(beta)
        self._fv = camera.f * camera.kv / math.sin(beta)

    @classmethod
    def from_cell(cls, cell: Cell, robot: Robot | None = None, margin_px: float = 20.0) -> ViewSet:
        """The view set of the cell's camera and its *estimated* target pose."""
        return cls(robot or Robot.from_cell(cell), cell.camera, cell.target.estimate.matrix(), np.asarray(cell.target.points), margin_px)

    def contains(self, Q: Array, margin_px: float | None = None) -> Array:
        """(M,) bool: each row of Q in the view set."""
        Q = np.atleast_2d(np.asarray(Q, dtype=float))
        m = self.margin_px if margin_px is None else float(margin_px)
        T = self.robot.fk(Q) @ self.eTc
        Pc = (self.points_b[None] - T[:, None, :3, 3]) @ T[:, :3, :3]
        Z = Pc[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = self._fu * (Pc[..., 0] - self._cot * Pc[..., 1]) / Z + self.camera.u0
            v = self._fv * Pc[..., 1] / Z + self.camera.v0
        umin, umax, vmin, vmax = self.camera.bounds
        ok = (Z > self.min_depth) & (u > umin + m) & (u < umax - m) & (v > vmin + m) & (v < vmax - m)
        return np.all(ok, axis=1)
