"""Pinhole camera of the paper's eq. 1, with skew, and its point-feature interaction matrix.

Camera frame: origin at the optical centre, z along the optical axis (out of the lens),
x towards increasing u, y towards increasing v. A point (X, Y, Z) in that frame has
normalised coordinates x = X/Z, y = Y/Z and pixel coordinates

    [u, v, 1]ᵀ = C · [x, y, 1]ᵀ,   C = [[f·ku, −f·ku·cot β, u0],
                                        [0,     f·kv / sin β, v0],
                                        [0,     0,            1 ]]     (eq. 1)

with f the focal length [m], ku, kv pixels per metre, (u0, v0) the principal point and
β the skew angle (π/2: square pixel grid, no skew).

Points with Z ≤ 0 are behind the optical centre: ``project`` still returns the algebraic
result (mirrored for Z < 0, ±inf/nan for Z = 0) without warnings; callers check depths
(``in_image(uv, Z=...)`` does).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]
Bounds = tuple[float, float, float, float]


class Camera:
    """Intrinsics of eq. 1 plus the image bounds (umin, umax, vmin, vmax) of the field-of-view constraint."""

    def __init__(
        self,
        f: float,
        ku: float,
        kv: float,
        u0: float,
        v0: float,
        width: int,
        height: int,
        skew: float = math.pi / 2,
        bounds: Bounds | None = None,
    ) -> None:
        if not (f > 0 and ku > 0 and kv > 0):
            raise ValueError(f"camera needs f, ku, kv > 0, got f={f}, ku={ku}, kv={kv}")
        if not (width > 0 and height > 0):
            raise ValueError(f"camera needs width, height > 0, got {width}x{height}")
        if not 0.0 < skew < math.pi:
            raise ValueError(f"skew angle beta must be in (0, pi) rad, got {skew}")
        self.f = float(f)
        self.ku = float(ku)
        self.kv = float(kv)
        self.u0 = float(u0)
        self.v0 = float(v0)
        self.width = int(width)
        self.height = int(height)
        self.skew = float(skew)
        self._fx = self.f * self.ku
        cot = math.cos(skew) / math.sin(skew)
        self._s = 0.0 if abs(cot) < 1e-12 else -self._fx * cot
        self._fy = self.f * self.kv / math.sin(skew)
        self._bounds: Bounds = (0.0, width - 1.0, 0.0, height - 1.0)
        if bounds is not None:
            self.bounds = bounds

    @classmethod
    def from_config(cls, cfg: Any) -> Camera:
        """Build from a mapping or any object with fields f, ku, kv, u0, v0, width, height and
        optionally skew_deg (default 90) and umin, umax, vmin, vmax (default the full image)."""

        def get(name: str, default: Any = None) -> Any:
            value = cfg.get(name) if isinstance(cfg, Mapping) else getattr(cfg, name, None)
            if value is None:
                if default is None:
                    raise ValueError(f"camera config is missing {name!r}")
                return default
            return value

        cam = cls(
            get("f"),
            get("ku"),
            get("kv"),
            get("u0"),
            get("v0"),
            get("width"),
            get("height"),
            math.radians(get("skew_deg", 90.0)),
        )
        umin, umax, vmin, vmax = cam.bounds
        cam.bounds = (get("umin", umin), get("umax", umax), get("vmin", vmin), get("vmax", vmax))
        return cam

    # ------------------------------------------------------------------ intrinsics
    @property
    def matrix(self) -> Array:
        """C of eq. 1, (3, 3)."""
        return np.array([[self._fx, self._s, self.u0], [0.0, self._fy, self.v0], [0.0, 0.0, 1.0]])

    @property
    def fx(self) -> float:
        """f·ku [pixels]."""
        return self._fx

    @property
    def fy(self) -> float:
        """f·kv / sin β [pixels]."""
        return self._fy

    @property
    def bounds(self) -> Bounds:
        """(umin, umax, vmin, vmax) [pixels] of the field-of-view constraint (eq. 6-7)."""
        return self._bounds

    @bounds.setter
    def bounds(self, value: Bounds) -> None:
        umin, umax, vmin, vmax = (float(b) for b in value)
        if not (umin < umax and vmin < vmax):
            raise ValueError(f"image bounds need umin < umax and vmin < vmax, got {value}")
        self._bounds = (umin, umax, vmin, vmax)

    # ------------------------------------------------------------------ projection
    def project(self, points: ArrayLike) -> Array:
        """Pixels (..., n, 2) of points (..., n, 3) in the camera frame: C·[X/Z, Y/Z, 1]ᵀ."""
        P = np.asarray(points, dtype=float)
        with np.errstate(divide="ignore", invalid="ignore"):
            x = P[..., 0] / P[..., 2]
            y = P[..., 1] / P[..., 2]
        return self.pixels(x, y)

    def pixels(self, x: Array, y: Array) -> Array:
        """Pixels (..., 2) of normalised coordinates x, y (...)."""
        uv = np.empty((*np.shape(x), 2))
        uv[..., 0] = self._fx * x + self._s * y + self.u0
        uv[..., 1] = self._fy * y + self.v0
        return uv

    @staticmethod
    def depths(points: ArrayLike) -> Array:
        """Z (..., n) of points (..., n, 3) in the camera frame."""
        return np.asarray(points, dtype=float)[..., 2].copy()

    def normalized(self, uv: ArrayLike) -> Array:
        """Normalised coordinates (..., n, 2) of pixels (..., n, 2): the first two rows of C⁻¹·[u, v, 1]ᵀ."""
        uv = np.asarray(uv, dtype=float)
        out = np.empty(uv.shape)
        out[..., 1] = (uv[..., 1] - self.v0) / self._fy
        out[..., 0] = (uv[..., 0] - self.u0 - self._s * out[..., 1]) / self._fx
        return out

    def in_image(self, uv: ArrayLike, margin: float = 0.0, Z: ArrayLike | None = None) -> NDArray[np.bool_]:
        """Mask (..., n): pixel inside the bounds shrunk by ``margin`` (and, when Z is given, Z > 0).

        NaN pixels are outside.
        """
        uv = np.asarray(uv, dtype=float)
        umin, umax, vmin, vmax = self._bounds
        u, v = uv[..., 0], uv[..., 1]
        mask = (u >= umin + margin) & (u <= umax - margin) & (v >= vmin + margin) & (v <= vmax - margin)
        if Z is not None:
            mask &= np.asarray(Z) > 0
        return mask

    # ------------------------------------------------------------------ interaction matrix
    def interaction_matrix(self, uv: ArrayLike, Z: ArrayLike) -> Array:
        """d(u, v)/dt per camera twist (vx, vy, vz, ωx, ωy, ωz) in the camera frame: (..., 2n, 6).

        Rows are u1, v1, u2, v2, …. With x, y = ``normalized(uv)``, the normalised point
        feature moves as ẋ = Lx·(v, ω),

            Lx = [[−1/Z, 0, x/Z, x·y, −(1+x²), y], [0, −1/Z, y/Z, 1+y², −x·y, −x]],

        and pixels as d(u, v)/dt = C[:2, :2]·ẋ, so the skew term enters the u rows.
        uv is (..., n, 2); Z is (..., n) or broadcastable to it.
        """
        xy = self.normalized(uv)
        x, y = xy[..., 0], xy[..., 1]
        return self.interaction_from_normalized(x, y, np.broadcast_to(np.asarray(Z, dtype=float), x.shape))

    def interaction_from_normalized(self, x: Array, y: Array, Z: Array) -> Array:
        """``interaction_matrix`` from normalised coordinates and depths, all (..., n): (..., 2n, 6)."""
        iz = 1.0 / Z
        xy = x * y
        L = np.zeros((*x.shape, 2, 6))
        L[..., 0, 0] = -iz
        L[..., 0, 2] = x * iz
        L[..., 0, 3] = xy
        L[..., 0, 4] = -(1.0 + x * x)
        L[..., 0, 5] = y
        L[..., 1, 1] = -iz
        L[..., 1, 2] = y * iz
        L[..., 1, 3] = 1.0 + y * y
        L[..., 1, 4] = -xy
        L[..., 1, 5] = -x
        if self._s != 0.0:
            L[..., 0, :] = self._fx * L[..., 0, :] + self._s * L[..., 1, :]
        else:
            L[..., 0, :] *= self._fx
        L[..., 1, :] *= self._fy
        return L.reshape(*x.shape[:-1], 2 * x.shape[-1], 6)

    def __repr__(self) -> str:
        return (
            f"Camera(f={self.f}, ku={self.ku}, kv={self.kv}, u0={self.u0}, v0={self.v0}, "
            f"width={self.width}, height={self.height}, skew={self.skew}, bounds={self._bounds})"
        )
