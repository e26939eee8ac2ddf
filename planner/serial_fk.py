"""Compiled forward kinematics of a serial revolute chain, shared by the compiled kernels.

Joint k turns about its unit axis K_k (a skew matrix here) after its fixed origin O_k, so
with Rodrigues' formula the body frame is

    T_k = T_{k−1} · (O_k + sin q_k · O_k·K_k + (1 − cos q_k) · O_k·K_k²),

the three constant matrices per joint precomputed by ``planner.robot.Robot``.
"""

from __future__ import annotations

import numba
import numpy as np

from planner.transforms import Array


@numba.njit(cache=True, nogil=True)
def serial_frames_into(q: Array, origin: Array, sin_coeff: Array, vers_coeff: Array, T: Array) -> None:
    """Write T[k] (4×4, world frame of body k) for every joint k of the chain at q."""
    A = np.eye(4)
    L = np.empty((4, 4))
    for k in range(q.shape[0]):
        s, c1 = np.sin(q[k]), 1.0 - np.cos(q[k])
        for r in range(4):
            for c in range(4):
                L[r, c] = origin[k, r, c] + s * sin_coeff[k, r, c] + c1 * vers_coeff[k, r, c]
        for r in range(4):
            for c in range(4):
                T[k, r, c] = A[r, 0] * L[0, c] + A[r, 1] * L[1, c] + A[r, 2] * L[2, c] + A[r, 3] * L[3, c]
        A = T[k]
