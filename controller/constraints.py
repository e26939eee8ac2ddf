"""MPC constraints, each a small piece that adds rows to one QP (the way pink's limits do).

The decision vector is u = (q̇_0, …, q̇_{Nc−1}); the prediction is q_i = q_0 + B_i·u for
i = 1..H (H = Np − 1), with B_i = dt·(block sums, inputs held after Nc). A piece returns,
at the current iterate u, either simple bounds on u or linear rows in the step δ:

    lo <= A·δ <= hi       (δ = u_next − u)

Linear constraints (joint limits, boxes, velocity) are exact; the field of view is
linearised through the image Jacobian. When Nc = 1 every B_i is i·dt·I, so a box on all
predicted configurations is just a bound on u: the intersection over i of
[(lo − q_0) / (i·dt), (hi − q_0) / (i·dt)].
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from planner.transforms import Array


@dataclass
class Iterate:
    """The prediction at u: what every constraint and the cost need."""

    u: Array  # (nu,)
    q0: Array  # (dof,)
    q: Array  # (H, dof) predicted configurations q_1..q_H
    B: Array  # (H, dof, nu): ∂q_i/∂u
    uv: Array  # (H, n, 2) corrected predicted features (model + disturbance)
    duv: Array  # (H, 2n, nu): ∂uv_i/∂u, rows u1, v1, u2, …
    depth: Array  # (H, n)
    tracked: Array  # (n,) bool: in the cost
    seen: Array | None = None  # (n,) bool: in the field of view (tracked, or untracked with a known model error); None: ``tracked``

    @property
    def in_view(self) -> Array:
        """The features the field of view constrains."""
        return self.tracked if self.seen is None else self.seen


class Constraint(Protocol):
    name: str

    def bounds(self, it: Iterate) -> tuple[Array, Array] | None:
        """Simple bounds (lb, ub) on u, or None."""

    def rows(self, it: Iterate) -> tuple[Array, Array, Array] | None:
        """(A, lo, hi) on δ, or None."""


_STEPS: tuple = (None, None)  # (B, its diagonal), replaced whole: threads see one consistent pair


def _steps(B: Array) -> Array:
    """(H, dof) diagonal of each B_i (i·dt when Nc = 1), kept for the last B asked (an MPC's is fixed)."""
    global _STEPS
    last = _STEPS
    if last[0] is B:
        return last[1]
    steps = np.einsum("hjj->hj", B)
    _STEPS = (B, steps)
    return steps


def _box_on_path(it: Iterate, lo: Array, hi: Array, single_input: bool) -> tuple[tuple[Array, Array] | None, tuple[Array, Array, Array] | None]:
    if single_input:
        steps = _steps(it.B)
        lb = ((lo - it.q0) / steps).max(axis=0)
        ub = ((hi - it.q0) / steps).min(axis=0)
        return (lb, ub), None
    A = it.B.reshape(-1, it.B.shape[-1])
    qv = it.q.reshape(-1)
    return None, (A, np.tile(lo, len(it.q)) - qv, np.tile(hi, len(it.q)) - qv)


class JointLimits:
    """lower <= q_i <= upper at every predicted step (eq. 4)."""

    name = "joint"

    def __init__(self, lower: Array, upper: Array, nc: int) -> None:
        self.lower, self.upper, self.single = lower, upper, nc == 1

    def bounds(self, it: Iterate) -> tuple[Array, Array] | None:
        return _box_on_path(it, self.lower, self.upper, self.single)[0]

    def rows(self, it: Iterate) -> tuple[Array, Array, Array] | None:
        return None if self.single else _box_on_path(it, self.lower, self.upper, False)[1]


class RegionLimits(JointLimits):
    """q_i inside a certified collision-free box at every predicted step (eq. 8 → eq. 20)."""

    name = "region"


class VelocityLimits:
    """|q̇| <= q̇_max for every input (eq. 5)."""

    name = "velocity"

    def __init__(self, limit: Array, nc: int) -> None:
        self.limit = np.tile(limit, nc)

    def bounds(self, it: Iterate) -> tuple[Array, Array] | None:
        return -self.limit, self.limit

    def rows(self, it: Iterate) -> None:
        return None


def image_bounds(bounds: tuple[float, float, float, float], margin: float) -> tuple[Array, Array]:
    """(lower, upper) pixel bounds (2,) of the image (umin, umax, vmin, vmax) less ``margin``:
    (umin + m, vmin + m), (umax − m, vmax − m)."""
    umin, umax, vmin, vmax = bounds
    return np.array([umin + margin, vmin + margin]), np.array([umax - margin, vmax - margin])


class FieldOfView:
    """Every feature the iterate marks ``in_view`` (tracked ones, and untracked ones whose
    last model error is known: their prediction is the model plus that error) inside the
    image bounds, less a margin, at every predicted step (eq. 6-7), linearised:
    bound − uv_i <= ∂uv_i/∂u · δ.

    A feature already outside the margin must not get worse: its bound is relaxed to
    ``current`` (per feature and coordinate; NaN: no relaxation), so the problem stays
    feasible. The caller decides what "current" is; ``MpcServo`` passes a ceiling that
    never moves outward while the feature stays in the margin band, so model errors cannot
    walk a feature out step by step.
    """

    name = "fov"

    def __init__(self, bounds: tuple[float, float, float, float], margin: float, current: Array | None = None) -> None:
        self.lo, self.hi = image_bounds(bounds, margin)
        self.current = current

    def bounds(self, it: Iterate) -> None:
        return None

    def rows(self, it: Iterate) -> tuple[Array, Array, Array] | None:
        keep, lo, hi = self._limits(it)
        if keep is None:
            return None
        H = it.uv.shape[0]
        if lo.shape[1] == 2 * it.uv.shape[1]:  # every feature tracked
            uv = it.uv.reshape(H, -1)
            A = it.duv.reshape(-1, it.duv.shape[-1])
        else:
            uv = it.uv.reshape(H, -1)[:, keep]
            A = it.duv[:, keep, :].reshape(-1, it.duv.shape[-1])
        return A, (lo - uv).ravel(), (hi - uv).ravel()

    def _limits(self, it: Iterate) -> tuple[Array | None, Array, Array]:
        """(row mask, lower, upper pixel bounds (H, kept rows)) for the iterate's in-view set
        and horizon; they depend on nothing else, so they are kept for the next iterate."""
        cached = getattr(self, "_cached", None)
        mask = it.in_view
        if cached is not None and cached[0] is mask and cached[1] == it.uv.shape:
            return cached[3]
        key = (it.uv.shape, mask.tobytes())
        if cached is not None and cached[2] == key:
            self._cached = (mask, it.uv.shape, key, cached[3])
            return cached[3]
        keep = mask.repeat(2)
        if not keep.any():
            out: tuple[Array | None, Array, Array] = (None, np.zeros(0), np.zeros(0))
        else:
            H, n = it.uv.shape[:2]
            if self.current is not None:  # the same bounds at every predicted step: per feature (n, 2), then repeated
                finite = np.isfinite(self.current)
                lo = np.minimum(self.lo, np.where(finite, self.current, self.lo))
                hi = np.maximum(self.hi, np.where(finite, self.current, self.hi))
            else:
                lo, hi = np.tile(self.lo, (n, 1)), np.tile(self.hi, (n, 1))
            out = (keep, lo.reshape(-1)[keep][None].repeat(H, axis=0), hi.reshape(-1)[keep][None].repeat(H, axis=0))
        self._cached = (mask, it.uv.shape, key, out)
        return out

    def violation(self, it: Iterate) -> float:
        """Largest excursion [px] of a constrained predicted feature outside the (relaxed) bounds."""
        return self.excess(self.rows(it))

    @staticmethod
    def excess(rows: tuple[Array, Array, Array] | None) -> float:
        """``violation`` from the piece's ``rows(it)``."""
        if rows is None:
            return 0.0
        _, lo, hi = rows
        return float(max(lo.max(initial=0.0), (-hi).max(initial=0.0), 0.0))
