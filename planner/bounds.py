"""Motion bounds r_j: how far a point of the arm can be from joint j's axis (paper eq. 17-19).

``R[j, k]`` is a proven upper bound on the distance from the axis of joint j to any point of
body k's collision geometry (k >= j), over every configuration. With straight-line joint
interpolation a point x of body k moves with speed |ẋ| <= Σ_j |q̇_j|·dist(x, axis_j), so
over a segment it travels at most

    ℓ_k <= Σ_{j<=k} R[j, k]·|Δq_j|                                         (eq. 19, per body)

The paper's r_j is the column maximum ``r = R.max(axis=1)`` over links j..N.

Construction (triangle inequality along the chain): let p_i be the origin of body i's
frame, which lies on joint i's axis. Body i+1's origin is fixed in body i's frame, so its
distance to axis i and its distance to p_i are constants. For k > j

    R[j, k] = dist(p_{j+1}, axis_j) + Σ_{i=j+1}^{k-1} |p_{i+1} − p_i| + max_{x ∈ body k} |x − p_k|

and R[j, j] = max_{x ∈ body j} dist(x, axis_j), both computed from the geometry's support
points (exact for boxes, spheres and capsules; an upper bound otherwise).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from planner.robot import BodyShape, Robot
from planner.transforms import Array


def motion_bounds(robot: Robot, shapes: Sequence[BodyShape]) -> Array:
    """R (dof, dof): R[j, k] bounds the distance from joint j's axis to body k (0 where k < j)."""
    n = robot.dof
    origins = robot.joint_origins[:, :3, 3]  # p_k in body k-1's frame
    axes = robot.axes
    by_body: list[list[BodyShape]] = [[] for _ in range(n)]
    for bs in shapes:
        if bs.body >= 0:
            by_body[bs.body].append(bs)
    reach = np.zeros(n)  # max |x - p_k| over body k
    axial = np.zeros(n)  # max dist(x, axis_k) over body k
    zero = np.zeros(3)
    for k in range(n):
        if by_body[k]:
            reach[k] = max(bs.shape.max_distance_from(zero) for bs in by_body[k])
            axial[k] = max(bs.shape.max_distance_from_line(zero, axes[k]) for bs in by_body[k])
    link_len = np.linalg.norm(origins, axis=1)  # |p_{i} - p_{i-1}|, index i
    R = np.zeros((n, n))
    for j in range(n):
        R[j, j] = axial[j]
        if j + 1 < n:
            p = origins[j + 1]
            off_axis = float(np.linalg.norm(p - (p @ axes[j]) * axes[j]))
            chain = off_axis
            for k in range(j + 1, n):
                if k > j + 1:
                    chain += link_len[k]
                R[j, k] = chain + reach[k] if by_body[k] else 0.0
    return R


def paper_radii(R: Array) -> Array:
    """The paper's r_j: greatest distance from axis j to any point of links j..N."""
    return R.max(axis=1)
