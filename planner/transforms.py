"""Homogeneous transforms, and the paper's pose notation.

A pose in a cell file is ``{ xyz = [x, y, z], rot = "Rz(60) Ry(-55)" }``: the frame's
origin, and its orientation as elementary rotations (degrees) composed left to right.
That is how the paper's poses read (Table III, the object estimate, cTe): the paper
writes ``T_Rz(60) T_xyz(-0.030, 0.570, 0.185)`` for an obstacle *at* that position.
"""

from __future__ import annotations

import re

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]

_ROT_TOKEN = re.compile(r"\s*R([xyz])\(\s*([-+0-9.eE]+)\s*\)\s*")
MAX_ANGLE_DEG = 3600.0  # |angle| of one elementary rotation; beyond it a typo, not a pose


def rot_x(a: float) -> Array:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> Array:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> Array:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


_AXIS_ROT = {"x": rot_x, "y": rot_y, "z": rot_z}


def parse_rotation(text: str) -> Array:
    """Rotation matrix of ``"Rz(90) Ry(-12.5)"`` (degrees, composed left to right).

    Each angle must be a finite number with |angle| <= ``MAX_ANGLE_DEG`` (``Rz(1e400)``
    would give a NaN matrix, and an obstacle posed by it would silently vanish from FCL).
    Raises ValueError naming the part that does not parse or is out of range.
    """
    R = np.eye(3)
    pos = 0
    text = text.strip()
    while pos < len(text):
        m = _ROT_TOKEN.match(text, pos)
        if m is None:
            raise ValueError(
                f"cannot read rotation {text!r} at {text[pos:]!r}: expected terms like Rz(90) Ry(-12.5) (degrees)"
            )
        try:
            angle = float(m.group(2))
        except ValueError:
            raise ValueError(f"cannot read rotation {text!r}: {m.group(2)!r} is not a number (degrees)") from None
        if not abs(angle) <= MAX_ANGLE_DEG:
            raise ValueError(f"rotation {text!r}: angle {m.group(2)} deg is not a finite number within ±{MAX_ANGLE_DEG:g} deg")
        R = R @ _AXIS_ROT[m.group(1)](np.radians(angle))
        pos = m.end()
    if not np.all(np.isfinite(R)):
        raise ValueError(f"rotation {text!r} is not finite")
    return R


def rpy_matrix(rpy: Array | list[float]) -> Array:
    """URDF roll-pitch-yaw: R = Rz(yaw) Ry(pitch) Rx(roll)."""
    r, p, y = rpy
    return rot_z(y) @ rot_y(p) @ rot_x(r)


def make_transform(R: Array | None = None, t: Array | list[float] | None = None) -> Array:
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    if t is not None:
        T[:3, 3] = t
    return T


def inv_transform(T: Array) -> Array:
    """Inverse of one (4, 4) or a stack (..., 4, 4) of rigid transforms."""
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out


_EPS9 = np.zeros((3, 3, 3))
_EPS9[0, 1, 2] = _EPS9[1, 2, 0] = _EPS9[2, 0, 1] = 1.0
_EPS9[0, 2, 1] = _EPS9[2, 1, 0] = _EPS9[1, 0, 2] = -1.0
_EPS9 = _EPS9.reshape(9, 3)


def cross(a: Array, b: Array) -> Array:
    """a × b over the last axis via the Levi-Civita tensor; faster than np.cross on small stacks."""
    return (a[..., :, None] * b[..., None, :]).reshape(*a.shape[:-1], 9) @ _EPS9
