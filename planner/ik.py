"""Inverse kinematics within joint limits and collision free, and the cell's goal configuration.

The controlled frame is the tip link frame times ``offset`` (the camera: ``eTc``). For a
target pose ``T* = (R*, p*)`` and the current pose ``T(q) = (R, p)`` the pose error is::

    e(q) = [ p* − p ;  log(R* · Rᵀ) ]   ∈ R⁶   (base frame; log = rotation vector, |·| ≤ π)

and, to first order, ``de/dq ≈ −J(q)`` with ``J`` the geometric Jacobian (6, dof) of the
controlled frame's origin (rows vx vy vz ωx ωy ωz). The approximation is exact for the
position rows and for the orientation rows at e = 0, which is all Gauss–Newton needs
for its quadratic convergence near a solution.

Solver: projected Levenberg–Marquardt, run on every seed at once (numpy-batched)::

    Δq = (JᵀJ + λ I)⁻¹ Jᵀ e,    q' = Π(q + Δq)

with Π clipping into ``[lower, upper]``, except that a joint whose range spans a full
turn (the A465's joints 4 and 6, ±180°) wraps around instead: q and q ± 2π are the
same pose, and clipping there strands seeds at ±180° (it cut the share of random seeds
that converge from about half to a third). q' is accepted, and λ shrunk, when
|e(q')| < |e(q)|; otherwise λ grows. A seed stops when both tolerances hold, when λ
exceeds its ceiling, when ten iterations lowered |e|² by less than a fifth (stuck at a
limit or in a local minimum: a fresh seed is the better use of the time), or after
``max_iterations``.

Measured on the paper-experiment goal (32 random seeds, analytic Jacobian in both):
this solver takes about 10 ms and brings 15 seeds to the pose; ``scipy.optimize.
least_squares`` (bounded ``trf``, seed by seed) takes about 200 ms and brings 12.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from planner.cell import Cell
from planner.collision import CollisionWorld
from planner.robot import Robot
from planner.transforms import Array, inv_transform

POSITION_TOL = 1e-4
ORIENTATION_TOL = 1e-3
_DISTINCT_TOL = 1e-2
_LAMBDA0 = 1e-2
_LAMBDA_MIN = 1e-9
_LAMBDA_MAX = 1e6
_STALL_WINDOW = 10
_STALL_DROP = 0.2
_TWO_PI = 2.0 * np.pi


@dataclass
class IkResult:
    """Outcome of :func:`solve_ik`.

    ``q`` is the preferred valid solution (None if there is none) and ``solutions`` every
    distinct valid one, preferred first (see :func:`solve_ik` for the order). The errors
    and ``clearance`` describe ``q``; without a valid solution they describe the attempt
    that came closest to the pose, so a failure can say how far off it was. ``clearance``
    is the signed distance to the obstacles [m] (inf without a world, nan if unknown).
    ``tried`` counts the seeds run; ``converged`` the distinct configurations that reached
    the pose within the limits, before the collision test.
    """

    q: Array | None
    solutions: list[Array] = field(default_factory=list)
    position_error: float = math.inf
    orientation_error: float = math.inf
    clearance: float = math.nan
    tried: int = 0
    converged: int = 0

    @property
    def ok(self) -> bool:
        return self.q is not None


def rotation_vector(R: Array) -> Array:
    """log(R) as a rotation vector (..., 3) for rotations (..., 3, 3), angle in [0, π].

    θ = arccos((tr R − 1)/2) and r = θ/(2 sin θ) · vee(R − Rᵀ); within 0.15 rad of π, where
    that quotient loses precision, scipy's quaternion route is used instead.
    """
    v = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], axis=-1)
    c = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    theta = np.arccos(c)
    s = np.sin(theta)
    small = theta < 1e-6
    scale = np.where(small, 0.5, theta / (2.0 * np.where(small, 1.0, s)))
    out = v * scale[..., None]
    near_pi = theta > np.pi - 0.15
    if np.any(near_pi):
        out[near_pi] = Rotation.from_matrix(R[near_pi]).as_rotvec()
    return out


def pose_error(target: Array, current: Array) -> Array:
    """e = [p* − p, log(R*·Rᵀ)] (6,) for (4, 4) poses, or (M, 6) for (M, 4, 4) ``current``."""
    dp = target[:3, 3] - current[..., :3, 3]
    dR = target[:3, :3] @ np.swapaxes(current[..., :3, :3], -1, -2)
    return np.concatenate([dp, rotation_vector(dR)], axis=-1)


def _into_limits(Q: Array, lower: Array, upper: Array) -> Array:
    """Joints whose range spans a full turn wrap around (q and q ± 2π are one pose); others clip."""
    full = upper - lower >= _TWO_PI - 1e-9
    outside = (Q < lower) | (Q > upper)
    Q = np.where(full & outside, lower + np.mod(Q - lower, _TWO_PI), Q)
    return np.clip(Q, lower, upper)


def _lm_batch(
    robot: Robot,
    target: Array,
    offset: Array | None,
    Q: Array,
    position_tol: float,
    orientation_tol: float,
    max_iterations: int,
) -> tuple[Array, Array, Array]:
    """Projected LM from every row of Q (M, dof): final Q, position and orientation errors (M,).

    A seed also stops when, over a window of iterations, its squared error fell by less
    than a fraction ``_STALL_DROP``: it is sliding along a limit or sitting in a local
    minimum, and a fresh seed is a better use of the time.
    """
    lo, hi = robot.lower, robot.upper
    Q = _into_limits(np.array(Q, dtype=float), lo, hi)
    T, J = robot.pose_and_jacobian(Q, offset=offset)
    E = pose_error(target, T)
    cost = np.einsum("mi,mi->m", E, E)
    lam = np.full(len(Q), _LAMBDA0)
    eye = np.eye(robot.dof)

    def finished(E: Array, lam: Array) -> Array:
        reached = (np.linalg.norm(E[:, :3], axis=1) <= position_tol) & (
            np.linalg.norm(E[:, 3:], axis=1) <= orientation_tol
        )
        return reached | (lam > _LAMBDA_MAX)

    active = ~finished(E, lam)
    checkpoint = cost.copy()
    for it in range(1, max_iterations + 1):
        idx = np.flatnonzero(active)
        if idx.size == 0:
            break
        Ja, Ea = J[idx], E[idx]
        Jt = np.swapaxes(Ja, 1, 2)
        A = Jt @ Ja + lam[idx, None, None] * eye
        g = np.einsum("mij,mj->mi", Jt, Ea)
        Qn = _into_limits(Q[idx] + np.linalg.solve(A, g[..., None])[..., 0], lo, hi)
        Tn, Jn = robot.pose_and_jacobian(Qn, offset=offset)
        En = pose_error(target, Tn)
        cn = np.einsum("mi,mi->m", En, En)
        better = cn < cost[idx]
        acc = idx[better]
        Q[acc], J[acc], E[acc], cost[acc] = Qn[better], Jn[better], En[better], cn[better]
        lam[acc] = np.maximum(lam[acc] / 3.0, _LAMBDA_MIN)
        lam[idx[~better]] *= 4.0
        active[idx] = ~finished(E[idx], lam[idx])
        if it % _STALL_WINDOW == 0:
            active &= cost < (1.0 - _STALL_DROP) * checkpoint
            checkpoint = cost.copy()
    return Q, np.linalg.norm(E[:, :3], axis=1), np.linalg.norm(E[:, 3:], axis=1)


def solve_ik(
    robot: Robot,
    target_pose: Array,
    *,
    offset: Array | None = None,
    world: CollisionWorld | None = None,
    seeds: int = 32,
    initial: Sequence[Array] | None = None,
    prefer: Array | None = None,
    rng: int | np.random.Generator | None = 0,
    position_tol: float = POSITION_TOL,
    orientation_tol: float = ORIENTATION_TOL,
    max_iterations: int = 100,
) -> IkResult:
    """Joint configurations within limits at which ``tip · offset`` is at ``target_pose``.

    ``target_pose`` (4, 4) is in the base frame; ``offset`` (4, 4) is the controlled frame
    in the tip link frame (the camera: ``eTc = inv(cTe)``; None is the tip itself). A
    solution has position error ≤ ``position_tol`` [m], rotation angle error ≤
    ``orientation_tol`` [rad], lies within ``[robot.lower, robot.upper]`` and, if ``world``
    is given, has ``world.distance(q) > world.margin``.

    Seeds, in this order: ``initial``, then ``prefer`` (so its own IK branch is always
    explored), then ``seeds`` configurations drawn uniformly within the limits from
    ``rng`` (an int seed gives reproducible results). All are run; distinct solutions
    (differing by more than 0.01 rad in some joint) are kept.

    Order of ``solutions``: with ``prefer``, nearest to ``prefer`` first (Euclidean
    joint distance), ties by larger clearance; without it, largest clearance first.
    Clearance beyond the margin is a constraint, not an objective: for servoing, the
    useful goal is the one in the same IK branch as the start (elbow, shoulder and wrist
    flips give the same camera pose, hence zero image error, at every branch, but the
    servo only ever reaches the branch it can get to locally; a far branch would make the
    roadmap corridor demand a reconfiguration the image error never asks for).
    """
    lo, hi = robot.lower, robot.upper
    gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    starts = [np.asarray(q, dtype=float).reshape(robot.dof) for q in (initial or ())]
    if prefer is not None:
        prefer = np.asarray(prefer, dtype=float).reshape(robot.dof)
        starts.append(prefer)
    Q0 = np.vstack([np.empty((0, robot.dof)), *starts, gen.uniform(lo, hi, size=(seeds, robot.dof))])
    tried = len(Q0)
    if tried == 0:
        return IkResult(None)
    target = np.asarray(target_pose, dtype=float)
    Q, pe, oe = _lm_batch(robot, target, offset, Q0, position_tol, orientation_tol, max_iterations)

    reached = (pe <= position_tol) & (oe <= orientation_tol)
    distinct: list[int] = []
    for i in np.flatnonzero(reached)[np.argsort(pe[reached] + oe[reached], kind="stable")]:
        if all(np.max(np.abs(Q[i] - Q[j])) > _DISTINCT_TOL for j in distinct):
            distinct.append(int(i))
    clear = {i: (math.inf if world is None else float(world.distance(Q[i]))) for i in distinct}
    margin = -math.inf if world is None else world.margin
    valid = [i for i in distinct if clear[i] > margin]

    if prefer is not None:
        valid.sort(key=lambda i: (float(np.linalg.norm(Q[i] - prefer)), -clear[i]))
    else:
        valid.sort(key=lambda i: -clear[i])

    if valid:
        b = valid[0]
        return IkResult(
            Q[b].copy(), [Q[i].copy() for i in valid], float(pe[b]), float(oe[b]), clear[b], tried, len(distinct)
        )
    if distinct:
        b = max(distinct, key=lambda i: clear[i])
        return IkResult(None, [], float(pe[b]), float(oe[b]), clear[b], tried, len(distinct))
    b = int(np.argmin(pe / position_tol + oe / orientation_tol))
    return IkResult(None, [], float(pe[b]), float(oe[b]), math.nan, tried, 0)


def goal_configuration(
    cell: Cell,
    robot: Robot | None = None,
    world: CollisionWorld | None = None,
    prefer: Array | None = None,
    **kwargs: Any,
) -> IkResult:
    """The configuration that puts the camera at the desired pose relative to the *estimated* target.

    Camera goal in the base frame: ``bTc* = bTo_est · oTc*`` (``cell.target.estimate``,
    ``cell.desired.camera_pose``), reached by the tip frame times ``eTc = inv(cTe)``
    (``cell.camera.mount``). The robot and collision world default to the cell's, and
    ``prefer`` to the start ``cell.q0`` (see :func:`solve_ik` for why). Further keyword
    arguments go to :func:`solve_ik`.

    Raises ValueError when the cell gives the desired image as features only (then the
    goal configuration must come from elsewhere, e.g. a desired camera pose recovered
    from the features and the target model by PnP, or the configuration where a servo
    run converged), or when no valid configuration is found.
    """
    where = f"cell {cell.name!r}" + (f" ({cell.source})" if cell.source else "")
    if cell.desired.camera_pose is None:
        raise ValueError(
            f"{where}: the desired image is given as desired.features only, so there is no desired camera pose "
            "to invert; the goal configuration must come from elsewhere (a camera pose recovered from the features "
            "and the target model, e.g. by PnP, or the configuration a servo run converged to)"
        )
    if robot is None:
        robot = world.robot if world is not None else Robot.from_cell(cell)
    if world is None:
        world = CollisionWorld.from_cell(cell, robot)
    if prefer is None:
        prefer = cell.q0
    target = cell.target.estimate.matrix() @ cell.desired.camera_pose.matrix()
    eTc = inv_transform(cell.camera.mount.matrix())
    res = solve_ik(robot, target, offset=eTc, world=world, prefer=prefer, **kwargs)
    if not res.ok:
        if res.converged:
            why = (
                f"{res.converged} distinct configuration(s) reach the pose within the joint limits, but none with "
                f"clearance above the margin {world.margin:g} m (best clearance {res.clearance:.4g} m)"
            )
        else:
            why = (
                f"none reached the pose within the joint limits; best position error {res.position_error:.3g} m, "
                f"orientation error {res.orientation_error:.3g} rad"
            )
        raise ValueError(
            f"{where}: no collision-free configuration within the joint limits puts the camera at "
            f"bTo_est·oTc_desired (xyz {np.round(target[:3, 3], 4).tolist()} m in the base frame): "
            f"tried {res.tried} seeds; {why}"
        )
    return res
