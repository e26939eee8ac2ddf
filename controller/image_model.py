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

For a serial chain of revolute joints (``Robot._simple``) ``evaluate_batch`` runs one
compiled pass (``_evaluate_chain``: forward kinematics, camera Jacobian, projection and
interaction matrix per configuration); other robots take the numpy path
(``evaluate_batch_numpy``). Both evaluate the same formulas; they differ by floating-point
rounding of the small matrix products (~1e-16 relative; tests/test_image_model.py).
"""

from __future__ import annotations

from typing import NamedTuple

import numba
import numpy as np
from numpy.typing import ArrayLike

from controller.camera import Array, Camera
from planner.robot import Robot
from planner.serial_fk import serial_frames_into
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
        Q = _as_batch(Q, self.robot.dof)
        chain = self._chain()
        if chain is None:
            return self.evaluate_batch_numpy(Q)
        O, OK, OK2, axes, tip, off = chain
        eTc, points = self._eTc, self._points_b
        offset = getattr(self, "_offset", None)  # (eTc, tip offset·eTc), replaced whole
        if offset is None or offset[0] is not eTc:
            offset = self._offset = (eTc, off @ eTc)
        c = self.camera
        uv, J, Z = _evaluate_chain(np.ascontiguousarray(Q), O, OK, OK2, axes, tip, offset[1], points, c.fx, c._s, c.u0, c.fy, c.v0)
        return ImageEval(uv, J, Z)

    def _chain(self) -> tuple[Array, Array, Array, Array, int, Array] | None:
        """The serial revolute chain's constants for ``_evaluate_chain`` (None for other robots):
        O_k, O_k·K_k, O_k·K_k², the axes, the tip body and the tip link's offset in it."""
        r = self.robot
        cached = getattr(self, "_chain_cache", None)  # (robot, constants), replaced whole
        if cached is not None and cached[0] is r:
            return cached[1]
        consts = None
        if getattr(r, "_simple", False):
            K = np.zeros((r.n_bodies, 4, 4))
            for k, (x, y, z) in enumerate(r.axes):
                K[k, :3, :3] = [[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]]
            O = np.ascontiguousarray(r.joint_origins)
            tip, off = r.frames[r.tip_link]
            if tip >= 0:
                consts = (O, O @ K, O @ K @ K, np.ascontiguousarray(r.axes), int(tip), np.asarray(off, dtype=float))
        self._chain_cache = (r, consts)
        return consts

    def evaluate_batch_numpy(self, Q: ArrayLike) -> ImageEval:
        """``evaluate_batch`` with numpy only (any robot): ``Robot.pose_and_jacobian``, then the camera."""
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


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _evaluate_chain(Q: Array, O: Array, OK: Array, OK2: Array, axes: Array, tip: int, off: Array, P: Array,
                    fx: float, s: float, u0: float, fy: float, v0: float) -> tuple[Array, Array, Array]:
    """``evaluate_batch`` for a serial revolute chain, per row of Q (M, dof):
    T_k = T_{k-1}·(O_k + sin q_k·O_k·K_k + (1 − cos q_k)·O_k·K_k²), bTc = T_tip·off;
    camera-origin Jacobian columns [z_k × (p_c − o_k); z_k] (k <= tip) rotated into the
    camera frame; X_c = R_bcᵀ·(P_j − p_c); pixels and L·J as ``Camera.interaction_from_normalized``."""
    M, dof = Q.shape
    n = P.shape[0]
    uv = np.empty((M, n, 2))
    Jout = np.zeros((M, 2 * n, dof))
    Zout = np.empty((M, n))
    T = np.empty((dof, 4, 4))
    Tc = np.empty((4, 4))
    Jc = np.zeros((6, dof))
    l0 = np.empty(6)
    l1 = np.empty(6)
    for m in range(M):
        serial_frames_into(Q[m], O, OK, OK2, T)
        for r in range(4):
            for c in range(4):
                Tc[r, c] = T[tip, r, 0] * off[0, c] + T[tip, r, 1] * off[1, c] + T[tip, r, 2] * off[2, c] + T[tip, r, 3] * off[3, c]
        px, py, pz = Tc[0, 3], Tc[1, 3], Tc[2, 3]
        for k in range(dof):
            if k > tip:
                for i in range(6):
                    Jc[i, k] = 0.0
                continue
            zx = T[k, 0, 0] * axes[k, 0] + T[k, 0, 1] * axes[k, 1] + T[k, 0, 2] * axes[k, 2]
            zy = T[k, 1, 0] * axes[k, 0] + T[k, 1, 1] * axes[k, 1] + T[k, 1, 2] * axes[k, 2]
            zz = T[k, 2, 0] * axes[k, 0] + T[k, 2, 1] * axes[k, 1] + T[k, 2, 2] * axes[k, 2]
            dx, dy, dz = px - T[k, 0, 3], py - T[k, 1, 3], pz - T[k, 2, 3]
            vx, vy, vz = zy * dz - zz * dy, zz * dx - zx * dz, zx * dy - zy * dx
            for i in range(3):
                Jc[i, k] = Tc[0, i] * vx + Tc[1, i] * vy + Tc[2, i] * vz
                Jc[3 + i, k] = Tc[0, i] * zx + Tc[1, i] * zy + Tc[2, i] * zz
        for j in range(n):
            ex, ey, ez = P[j, 0] - px, P[j, 1] - py, P[j, 2] - pz
            X = ex * Tc[0, 0] + ey * Tc[1, 0] + ez * Tc[2, 0]
            Y = ex * Tc[0, 1] + ey * Tc[1, 1] + ez * Tc[2, 1]
            Z = ex * Tc[0, 2] + ey * Tc[1, 2] + ez * Tc[2, 2]
            Zout[m, j] = Z
            x, y = X / Z, Y / Z
            uv[m, j, 0] = fx * x + s * y + u0
            uv[m, j, 1] = fy * y + v0
            iz = 1.0 / Z
            xy = x * y
            l0[0], l0[1], l0[2], l0[3], l0[4], l0[5] = -iz, 0.0, x * iz, xy, -(1.0 + x * x), y
            l1[0], l1[1], l1[2], l1[3], l1[4], l1[5] = 0.0, -iz, y * iz, 1.0 + y * y, -xy, -x
            for i in range(6):
                l0[i] = fx * l0[i] + s * l1[i] if s != 0.0 else fx * l0[i]
                l1[i] = fy * l1[i]
            for k in range(dof):
                a = 0.0
                b = 0.0
                for i in range(6):
                    a += l0[i] * Jc[i, k]
                    b += l1[i] * Jc[i, k]
                Jout[m, 2 * j, k] = a
                Jout[m, 2 * j + 1, k] = b
    return uv, Jout, Zout
