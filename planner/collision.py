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

No FCL call may crash or spin: FCL segfaults on sizes like 1e300 and its
penetration solver (EPA) runs for seconds or forever on curved shapes nested inside one
another (a 5 cm sphere concentric with a 1 m sphere; a robot capsule coaxial with a 0.5 m
capsule obstacle). So

- every obstacle is checked at construction (sizes in [``MIN_SIZE_M``, ``MAX_SIZE_M``],
  a finite rigid pose within ``MAX_REACH_M`` of the base), whether it comes from a cell or
  from code, and read back from FCL afterwards: it must be there, finite, and contain its
  own centre (``ObstacleError`` otherwise);
- a robot shape (sphere or capsule) against a sphere or capsule obstacle, and every
  self-collision pair, is computed in closed form: for cores (points or segments) s₁, s₂
  and radii r₁, r₂, d = dist(s₁, s₂) − r₁ − r₂, which is also the exact penetration depth;
- against a cylinder FCL's distance is called only when FCL's (bounded) collision test
  says the pair is apart; an overlapping pair gets min over points p of the core of
  (signed distance of p to the cylinder) − r, clamped to <= 0: an under-estimate of the
  depth, never a positive value. Boxes (polytopes) go to FCL as they are.
"""

from __future__ import annotations

from collections.abc import Sequence

import fcl
import numpy as np

from planner.cell import MAX_REACH_M, MAX_SIZE_M, MIN_SIZE_M, Cell
from planner.robot import BodyShape, Robot
from planner.shapes import Shape
from planner.transforms import Array

DISTANCE_TOLERANCE = 2e-4  # m: twice the worst over-estimate measured for (capsule, box)
_ROUND = ("sphere", "capsule")


class ObstacleError(ValueError):
    """An obstacle (or robot shape) FCL cannot be trusted with; names it and the problem."""


def _obstacle_shapes(cell: Cell) -> list[Shape]:
    return [Shape(o.shape, tuple(o.size), o.pose.matrix(), o.name) for o in cell.obstacles]


def _check_pose(T: Array, what: str) -> None:
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ObstacleError(f"{what}: its pose is not a finite 4x4 transform")
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0 or not np.allclose(T[3], [0, 0, 0, 1]):
        raise ObstacleError(f"{what}: its pose is not a rigid transform")
    if np.linalg.norm(T[:3, 3]) > MAX_REACH_M:
        raise ObstacleError(f"{what}: it is {np.linalg.norm(T[:3, 3]):.1f} m from the base; at most {MAX_REACH_M:g} m")


def check_obstacle(shape: Shape, what: str) -> None:
    """Refuse an obstacle outside the ranges FCL handles (see the module docstring)."""
    if shape.kind not in ("box", "cylinder", "sphere", "capsule", "mesh"):
        raise ObstacleError(f"{what}: unknown shape kind {shape.kind!r}")
    _check_pose(shape.origin, what)
    if shape.kind == "mesh":
        verts = None if shape.mesh is None else np.asarray(shape.mesh[0], dtype=float)
        if verts is None or verts.size == 0 or not np.all(np.isfinite(verts)) or np.abs(verts).max() > MAX_SIZE_M:
            raise ObstacleError(f"{what}: mesh vertices must be finite and within {MAX_SIZE_M:g} m of the shape frame")
        return
    need = {"box": 3, "cylinder": 2, "capsule": 2, "sphere": 1}[shape.kind]
    size = np.asarray(shape.size, dtype=float)
    if size.shape != (need,) or not np.all(np.isfinite(size)) or np.any(size < MIN_SIZE_M) or np.any(size > MAX_SIZE_M):
        raise ObstacleError(f"{what}: a {shape.kind} needs {need} size value(s) in [{MIN_SIZE_M:g}, {MAX_SIZE_M:g}] m, got {list(shape.size)}")


def _check_robot_shape(shape: Shape, what: str) -> None:
    size = np.asarray(shape.size, dtype=float)
    if not np.all(np.isfinite(size)) or np.any(size <= 0) or np.any(size > MAX_SIZE_M):
        raise ObstacleError(f"{what}: sizes must be positive, finite and at most {MAX_SIZE_M:g} m, got {list(shape.size)}")
    if not np.all(np.isfinite(shape.origin)):
        raise ObstacleError(f"{what}: its origin is not finite")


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
        for i, ob in enumerate(self.obstacles):
            check_obstacle(ob, f"obstacle {ob.name or i!r}")
        for bs in robot.shapes:
            _check_robot_shape(bs.shape, f"robot link {bs.link!r}")
        self._obstacle_geoms = [s.fcl_geometry() for s in self.obstacles]
        self._obstacle_objs = [fcl.CollisionObject(g, _fcl_tf(s.origin)) for g, s in zip(self._obstacle_geoms, self.obstacles)]
        self._verify_obstacles()
        self._ob_kind = [o.kind for o in self.obstacles]
        self._ob_core = [_core(o, o.origin) if o.kind in _ROUND else None for o in self.obstacles]
        self._ob_inv = [np.linalg.inv(o.origin) if o.kind == "cylinder" else None for o in self.obstacles]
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
        self._base_cores = [_core(bs.shape, bs.shape.origin) for bs in base]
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
        """The cell's world; raises ``ObstacleError`` unless it holds every obstacle the cell names."""
        robot = robot or Robot.from_cell(cell)
        c = cell.collision
        world = cls(robot, _obstacle_shapes(cell), c.margin, c.self_collision, c.ignore_pairs)
        got = [o.name for o in world.obstacles]
        want = [o.name for o in cell.obstacles]
        if got != want or len(world._obstacle_objs) != len(want):
            raise ObstacleError(f"{cell.source or cell.name}: the collision world holds obstacles {got}, the cell names {want}")
        for o, shape in zip(cell.obstacles, world.obstacles):
            if tuple(shape.size) != tuple(o.size) or shape.kind != o.shape:
                raise ObstacleError(f"{cell.source or cell.name}: obstacle {o.name!r} changed on its way into the collision world")
        return world

    def _verify_obstacles(self) -> None:
        """Read every obstacle back from FCL: a finite transform equal to its pose, finite
        geometry of its size, and a probe at its centre that collides with it."""
        req, probe = fcl.CollisionRequest(), fcl.CollisionObject(fcl.Sphere(MIN_SIZE_M / 10.0), fcl.Transform())
        for i, (shape, obj, g) in enumerate(zip(self.obstacles, self._obstacle_objs, self._obstacle_geoms)):
            what = f"obstacle {shape.name or i!r}"
            t, R = np.asarray(obj.getTranslation(), float), np.asarray(obj.getRotation(), float)
            if not (np.all(np.isfinite(t)) and np.all(np.isfinite(R))) or not np.allclose(t, shape.origin[:3, 3]) or not np.allclose(R, shape.origin[:3, :3]):
                raise ObstacleError(f"{what}: FCL holds a different or non-finite transform")
            dims = [np.atleast_1d(np.asarray(getattr(g, a), float)) for a in ("side", "radius", "lz") if hasattr(g, a)]
            if dims and not np.all(np.isfinite(np.concatenate(dims))):
                raise ObstacleError(f"{what}: FCL holds non-finite geometry")
            if shape.kind != "mesh":
                probe.setTransform(fcl.Transform(shape.origin[:3, :3], shape.origin[:3, 3]))
                if not fcl.collide(probe, obj, req, fcl.CollisionResult()):
                    raise ObstacleError(f"{what}: FCL does not find it at its own centre")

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
                d = self._pair_distance(s, o, poses[s])
                if d < out[b]:
                    out[b] = d
                    worst = out[self._bodies_with_shapes].max()
        if self._self_pairs:
            for s in range(len(self._objs)):
                self._pose_one(s, poses[s])
            nb = len(self._objs)
            cores = [_core(bs.shape, poses[i]) for i, bs in enumerate(self.shapes)] + self._base_cores
            for a, b in self._self_pairs:
                dist = _round_distance(cores[a], cores[b])
                out[self._shape_body[a]] = min(out[self._shape_body[a]], dist)
                if b < nb:
                    out[self._shape_body[b]] = min(out[self._shape_body[b]], dist)
        return out

    def _pair_distance(self, s: int, o: int, pose: Array) -> float:
        """Signed distance of moving shape s (posed by ``pose``, already set in FCL) to obstacle o."""
        kind = self._ob_kind[o]
        if kind in _ROUND:
            return _round_distance(_core(self.shapes[s].shape, pose), self._ob_core[o])
        if kind == "cylinder" and fcl.collide(self._objs[s], self._obstacle_objs[o], self._creq, fcl.CollisionResult()):
            a, b, r = _core(self.shapes[s].shape, pose)
            ob = self.obstacles[o]
            Ti = self._ob_inv[o]
            P = _segment_probe_points(a, b, ob.origin[:3, 3], ob.origin[:3, 2])
            local = P @ Ti[:3, :3].T + Ti[:3, 3]
            return min(float(np.min(_cylinder_signed_distance(local, ob.size[0], ob.size[1] / 2.0))) - r, 0.0)
        return fcl.distance(self._objs[s], self._obstacle_objs[o], self._dreq, fcl.DistanceResult())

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


def _core(shape: Shape, pose: Array) -> tuple[Array, Array, float]:
    """(a, b, r): a sphere or capsule as the segment a-b (a = b for a sphere) swept by radius r."""
    c, z = pose[:3, 3], pose[:3, 2]
    if shape.kind == "sphere":
        return c, c, float(shape.size[0])
    half = 0.5 * float(shape.size[1])
    return c - half * z, c + half * z, float(shape.size[0])


def _round_distance(p: tuple[Array, Array, float], q: tuple[Array, Array, float]) -> float:
    """Exact signed distance between two spheres/capsules: dist(cores) − r₁ − r₂."""
    return _segment_distance(p[0], p[1], q[0], q[1]) - p[2] - q[2]


def _segment_distance(p1: Array, q1: Array, p2: Array, q2: Array) -> float:
    """Distance between segments p1-q1 and p2-q2 (points allowed), Ericson's closest-point method."""
    d1, d2, r = q1 - p1, q2 - p2, p1 - p2
    a, e, f = float(d1 @ d1), float(d2 @ d2), float(d2 @ r)
    eps = 1e-18
    if a <= eps and e <= eps:
        return float(np.linalg.norm(r))
    if a <= eps:
        s, t = 0.0, min(max(f / e, 0.0), 1.0)
    else:
        c = float(d1 @ r)
        if e <= eps:
            s, t = min(max(-c / a, 0.0), 1.0), 0.0
        else:
            b = float(d1 @ d2)
            den = a * e - b * b
            s = min(max((b * f - c * e) / den, 0.0), 1.0) if den > eps * a * e else 0.0
            t = (b * s + f) / e
            if t < 0.0:
                s, t = min(max(-c / a, 0.0), 1.0), 0.0
            elif t > 1.0:
                s, t = min(max((b - c) / a, 0.0), 1.0), 1.0
    return float(np.linalg.norm((p1 + s * d1) - (p2 + t * d2)))


def _segment_probe_points(a: Array, b: Array, centre: Array, axis: Array) -> Array:
    """Points of segment a-b where a cylinder (centre, unit axis) is likely entered most deeply:
    both ends, the middle, and the point closest to the cylinder's axis line."""
    d = b - a
    w = a - centre
    dd, da, wa = float(d @ d), float(d @ axis), float(w @ axis)
    den = dd - da * da
    s = 0.5 if den <= 1e-18 else min(max(-(float(d @ w) - da * wa) / den, 0.0), 1.0)
    return np.array([a, b, 0.5 * (a + b), a + s * d])


def _cylinder_signed_distance(P: Array, radius: float, half: float) -> Array:
    """Signed distance of points P (n, 3), in the cylinder's frame (axis z), to the cylinder."""
    dr = np.hypot(P[:, 0], P[:, 1]) - radius
    dz = np.abs(P[:, 2]) - half
    outside = np.hypot(np.maximum(dr, 0.0), np.maximum(dz, 0.0))
    return np.where((dr <= 0.0) & (dz <= 0.0), np.maximum(dr, dz), outside)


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
