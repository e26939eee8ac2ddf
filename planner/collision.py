"""The collision world: the robot's bodies against the cell's obstacles, in FCL.

Two measured FCL pitfalls shape this module (tests/test_collision.py checks both):

- Between two flat-faced shapes (box, cylinder, mesh) with parallel faces or edges,
  FCL's distance can be centimetres too large. The robot therefore gets swept-sphere
  shapes only (spheres and capsules; any other shape is replaced by the capsule that
  bounds it, ``Shape.swept_sphere``): conservative, never optimistic.
- For a capsule and a box FCL is accurate to about 1e-4 m when called as
  (capsule, box), but up to 1.1 cm too large as (box, capsule), the order in which its
  broad-phase manager may call it. So pairs are sent to FCL directly, robot shape first,
  and the broad phase is done here: each robot shape is covered by a few spheres, each
  obstacle by its oriented bounding box, which gives cheap lower bounds; a pair goes to
  FCL only when its bound could still lower the body's minimum.

``distance`` is signed (negative: penetration depth). ``distance_tolerance`` is what
FCL's distance may exceed the truth by; DCC subtracts it. Self-collision between bodies
that are neither adjacent (the same body, or parent and child in the body tree) nor listed
as ignored is an option.
"""

from __future__ import annotations

from collections.abc import Sequence

import fcl
import numpy as np

from planner.cell import Cell
from planner.robot import BodyShape, Robot
from planner.shapes import Shape
from planner.transforms import Array

DISTANCE_TOLERANCE = 2e-4  # m: twice the worst over-estimate measured for (capsule, box)


def _obstacle_shapes(cell: Cell) -> list[Shape]:
    return [Shape(o.shape, tuple(o.size), o.pose.matrix(), o.name) for o in cell.obstacles]


class CollisionWorld:
    def __init__(
        self,
        robot: Robot,
        obstacles: Sequence[Shape],
        margin: float = 0.0,
        self_collision: bool = False,
        ignore_pairs: Sequence[Sequence[str]] = (),
        distance_tolerance: float = DISTANCE_TOLERANCE,
    ) -> None:
        self.robot = robot
        self.margin = float(margin)
        self.distance_tolerance = float(distance_tolerance)
        self.obstacles = list(obstacles)
        self._obstacle_objs = [fcl.CollisionObject(s.fcl_geometry(), _fcl_tf(s.origin)) for s in self.obstacles]
        moving = [BodyShape(bs.body, bs.link, bs.shape.swept_sphere()) for bs in robot.shapes if bs.body >= 0]
        self.shapes = moving
        self._objs = [fcl.CollisionObject(bs.shape.fcl_geometry(), fcl.Transform()) for bs in moving]
        self._shape_body = np.array([bs.body for bs in moving], dtype=int)
        self._offsets = np.array([bs.shape.origin for bs in moving]).reshape(-1, 4, 4)
        self._dreq = fcl.DistanceRequest(enable_signed_distance=True)
        self._creq = fcl.CollisionRequest()
        spheres = [(i, c, r) for i, bs in enumerate(moving) for c, r in _cover_spheres(bs.shape)]
        self._sphere_shape = np.array([i for i, _, _ in spheres], dtype=int)
        self._sphere_centre = np.array([c for _, c, _ in spheres]).reshape(-1, 3)
        self._rho = np.array([r for _, _, r in spheres])
        self._sphere_start = np.searchsorted(self._sphere_shape, np.arange(len(moving)))
        obb = [_obstacle_obb(o) for o in self.obstacles]
        self._ob_R = np.array([R for R, _, _ in obb]).reshape(-1, 3, 3)
        self._ob_t = np.array([t for _, t, _ in obb]).reshape(-1, 3)
        self._ob_h = np.array([h for _, _, h in obb]).reshape(-1, 3)
        self._bodies_with_shapes = np.unique(self._shape_body)
        self.self_collision = self_collision
        self._self_pairs: list[tuple[int, int]] = []
        base = [BodyShape(bs.body, bs.link, bs.shape.swept_sphere()) for bs in robot.shapes if bs.body < 0]
        self._base_objs = [fcl.CollisionObject(bs.shape.fcl_geometry(), _fcl_tf(bs.shape.origin)) for bs in base]
        if self_collision:
            ignored = {frozenset(p) for p in ignore_pairs}
            all_shapes = moving + base
            parent = robot.body_parent

            def adjacent(x: int, y: int) -> bool:  # the same body, or joined by one joint
                return x == y or (x >= 0 and parent[x] == y) or (y >= 0 and parent[y] == x)

            for a in range(len(moving)):
                for b in range(a + 1, len(all_shapes)):
                    sa, sb = all_shapes[a], all_shapes[b]
                    if adjacent(sa.body, sb.body) or frozenset((sa.link, sb.link)) in ignored:
                        continue
                    self._self_pairs.append((a, b))

    @classmethod
    def from_cell(cls, cell: Cell, robot: Robot | None = None) -> CollisionWorld:
        robot = robot or Robot.from_cell(cell)
        c = cell.collision
        return cls(robot, _obstacle_shapes(cell), c.margin, c.self_collision, c.ignore_pairs)

    @property
    def n_bodies(self) -> int:
        return self.robot.n_bodies

    @property
    def shape_body(self) -> Array:
        return self._shape_body

    # -------------------------------------------------------------------- posing
    def shape_poses(self, Q: Array) -> Array:
        """World poses of every moving shape: (n_shapes, 4, 4) for q, (M, n_shapes, 4, 4) for Q."""
        Tb = self.robot.body_transforms(Q)
        return Tb[..., self._shape_body, :, :] @ self._offsets

    def _pose_one(self, s: int, T: Array) -> None:
        self._objs[s].setTransform(fcl.Transform(T[:3, :3], T[:3, 3]))

    def lower_bounds(self, shape_poses: Array) -> Array:
        """(n_shapes, n_obstacles) lower bounds on each shape-obstacle distance.

        Each shape is covered by spheres (c_i, ρ_i) (``_cover_spheres``), and
        dist(shape, obstacle) >= min_i dist(c_i, OBB(obstacle)) − ρ_i, with OBB the
        obstacle's oriented bounding box.
        """
        Ts = shape_poses[..., self._sphere_shape, :, :]
        c = (Ts[..., :3, :3] @ self._sphere_centre[:, :, None])[..., 0] + Ts[..., :3, 3]
        rel = c[..., :, None, :] - self._ob_t
        local = (rel[..., None, :] @ self._ob_R)[..., 0, :]
        excess = np.maximum(np.abs(local) - self._ob_h, 0.0)
        per_sphere = np.sqrt((excess * excess).sum(axis=-1)) - self._rho[:, None]
        return np.minimum.reduceat(per_sphere, self._sphere_start, axis=-2)

    # ------------------------------------------------------------------- queries
    def body_distances(self, q: Array) -> Array:
        """Per moving body, its smallest signed distance to any obstacle (inf for bodies
        without shapes, or with no obstacles): exactly the minimum of FCL's pair distances,
        with pairs whose lower bound cannot beat the body's best left out. A penetrating
        body gets a negative value, not necessarily its deepest penetration. With
        self-collision on, each self pair's distance counts for both bodies."""
        out = np.full(self.n_bodies, np.inf)
        poses = self.shape_poses(q)
        n_ob = len(self._obstacle_objs)
        if n_ob:
            lbs = self.lower_bounds(poses).ravel()
            body = self._shape_body
            posed = [False] * len(self._objs)
            worst = np.inf
            for idx in np.argsort(lbs).tolist():
                bound = lbs[idx]
                if bound >= worst:
                    break
                s, o = divmod(idx, n_ob)
                b = body[s]
                if bound >= out[b]:
                    continue
                if not posed[s]:
                    self._pose_one(s, poses[s])
                    posed[s] = True
                d = fcl.distance(self._objs[s], self._obstacle_objs[o], self._dreq, fcl.DistanceResult())
                if d < out[b]:
                    out[b] = d
                    worst = out[self._bodies_with_shapes].max()
        if self._self_pairs:
            for s in range(len(self._objs)):
                self._pose_one(s, poses[s])
            objs = self._objs + self._base_objs
            nb = len(self._objs)
            for a, b in self._self_pairs:
                dist = fcl.distance(objs[a], objs[b], self._dreq, fcl.DistanceResult())
                out[self._shape_body[a]] = min(out[self._shape_body[a]], dist)
                if b < nb:
                    out[self._shape_body[b]] = min(out[self._shape_body[b]], dist)
        return out

    def distance(self, q: Array) -> float | Array:
        """Smallest robot-obstacle (and, if enabled, self) distance [m]; negative when overlapping.

        q (dof,) gives a float; Q (M, dof) gives (M,).
        """
        q = np.asarray(q, dtype=float)
        if q.ndim == 2:
            return np.array([self.body_distances(x).min() for x in q])
        return float(self.body_distances(q).min())

    def collides(self, q: Array, exhaustive: bool = False) -> bool | Array:
        """True where the robot touches an obstacle (or itself, if enabled). Q (M, dof) gives (M,).

        Pairs whose lower bound is positive cannot touch and are skipped, unless
        ``exhaustive``: then every robot-shape/obstacle pair goes to FCL's collision test.
        """
        q = np.asarray(q, dtype=float)
        if q.ndim == 2:
            poses_all = self.shape_poses(q)
            if exhaustive or self._self_pairs or not len(self._obstacle_objs):
                return np.array([self._collides_posed(p, exhaustive) for p in poses_all], dtype=bool)
            lbs = self.lower_bounds(poses_all)
            out = np.zeros(len(q), dtype=bool)
            for i in np.nonzero((lbs <= 0.0).any(axis=(1, 2)))[0]:
                out[i] = self._collides_posed(poses_all[i], False, lbs[i])
            return out
        return self._collides_posed(self.shape_poses(q), exhaustive)

    def _collides_posed(self, poses: Array, exhaustive: bool, lb: Array | None = None) -> bool:
        n_ob = len(self._obstacle_objs)
        if n_ob:
            if exhaustive:
                pairs = [(s, o) for s in range(len(self._objs)) for o in range(n_ob)]
            else:
                pairs = np.argwhere((self.lower_bounds(poses) if lb is None else lb) <= 0.0).tolist()
            posed = set()
            for s, o in pairs:
                if s not in posed:
                    self._pose_one(s, poses[s])
                    posed.add(s)
                if fcl.collide(self._objs[s], self._obstacle_objs[o], self._creq, fcl.CollisionResult()):
                    return True
        if self._self_pairs:
            for s in range(len(self._objs)):
                self._pose_one(s, poses[s])
            objs = self._objs + self._base_objs
            for a, b in self._self_pairs:
                if fcl.collide(objs[a], objs[b], self._creq, fcl.CollisionResult()):
                    return True
        return False


def _fcl_tf(T: Array) -> fcl.Transform:
    return fcl.Transform(T[:3, :3], T[:3, 3])


def _cover_spheres(shape: Shape, per_radius: float = 2.0) -> list[tuple[Array, float]]:
    """Spheres (centre in the shape's own frame, radius) whose union covers a sphere or
    capsule: m centres along its z axis, each of radius r + L / (2m)."""
    r = shape.size[0]
    if shape.kind == "sphere":
        return [(np.zeros(3), r)]
    length = shape.size[1]
    m = max(1, int(np.ceil(length / (per_radius * r))))
    zs = (np.arange(m) + 0.5) / m * length - length / 2.0
    return [(np.array([0.0, 0.0, z]), r + length / (2.0 * m)) for z in zs]


def _obstacle_obb(shape: Shape) -> tuple[Array, Array, Array]:
    """(R, t, half extents) of an oriented box that contains the obstacle."""
    if shape.kind == "box":
        h = np.asarray(shape.size, dtype=float) / 2.0
    elif shape.kind == "sphere":
        h = np.full(3, shape.size[0])
    elif shape.kind == "cylinder":
        h = np.array([shape.size[0], shape.size[0], shape.size[1] / 2.0])
    elif shape.kind == "capsule":
        h = np.array([shape.size[0], shape.size[0], shape.size[1] / 2.0 + shape.size[0]])
    else:
        P = shape.local_support_points()
        centre = (P.max(axis=0) + P.min(axis=0)) / 2.0
        T = shape.origin.copy()
        T[:3, 3] = T[:3, :3] @ centre + T[:3, 3]
        return T[:3, :3], T[:3, 3], (P.max(axis=0) - P.min(axis=0)) / 2.0
    return shape.origin[:3, :3], shape.origin[:3, 3], h
