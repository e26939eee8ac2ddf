"""Motion bounds r_j: how far a point of the arm can move per unit of joint j (paper eq. 17-19).

``R[j, k]`` is a proven upper bound on |∂x/∂q_j| for every point x of body k's collision
geometry, over every configuration within the joint limits. With straight-line joint
interpolation a point x of body k moves with speed

    |ẋ| <= Σ_a |m_a|·|q̇_master(a)|·c_a(x),   c_a(x) = dist(x, axis_a) (revolute a), 1 (prismatic a)

summed over the bodies a on the way from the base to k (k included), with m_a the mimic
multiplier (1 for a plain joint). So over a segment it travels at most

    ℓ_k <= Σ_j R[j, k]·|Δq_j|,   R[j, k] = Σ_{a: master(a) = j} |m_a|·ρ[a, k]     (eq. 19, per body)

A prismatic joint moves every distal point by at most |Δq_j|: ρ[a, k] = 1. For a revolute
a, ρ[a, k] bounds the distance from axis a to body k, by the triangle inequality along the
tree path a = b_0, b_1, ..., b_n = k. Body b's origin p_b lies on its own axis and sits in
its parent's frame at O_b.t (revolute b) or O_b.t + O_b.R·a_b·q_b (prismatic b, |q_b| at
most the larger magnitude of its limits), so

    ρ[a, k] = max dist(p_{b_1}, axis_a) + Σ_{i=1}^{n-1} max |p_{b_{i+1}} − p_{b_i}| + max_{x ∈ body k} |x − p_k|

and ρ[a, a] = max_{x ∈ body a} dist(x, axis_a); all maxima from the geometry's support
points (exact for boxes, spheres and capsules; an upper bound otherwise). The bound holds
for configurations within the robot's joint limits (``Dcc.check`` refuses others when a
prismatic joint makes the bound depend on them).

The paper's r_j is the column maximum ``r = R.max(axis=1)`` over links j..N.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from planner.robot import BodyShape, Robot
from planner.transforms import Array


def _perp(v: Array, axis: Array) -> float:
    return float(np.linalg.norm(v - (v @ axis) * axis))


def motion_bounds(robot: Robot, shapes: Sequence[BodyShape]) -> Array:
    """R (dof, n_bodies): R[j, k] bounds the speed of body k's points per unit speed of joint j."""
    nb, dof = robot.n_bodies, robot.dof
    O = robot.joint_origins
    axes = robot.axes
    parent = robot.body_parent
    by_body: list[list[BodyShape]] = [[] for _ in range(nb)]
    for bs in shapes:
        if bs.body >= 0:
            by_body[bs.body].append(bs)
    reach = np.zeros(nb)  # max |x - p_k| over body k
    axial = np.zeros(nb)  # max dist(x, axis_k) over body k
    zero = np.zeros(3)
    for k in range(nb):
        if by_body[k]:
            reach[k] = max(bs.shape.max_distance_from(zero) for bs in by_body[k])
            axial[k] = max(bs.shape.max_distance_from_line(zero, axes[k]) for bs in by_body[k])
    # |q_b| bound per body from the limits of its master joint
    lo = robot.body_multiplier * robot.lower[robot.body_master] + robot.body_offset
    hi = robot.body_multiplier * robot.upper[robot.body_master] + robot.body_offset
    travel = np.where(robot.prismatic, np.maximum(np.abs(lo), np.abs(hi)), 0.0)
    if not np.all(np.isfinite(travel)):
        raise ValueError("a prismatic joint without finite limits has no motion bound")
    step = np.linalg.norm(O[:, :3, 3], axis=1) + travel  # max |p_b - p_parent(b)|
    direction = O[:, :3, :3] @ axes[:, :, None]  # a_b in the parent's frame, (nb, 3, 1)

    rho = np.zeros((nb, nb))
    for k in range(nb):
        if not by_body[k]:
            continue
        path = [k]
        while parent[path[-1]] >= 0:
            path.append(int(parent[path[-1]]))
        path.reverse()  # base side first: b_0 ... k
        for i, a in enumerate(path):
            if robot.prismatic[a]:
                rho[a, k] = 1.0
                continue
            if a == k:
                rho[a, k] = axial[k]
                continue
            b1 = path[i + 1]
            d = _perp(O[b1, :3, 3], axes[a]) + travel[b1] * _perp(direction[b1, :, 0], axes[a])
            rho[a, k] = d + float(sum(step[b] for b in path[i + 2 :])) + reach[k]
    R = np.zeros((dof, nb))
    for a in range(nb):
        R[robot.body_master[a]] += abs(robot.body_multiplier[a]) * rho[a]
    return R


def paper_radii(R: Array) -> Array:
    """The paper's r_j: greatest distance from axis j to any point of links j..N."""
    return R.max(axis=1)
