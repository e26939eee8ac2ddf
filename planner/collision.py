"""The collision world: the robot's bodies against the cell's obstacles, exact distances.

The robot gets swept-sphere shapes only (spheres and capsules; any other shape is
replaced by the capsule that bounds it, a box by up to four, ``Shape.swept_spheres``):
conservative, never optimistic. Obstacles are boxes, cylinders, spheres and capsules. Every distance is the
exact closed form of ``planner.distance`` (a segment against a box, a cylinder, a point or
a segment, minus the radii), at most ``DISTANCE_TOLERANCE`` above the truth at every range.
FCL is not used: its capsule-box distance was measured up to 9 mm too large far from
contact (tests/test_collision.py::test_fcl_over_estimates_capsule_box_far_from_contact).

``distance`` is signed: negative means overlapping (minus the deepest point's depth of a
capsule's segment, minus the radii). ``distance_tolerance`` is what a distance may exceed
the truth by; DCC subtracts it.

Self-collision (option): every pair of shapes on bodies that are neither the same nor
adjacent, and whose links are not in ``ignore_pairs`` (the cell's list plus the robot's
allowed-collision file beside its URDF, ``planner.acm``), is checked. A self pair's
distance counts for the body farther down the chain only: body b's pose relative to body
a < b depends on joints a+1..b alone, and a point of body b moves relative to body a by at
most Σ_{j>a} R[j, b]·|Δq_j| <= ℓ_b, so DCC's per-body test ℓ_b < η_b(qa) + η_b(qb)
certifies that pair too (``planner.bounds``). The fixed base is body −1, like an obstacle.

Margins: ``margin`` (δ) for robot-obstacle pairs, ``self_margin`` (δ_s, default δ) for
self pairs, the base's included (``planner.cell.CollisionSpec``). Distances stay raw
(``distance``, ``collides``: contact is contact); ``clearance_channels`` subtracts each
pair's own margin, which is what DCC certifies against.
"""

from __future__ import annotations

from collections.abc import Sequence

import math

import numba
import numpy as np

from planner import distance as kernels
from planner.cell import Cell
from planner.extents import MAX_REACH_M, MAX_SIZE_M, MIN_SIZE_M
from planner.robot import BodyShape, Robot
from planner.serial_fk import serial_frames_into
from planner.shapes import Shape, robot_shapes_problem
from planner.transforms import Array

DISTANCE_TOLERANCE = kernels.ERROR_BOUND  # m: the exact kernels' error bound (rounding, cylinder bracket)


class ObstacleError(ValueError):
    """An obstacle (or robot shape) outside the ranges the distance kernels are validated
    for, or one lost on its way into the world; names it and the problem."""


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
    """Refuse an obstacle outside the validated ranges: sizes in [``MIN_SIZE_M``,
    ``MAX_SIZE_M``], a finite rigid pose within ``MAX_REACH_M`` of the base."""
    if shape.kind not in ("box", "cylinder", "sphere", "capsule"):
        raise ObstacleError(f"{what}: unsupported shape kind {shape.kind!r} (box, cylinder, sphere, capsule)")
    _check_pose(shape.origin, what)
    need = {"box": 3, "cylinder": 2, "capsule": 2, "sphere": 1}[shape.kind]
    size = np.asarray(shape.size, dtype=float)
    if size.shape != (need,) or not np.all(np.isfinite(size)) or np.any(size < MIN_SIZE_M) or np.any(size > MAX_SIZE_M):
        raise ObstacleError(f"{what}: a {shape.kind} needs {need} size value(s) in [{MIN_SIZE_M:g}, {MAX_SIZE_M:g}] m, got {list(shape.size)}")


def _obstacle_shapes(cell: Cell) -> list[Shape]:
    return [Shape(o.shape, tuple(o.size), o.pose.matrix(), o.name) for o in cell.obstacles]


def _segment(shape: Shape) -> tuple[Array, Array, float]:
    """A swept sphere's segment ends (in the carrying frame) and radius."""
    half = shape.size[1] / 2.0 if shape.kind == "capsule" else 0.0
    z = shape.origin[:3, 2] * half
    return shape.origin[:3, 3] - z, shape.origin[:3, 3] + z, float(shape.size[0])


def _obstacle_core(shape: Shape) -> tuple[int, Array, float]:
    """(kernel kind, parameters (3,), inflation radius) of an obstacle."""
    size = shape.size
    if shape.kind == "box":
        return kernels.KIND_BOX, np.asarray(size, dtype=float) / 2.0, 0.0
    if shape.kind == "cylinder":
        return kernels.KIND_CYLINDER, np.array([size[0], size[1] / 2.0, 0.0]), 0.0
    if shape.kind == "sphere":
        return kernels.KIND_SEGMENT, np.zeros(3), float(size[0])
    if shape.kind == "capsule":
        return kernels.KIND_SEGMENT, np.array([0.0, size[1] / 2.0, 0.0]), float(size[0])
    raise ValueError(f"obstacle {shape.name!r}: unsupported shape kind {shape.kind!r} (box, cylinder, sphere, capsule)")


class CollisionWorld:
    def __init__(
        self,
        robot: Robot,
        obstacles: Sequence[Shape],
        margin: float = 0.0,
        self_collision: bool = False,
        ignore_pairs: Sequence[Sequence[str]] = (),
        distance_tolerance: float = DISTANCE_TOLERANCE,
        self_margin: float | None = None,
    ) -> None:
        self.robot = robot
        self.margin = float(margin)
        self.self_margin = self.margin if self_margin is None else float(self_margin)
        for what, v in (("margin", self.margin), ("self_margin", self.self_margin)):
            if not (math.isfinite(v) and v >= 0.0):
                raise ObstacleError(f"collision.{what}: must be a finite distance >= 0 m, got {v!r}")
        self.distance_tolerance = float(distance_tolerance)
        self.obstacles = list(obstacles)
        for i, ob in enumerate(self.obstacles):
            check_obstacle(ob, f"obstacle {ob.name or i!r}")
        if problem := robot_shapes_problem(robot.shapes):
            raise ObstacleError(problem)
        chain = robot.n_bodies == robot.dof and np.array_equal(robot.body_parent, np.arange(-1, robot.n_bodies - 1)) and np.array_equal(robot.body_master, np.arange(robot.dof))
        if self_collision and not chain:
            raise ObstacleError(
                f"robot {robot.name!r}: self-collision is supported for serial chains (one body per joint); this robot's bodies "
                "form a tree or follow mimic joints: turn collision.self_collision off"
            )
        moving = [BodyShape(bs.body, bs.link, sw) for bs in robot.shapes if bs.body >= 0 for sw in bs.shape.swept_spheres()]
        moving.sort(key=lambda bs: bs.body)
        self.shapes = moving
        base = [BodyShape(bs.body, bs.link, sw) for bs in robot.shapes if bs.body < 0 for sw in bs.shape.swept_spheres()]
        self.base_shapes = base
        self._shape_body = np.array([bs.body for bs in moving], dtype=np.int64)
        segs = [_segment(bs.shape) for bs in moving + base]
        self._ends = np.array([np.stack([a, b]) for a, b, _ in segs]).reshape(-1, 2, 3)  # carrying frame
        self._rad = np.array([r for _, _, r in segs], dtype=float)
        self._offsets = np.array([bs.shape.origin for bs in moving]).reshape(-1, 4, 4)
        cores = [_obstacle_core(o) for o in self.obstacles]
        self._kind = np.array([k for k, _, _ in cores], dtype=np.int64)
        self._opar = np.array([p for _, p, _ in cores], dtype=float).reshape(-1, 3)
        self._orad = np.array([r for _, _, r in cores], dtype=float)
        self._oR = np.array([o.origin[:3, :3] for o in self.obstacles], dtype=float).reshape(-1, 3, 3)
        self._ot = np.array([o.origin[:3, 3] for o in self.obstacles], dtype=float).reshape(-1, 3)
        self.self_collision = bool(self_collision)
        self._self_pairs: list[tuple[int, int]] = []
        if self_collision:
            ignored = {frozenset(p) for p in ignore_pairs}
            all_shapes = moving + base
            for a in range(len(moving)):
                for b in range(a + 1, len(all_shapes)):
                    sa, sb = all_shapes[a], all_shapes[b]
                    if abs(sa.body - sb.body) <= 1 or frozenset((sa.link, sb.link)) in ignored:  # a chain: parent and child are adjacent
                        continue
                    self._self_pairs.append((a, b))
        all_body = np.concatenate([self._shape_body, np.full(len(base), -1, dtype=np.int64)])
        self._pa = np.array([a for a, _ in self._self_pairs], dtype=np.int64)
        self._pb = np.array([b for _, b in self._self_pairs], dtype=np.int64)
        self._pbody = np.maximum(all_body[self._pa], all_body[self._pb]) if self._self_pairs else np.zeros(0, dtype=np.int64)
        # channels for DCC: pairs with the base count like obstacles; pairs of two moving
        # bodies a < b are grouped by (a, b), each group one channel
        lo_body = np.minimum(all_body[self._pa], all_body[self._pb]) if self._self_pairs else np.zeros(0, dtype=np.int64)
        with_base = lo_body < 0
        self._base_sel = np.nonzero(with_base)[0]
        moving_sel = np.nonzero(~with_base)[0]
        keys = [(int(lo_body[i]), int(self._pbody[i])) for i in moving_sel]
        self.body_pairs: list[tuple[int, int]] = sorted(set(keys))
        order = sorted(range(len(moving_sel)), key=lambda k: self.body_pairs.index(keys[k]))
        self._moving_sel = moving_sel[order] if len(moving_sel) else moving_sel
        group = np.array([self.body_pairs.index(keys[k]) for k in order], dtype=np.int64)
        self._group_start = np.searchsorted(group, np.arange(len(self.body_pairs))) if len(group) else np.zeros(0, dtype=np.int64)

    @classmethod
    def from_cell(cls, cell: Cell, robot: Robot | None = None) -> CollisionWorld:
        """The cell's world; with self-collision on, the pairs ignored are the cell's
        ``collision.ignore_pairs`` and those of the robot's allowed-collision file."""
        from planner.acm import robot_ignore_pairs

        robot = robot or Robot.from_cell(cell)
        c = cell.collision
        ignore = [list(p) for p in c.ignore_pairs]
        if c.self_collision:
            ignore += robot_ignore_pairs(cell.urdf_path())
        world = cls(robot, _obstacle_shapes(cell), c.margin, c.self_collision, ignore, self_margin=c.self_delta)
        got = [o.name for o in world.obstacles]
        want = [o.name for o in cell.obstacles]
        if got != want or len(world._kind) != len(want):
            raise ObstacleError(f"{cell.source or cell.name}: the collision world holds obstacles {got}, the cell names {want}")
        for o, shape in zip(cell.obstacles, world.obstacles):
            if tuple(shape.size) != tuple(o.size) or shape.kind != o.shape or not np.all(np.isfinite(shape.origin)):
                raise ObstacleError(f"{cell.source or cell.name}: obstacle {o.name!r} changed on its way into the collision world")
        return world

    @property
    def n_bodies(self) -> int:
        return self.robot.n_bodies

    @property
    def self_pairs(self) -> list[tuple[str, str]]:
        """The checked self-collision pairs, as (link, link), one per shape pair."""
        names = [bs.link for bs in self.shapes + self.base_shapes]
        return [(names[a], names[b]) for a, b in self._self_pairs]

    # -------------------------------------------------------------------- posing
    def shape_poses(self, Q: Array) -> Array:
        """World poses of every moving shape: (n_shapes, 4, 4) for q, (M, n_shapes, 4, 4) for Q."""
        Tb = self.robot.body_transforms(Q)
        return Tb[..., self._shape_body, :, :] @ self._offsets

    def segments(self, q: Array) -> tuple[Array, Array]:
        """World segment ends (P0, P1), each (n_shapes + n_base, 3), of every swept sphere at q
        (the forward kinematics of ``Robot.body_transforms``, compiled)."""
        r = self.robot
        q = np.ascontiguousarray(q, dtype=float)
        if r._simple:
            return _segments(q, r.joint_origins, r._sin_coeff, r._vers_coeff, self._shape_body, self._ends)
        # prismatic, mimic or branching bodies: the general forward kinematics
        n = len(self._shape_body)
        M = r.body_transforms(q)[self._shape_body]
        P0, P1 = self._ends[:, 0].copy(), self._ends[:, 1].copy()
        P0[:n] = np.einsum("nij,nj->ni", M[:, :3, :3], self._ends[:n, 0]) + M[:, :3, 3]
        P1[:n] = np.einsum("nij,nj->ni", M[:, :3, :3], self._ends[:n, 1]) + M[:, :3, 3]
        return P0, P1

    # ------------------------------------------------------------------- queries
    def pair_distances(self, q: Array) -> Array:
        """(n_shapes, n_obstacles) signed distance of every robot shape to every obstacle."""
        P0, P1 = self.segments(q)
        n = len(self.shapes)
        return kernels.pair_matrix(P0[:n], P1[:n], self._rad[:n], self._kind, self._oR, self._ot, self._opar, self._orad)

    def self_pair_distances(self, q: Array) -> Array:
        """Signed distance of every checked self pair (``self_pairs`` order)."""
        P0, P1 = self.segments(q)
        return kernels.segment_segment(P0[self._pa], P1[self._pa], P0[self._pb], P1[self._pb]) - self._rad[self._pa] - self._rad[self._pb]

    def body_distances(self, q: Array, exhaustive: bool = False) -> Array:
        """Per moving body, its smallest signed distance to any obstacle and (with
        self-collision) to the bodies before it in the chain and the base; inf for bodies
        without shapes or with nothing to meet. Pairs whose cheap lower bound cannot beat
        the body's best are skipped unless ``exhaustive``; the minimum is the same."""
        q = np.asarray(q, dtype=float)
        P0, P1 = self.segments(q)
        n = len(self.shapes)
        return kernels.body_minima(
            P0, P1, self._rad, self._shape_body, self.n_bodies,
            self._kind, self._oR, self._ot, self._opar, self._orad,
            self._pa, self._pb, self._pbody, not exhaustive,
        ) if n else np.full(self.n_bodies, np.inf)

    def distance_channels(self, q: Array) -> tuple[Array, Array]:
        """(per body: obstacles and the base, (n_bodies,); per moving body pair in
        ``body_pairs``: their smallest distance, (P,)). ``body_distances`` is the first with
        each pair folded into its later body; DCC keeps pairs apart, to bound their motion by
        the joints between the two bodies only."""
        q = np.asarray(q, dtype=float)
        P0, P1 = self.segments(q)
        c = self._channel_consts()
        per_body, pairs = _channels(P0, P1, self._rad, self._shape_body, self.n_bodies, self._kind, self._oR, self._ot, self._opar, self._orad, *c)
        return per_body, pairs

    def clearance_channels(self, q: Array, margin: float | None = None, self_margin: float | None = None) -> Array:
        """Per DCC channel (bodies, then ``body_pairs``), the smallest distance beyond each
        pair's own margin:

            per body k:   min( min_o d(k, o) − δ,  min_{base pairs of k} d − δ_s )
            per pair:     min_{shape pairs of the two bodies} d − δ_s

        (δ, δ_s: the world's ``margin`` and ``self_margin`` unless given). With δ_s = δ it is
        ``distance_channels`` minus δ, bit for bit (rounding is monotone)."""
        dm = self.margin if margin is None else float(margin)
        ds = self.self_margin if self_margin is None else float(self_margin)
        r = self.robot
        if r._simple:  # posing and distances in one compiled call
            return _posed_clearance_channels(np.ascontiguousarray(q, dtype=float), r.joint_origins, r._sin_coeff, r._vers_coeff, self._shape_body,
                                             self._ends, self._rad, self.n_bodies, self._kind, self._oR, self._ot, self._opar, self._orad,
                                             *self._channel_consts(), dm, ds)
        P0, P1 = self.segments(np.asarray(q, dtype=float))
        return _clearance_channels(P0, P1, self._rad, self._shape_body, self.n_bodies, self._kind, self._oR, self._ot, self._opar, self._orad,
                                   *self._channel_consts(), dm, ds)

    def _channel_consts(self) -> tuple[Array, ...]:
        """The self pairs ``distance_channels`` splits: with the base (per body), between moving bodies (per body pair)."""
        if not hasattr(self, "_channel_split"):
            b, m = self._base_sel, self._moving_sel
            self._channel_split = (
                self._pa[b], self._pb[b], self._pbody[b], self._pa[m], self._pb[m],
                np.asarray(self._group_start, dtype=np.int64) if self.body_pairs else np.zeros(0, dtype=np.int64),
            )
        return self._channel_split

    def distance(self, q: Array) -> float | Array:
        """Smallest robot-obstacle (and, if enabled, self) distance [m]; negative when overlapping.

        q (dof,) gives a float; Q (M, dof) gives (M,).
        """
        q = np.asarray(q, dtype=float)
        if q.ndim == 2:
            return self._batch_minima(q, exhaustive=False)
        return float(self.body_distances(q).min())

    def collides(self, q: Array, exhaustive: bool = False) -> bool | Array:
        """True where the robot touches an obstacle (or itself, if enabled): distance <= 0.
        Q (M, dof) gives (M,)."""
        q = np.asarray(q, dtype=float)
        if q.ndim == 2:
            return self._batch_minima(q, exhaustive) <= 0.0
        return bool(self.body_distances(q, exhaustive).min() <= 0.0)

    def _batch_minima(self, Q: Array, exhaustive: bool) -> Array:
        """min over bodies of ``body_distances(q)`` for each row of Q (M, dof): one compiled
        pass for serial revolute chains (the same kernels, so the same numbers), else row by row."""
        r = self.robot
        if not len(self.shapes):
            return np.full(len(Q), np.inf)
        if not r._simple:  # the general forward kinematics, vectorised over the rows
            n = len(self._shape_body)
            M = r.body_transforms(np.asarray(Q, dtype=float))[:, self._shape_body]
            P0 = np.broadcast_to(self._ends[:, 0], (len(Q), *self._ends[:, 0].shape)).copy()
            P1 = np.broadcast_to(self._ends[:, 1], (len(Q), *self._ends[:, 1].shape)).copy()
            P0[:, :n] = np.einsum("mnij,nj->mni", M[..., :3, :3], self._ends[:n, 0]) + M[..., :3, 3]
            P1[:, :n] = np.einsum("mnij,nj->mni", M[..., :3, :3], self._ends[:n, 1]) + M[..., :3, 3]
            return _posed_minima(
                P0, P1, self._rad, self._shape_body, self.n_bodies, self._kind, self._oR, self._ot, self._opar, self._orad,
                self._pa, self._pb, self._pbody, not exhaustive,
            )
        return _batch_minima(
            np.ascontiguousarray(Q, dtype=float), r.joint_origins, r._sin_coeff, r._vers_coeff, self._shape_body, self._ends,
            self._rad, self.n_bodies, self._kind, self._oR, self._ot, self._opar, self._orad,
            self._pa, self._pb, self._pbody, not exhaustive,
        )


@numba.njit(cache=True, nogil=True)
def _segments(q: Array, origin: Array, sin_coeff: Array, vers_coeff: Array, body: Array, ends: Array) -> tuple[Array, Array]:
    """T_k = T_{k-1}·(O_k + sin q_k·O_k·K_k + (1 − cos q_k)·O_k·K_k²) with ``origin`` O,
    ``sin_coeff`` O·K and ``vers_coeff`` O·K²; moving ends posed by their body's frame, the
    base's (rows past ``len(body)``) as they are."""
    T = np.empty((q.shape[0], 4, 4))
    serial_frames_into(q, origin, sin_coeff, vers_coeff, T)
    n_all = ends.shape[0]
    P0 = np.empty((n_all, 3))
    P1 = np.empty((n_all, 3))
    for i in range(n_all):
        if i < body.shape[0]:
            M = T[body[i]]
            for r in range(3):
                P0[i, r] = M[r, 0] * ends[i, 0, 0] + M[r, 1] * ends[i, 0, 1] + M[r, 2] * ends[i, 0, 2] + M[r, 3]
                P1[i, r] = M[r, 0] * ends[i, 1, 0] + M[r, 1] * ends[i, 1, 1] + M[r, 2] * ends[i, 1, 2] + M[r, 3]
        else:
            P0[i] = ends[i, 0]
            P1[i] = ends[i, 1]
    return P0, P1


@numba.njit(cache=True, nogil=True)
def _channels(P0: Array, P1: Array, rad: Array, body: Array, n_bodies: int, kind: Array, oR: Array, ot: Array, opar: Array, orad: Array,
              ba: Array, bb: Array, bbody: Array, ma: Array, mb: Array, group_start: Array) -> tuple[Array, Array]:
    """``CollisionWorld.distance_channels`` from the posed segments in one compiled call: the
    per-body minima (obstacles, pairs with the base) and, per moving body pair group, the
    smallest segment distance minus both radii (the groups are contiguous from ``group_start``)."""
    per_body = kernels.body_minima(P0, P1, rad, body, n_bodies, kind, oR, ot, opar, orad, ba, bb, bbody, True)
    return per_body, _group_minima(P0, P1, rad, ma, mb, group_start)


@numba.njit(cache=True, nogil=True)
def _group_minima(P0: Array, P1: Array, rad: Array, ma: Array, mb: Array, group_start: Array) -> Array:
    """Per moving body pair group (contiguous from ``group_start``), the smallest segment
    distance minus both radii; NaN propagates, as np.minimum does."""
    G = group_start.shape[0]
    pairs = np.empty(G)
    n = ma.shape[0]
    for g in range(G):
        lo = group_start[g]
        hi = group_start[g + 1] if g + 1 < G else n
        if hi <= lo:
            hi = lo + 1
        best = np.inf
        for i in range(lo, hi):
            a, c = ma[i], mb[i]
            d = kernels._seg_seg(P0[a], P1[a], P0[c], P1[c]) - rad[a] - rad[c]
            if i == lo or d < best or d != d:
                best = d
        pairs[g] = best
    return pairs


@numba.njit(cache=True, nogil=True)
def _clearance_channels(P0: Array, P1: Array, rad: Array, body: Array, n_bodies: int, kind: Array, oR: Array, ot: Array, opar: Array,
                        orad: Array, ba: Array, bb: Array, bbody: Array, ma: Array, mb: Array, group_start: Array,
                        margin: float, self_margin: float) -> Array:
    """``CollisionWorld.clearance_channels`` from the posed segments: the obstacle minima less
    δ, the base pairs and the moving body pair groups less δ_s, in one compiled call."""
    none = np.zeros(0, dtype=np.int64)
    per_body = kernels.body_minima(P0, P1, rad, body, n_bodies, kind, oR, ot, opar, orad, none, none, none, True) - margin
    for i in range(ba.shape[0]):
        a, c = ba[i], bb[i]
        d = kernels._seg_seg(P0[a], P1[a], P0[c], P1[c]) - rad[a] - rad[c] - self_margin
        if d < per_body[bbody[i]]:
            per_body[bbody[i]] = d
    pairs = _group_minima(P0, P1, rad, ma, mb, group_start)
    out = np.empty(n_bodies + pairs.shape[0])
    out[:n_bodies] = per_body
    out[n_bodies:] = pairs - self_margin
    return out


@numba.njit(cache=True, nogil=True)
def _posed_clearance_channels(q: Array, origin: Array, sin_coeff: Array, vers_coeff: Array, body: Array, ends: Array, rad: Array,
                              n_bodies: int, kind: Array, oR: Array, ot: Array, opar: Array, orad: Array, ba: Array, bb: Array,
                              bbody: Array, ma: Array, mb: Array, group_start: Array, margin: float, self_margin: float) -> Array:
    """``_clearance_channels(*_segments(q, ...), ...)``: one call from q to the channels."""
    P0, P1 = _segments(q, origin, sin_coeff, vers_coeff, body, ends)
    return _clearance_channels(P0, P1, rad, body, n_bodies, kind, oR, ot, opar, orad, ba, bb, bbody, ma, mb, group_start, margin, self_margin)


@numba.njit(cache=True, nogil=True)
def _batch_minima(
    Q: Array, origin: Array, sin_coeff: Array, vers_coeff: Array, body: Array, ends: Array,
    rad: Array, n_bodies: int, kind: Array, oR: Array, ot: Array, opar: Array, orad: Array,
    pa: Array, pb: Array, pbody: Array, prune: bool,
) -> Array:
    """``min(body_minima(_segments(q)))`` for every row q of Q: the per-row kernels in one call."""
    out = np.empty(Q.shape[0])
    for m in range(Q.shape[0]):
        P0, P1 = _segments(Q[m], origin, sin_coeff, vers_coeff, body, ends)
        out[m] = kernels.body_minima(P0, P1, rad, body, n_bodies, kind, oR, ot, opar, orad, pa, pb, pbody, prune).min()
    return out


@numba.njit(cache=True, nogil=True)
def _posed_minima(
    P0: Array, P1: Array, rad: Array, body: Array, n_bodies: int, kind: Array, oR: Array, ot: Array, opar: Array,
    orad: Array, pa: Array, pb: Array, pbody: Array, prune: bool,
) -> Array:
    """``min(body_minima(P0[m], P1[m]))`` for every row m of already posed segment ends (M, n_all, 3)."""
    out = np.empty(P0.shape[0])
    for m in range(P0.shape[0]):
        out[m] = kernels.body_minima(P0[m], P1[m], rad, body, n_bodies, kind, oR, ot, opar, orad, pa, pb, pbody, prune).min()
    return out
