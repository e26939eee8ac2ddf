"""Image model of the paper's eq. 2: feature pixels as a function of the joint angles, and its Jacobian.

For target points oP_j (object frame), the object pose estimate bTo and the camera mounting
eTc (camera pose in the flange frame, the inverse of the paper's cTe),

    p_j(q) = C·[I | 0]·cTe·(bTe(q))⁻¹·bTo·oP_j                                   (eq. 2)

i.e. cP_j = R_bcᵀ·(bP_j − p_c) with bTc(q) = bTe(q)·eTc = (R_bc, p_c) and bP_j = bTo·oP_j,
then pixels by the camera's C (eq. 1).

Image Jacobian (rows u1, v1, u2, v2, …, one column per joint):

    ∂p/∂q = L(p, Z) · V(q) · J(q)

with L the camera's point-feature interaction matrix, J = [J_v; J_ω] the geometric Jacobian
of the flange origin p_e in the base frame, and V the twist transform to the camera frame:

    v_c = R_bcᵀ·(v_e + ω_e × (p_c − p_e)),   ω_c = R_bcᵀ·ω_e.

V·J is evaluated as the geometric Jacobian of the camera origin (``Robot.pose_and_jacobian``
with the mounting as offset: z_k × (p_c − o_k) = z_k × (p_e − o_k) + z_k × (p_c − p_e)),
rotated into the camera frame, from a single forward-kinematics pass.

Points behind the camera (Z ≤ 0) are not an error: pixels are the algebraic projection
(mirrored, or inf/nan at Z = 0) and ``depths`` / the ``depths`` field of ``evaluate_batch``
tell the caller which ones they are.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike

from controller.camera import Array, Camera
from planner.robot import Robot
from planner.transforms import inv_transform


class ImageEval(NamedTuple):
    """Image model evaluated at Q (M, dof): pixels (M, n, 2), Jacobian (M, 2n, dof), depths (M, n)."""

    uv: Array
    jacobian: Array
    depths: Array


def camera_mount(robot: Robot, link: str = "camera") -> Array:
    """eTc (4, 4): pose of URDF link ``link`` in the robot's tip (flange) frame; both must be on the last body."""
    body, off = robot.frames[link]
    tip_body, tip_off = robot.frames[robot.tip_link]
    if body != tip_body:
        raise ValueError(f"link {link!r} does not move with the tip link {robot.tip_link!r}")
    return inv_transform(tip_off) @ off


class ImageModel:
    """Feature pixels p(q) of eq. 2 and ∂p/∂q, single or batched over configurations."""

    def __init__(self, robot: Robot, camera: Camera, eTc: ArrayLike, bTo: ArrayLike, points_o: ArrayLike) -> None:
        self.robot = robot
        self.camera = camera
        pts = np.asarray(points_o, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
            raise ValueError(f"points_o must be (n, 3) with n >= 1, got shape {pts.shape}")
        self._points_o = pts
        self.eTc = eTc
        self.bTo = bTo

    @property
    def n(self) -> int:
        return len(self._points_o)

    @property
    def points_o(self) -> Array:
        return self._points_o

    @property
    def eTc(self) -> Array:
        """Camera pose in the flange (tip) frame, (4, 4)."""
        return self._eTc

    @eTc.setter
    def eTc(self, value: ArrayLike) -> None:
        self._eTc = _check_pose(value, "eTc")

    @property
    def bTo(self) -> Array:
        """(Estimated) target pose in the base frame, (4, 4); settable when the estimate changes."""
        return self._bTo

    @bTo.setter
    def bTo(self, value: ArrayLike) -> None:
        self._bTo = _check_pose(value, "bTo")
        self._points_b = self._points_o @ self._bTo[:3, :3].T + self._bTo[:3, 3]

    @property
    def points_b(self) -> Array:
        """Target points in the base frame, bTo·oP_j, (n, 3)."""
        return self._points_b

    # ------------------------------------------------------------------ single configuration
    def camera_pose(self, q: ArrayLike) -> Array:
        """bTc(q) = bTe(q)·eTc, (4, 4)."""
        return self.camera_pose_batch(np.asarray(q, dtype=float)[None])[0]

    def points_in_camera(self, q: ArrayLike) -> Array:
        """cP_j(q), (n, 3)."""
        return self.points_in_camera_batch(np.asarray(q, dtype=float)[None])[0]

    def depths(self, q: ArrayLike) -> Array:
        """Z_j(q) in the camera frame, (n,); Z ≤ 0 is behind the camera."""
        return self.points_in_camera(q)[:, 2]

    def features(self, q: ArrayLike) -> Array:
        """p_j(q) in pixels, (n, 2)."""
        return self.camera.project(self.points_in_camera(q))

    def features_and_jacobian(self, q: ArrayLike) -> tuple[Array, Array]:
        """(p(q) (n, 2), ∂p/∂q (2n, dof)), rows of the Jacobian u1, v1, u2, v2, …."""
        ev = self.evaluate_batch(np.asarray(q, dtype=float)[None])
        return ev.uv[0], ev.jacobian[0]

    # ------------------------------------------------------------------ batched over Q (M, dof)
    def camera_pose_batch(self, Q: ArrayLike) -> Array:
        """bTc for each row of Q, (M, 4, 4)."""
        return self.robot.fk(_as_batch(Q, self.robot.dof)) @ self._eTc

    def points_in_camera_batch(self, Q: ArrayLike) -> Array:
        """cP_j for each row of Q, (M, n, 3)."""
        Tc = self.camera_pose_batch(Q)
        return (self._points_b[None] - Tc[:, None, :3, 3]) @ Tc[:, :3, :3]

    def features_batch(self, Q: ArrayLike) -> Array:
        """Pixels for each row of Q, (M, n, 2)."""
        return self.camera.project(self.points_in_camera_batch(Q))

    def features_and_jacobian_batch(self, Q: ArrayLike) -> tuple[Array, Array]:
        """(pixels (M, n, 2), ∂p/∂q (M, 2n, dof)) for each row of Q."""
        ev = self.evaluate_batch(Q)
        return ev.uv, ev.jacobian

    def evaluate_batch(self, Q: ArrayLike) -> ImageEval:
        """Pixels, image Jacobian and depths for each row of Q (M, dof), from one FK pass."""
        Tc, Jb = self.robot.pose_and_jacobian(_as_batch(Q, self.robot.dof), offset=self._eTc)
        R, pc = Tc[:, :3, :3], Tc[:, :3, 3]
        Xc = (self._points_b[None] - pc[:, None]) @ R  # (M, n, 3)
        Jc = np.concatenate([np.swapaxes(R, -1, -2) @ Jb[:, :3], np.swapaxes(R, -1, -2) @ Jb[:, 3:]], axis=1)

        Z = Xc[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            x = Xc[..., 0] / Z
            y = Xc[..., 1] / Z
            L = self.camera.interaction_from_normalized(x, y, Z)  # (M, 2n, 6)
        uv = self.camera.pixels(x, y)
        J = L @ Jc
        return ImageEval(uv, J, Z)


def _as_batch(Q: ArrayLike, dof: int) -> Array:
    Q = np.asarray(Q, dtype=float)
    if Q.ndim != 2 or Q.shape[1] != dof:
        raise ValueError(f"expected configurations of shape (M, {dof}), got {Q.shape}")
    return Q


def _check_pose(T: ArrayLike, name: str) -> Array:
    T = np.array(T, dtype=float)
    if T.shape != (4, 4):
        raise ValueError(f"{name} must be a (4, 4) homogeneous transform, got shape {T.shape}")
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or not np.allclose(T[3], [0, 0, 0, 1]):
        raise ValueError(f"{name} is not a rigid transform (rotation not orthonormal or last row not 0 0 0 1)")
    return T
