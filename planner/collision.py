"""The collision world: the robot's bodies against the cell's obstacles, in FCL.

Obstacles sit in one static broad-phase manager (a dynamic AABB tree); each robot shape
is posed at q and queried against it. Robot shapes are swept spheres (spheres and
capsules; any other shape is replaced by the capsule that bounds it, see
``Shape.swept_sphere``) because FCL's distance between two flat-faced shapes can be too
large. ``distance`` is signed: negative is penetration
depth. Self-collision between bodies that are neither adjacent nor listed as ignored is
an option.
"""

from __future__ import annotations

from collections.abc import Sequence

import fcl
import numpy as np

from planner.cell import Cell
from planner.robot import BodyShape, Robot
from planner.shapes import Shape
from planner.transforms import Array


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
    ) -> None:
        self.robot = robot
        self.margin = float(margin)
        self.obstacles = list(obstacles)
        self._obstacle_objs = [fcl.CollisionObject(s.fcl_geometry(), _fcl_tf(s.origin)) for s in self.obstacles]
        self._manager = fcl.DynamicAABBTreeCollisionManager()
        self._manager.registerObjects(self._obstacle_objs)
        self._manager.setup()
        moving = [BodyShape(bs.body, bs.link, bs.shape.swept_sphere()) for bs in robot.shapes if bs.body >= 0]
        self.shapes = moving
        self._objs = [fcl.CollisionObject(bs.shape.fcl_geometry(), fcl.Transform()) for bs in moving]
        self._shape_body = np.array([bs.body for bs in moving], dtype=int)
        self._offsets = np.array([bs.shape.origin for bs in moving]).reshape(-1, 4, 4)
        self._dreq = fcl.DistanceRequest(enable_signed_distance=True)
        self._creq = fcl.CollisionRequest()
        self.self_collision = self_collision
        self._self_pairs: list[tuple[int, int]] = []
        base = [BodyShape(bs.body, bs.link, bs.shape.swept_sphere()) for bs in robot.shapes if bs.body < 0]
        self._base_objs = [fcl.CollisionObject(bs.shape.fcl_geometry(), _fcl_tf(bs.shape.origin)) for bs in base]
        if self_collision:
            ignored = {frozenset(p) for p in ignore_pairs}
            all_shapes = moving + base
            for a in range(len(moving)):
                for b in range(a + 1, len(all_shapes)):
                    sa, sb = all_shapes[a], all_shapes[b]
                    if abs(sa.body - sb.body) <= 1 or frozenset((sa.link, sb.link)) in ignored:
                        continue
                    self._self_pairs.append((a, b))

    @classmethod
    def from_cell(cls, cell: Cell, robot: Robot | None = None) -> CollisionWorld:
        robot = robot or Robot.from_cell(cell)
        c = cell.collision
        return cls(robot, _obstacle_shapes(cell), c.margin, c.self_collision, c.ignore_pairs)

    @property
    def n_bodies(self) -> int:
        return self.robot.dof

    @property
    def shape_body(self) -> Array:
        return self._shape_body

    # -------------------------------------------------------------------- posing
    def shape_poses(self, Q: Array) -> Array:
        """World poses of every moving shape: (n_shapes, 4, 4) for q, (M, n_shapes, 4, 4) for Q."""
        Tb = self.robot.body_transforms(Q)
        return Tb[..., self._shape_body, :, :] @ self._offsets

    def _pose(self, poses: Array) -> None:
        for obj, T in zip(self._objs, poses):
            obj.setTransform(fcl.Transform(T[:3, :3], T[:3, 3]))

    # ------------------------------------------------------------------- queries
    def _shape_distances_posed(self) -> Array:
        out = np.empty(len(self._objs))
        for i, obj in enumerate(self._objs):
            data = fcl.DistanceData(request=self._dreq)
            self._manager.distance(obj, data, fcl.defaultDistanceCallback)
            out[i] = data.result.min_distance
        out[out > 1e300] = np.inf  # FCL's "no object" sentinel
        return out

    def _self_distances_posed(self) -> Array:
        objs = self._objs + self._base_objs
        out = np.empty(len(self._self_pairs))
        for k, (a, b) in enumerate(self._self_pairs):
            out[k] = fcl.distance(objs[a], objs[b], self._dreq, fcl.DistanceResult())
        return out

    def body_distances(self, q: Array) -> Array:
        """Per moving body, its smallest distance to any obstacle (inf for bodies without shapes).

        With self-collision on, each self pair's distance counts for both bodies' entries.
        """
        self._pose(self.shape_poses(q))
        d = self._shape_distances_posed()
        out = np.full(self.n_bodies, np.inf)
        np.minimum.at(out, self._shape_body, d)
        if self._self_pairs:
            ds = self._self_distances_posed()
            nb = len(self._objs)
            for (a, b), dist in zip(self._self_pairs, ds):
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

    def collides(self, q: Array) -> bool | Array:
        """True where the robot touches an obstacle (or itself, if enabled). Q (M, dof) gives (M,)."""
        q = np.asarray(q, dtype=float)
        if q.ndim == 2:
            return np.array([self.collides(x) for x in q], dtype=bool)
        self._pose(self.shape_poses(q))
        for obj in self._objs:
            data = fcl.CollisionData(request=self._creq)
            self._manager.collide(obj, data, fcl.defaultCollisionCallback)
            if data.result.is_collision:
                return True
        if self._self_pairs:
            objs = self._objs + self._base_objs
            for a, b in self._self_pairs:
                if fcl.collide(objs[a], objs[b], self._creq, fcl.CollisionResult()):
                    return True
        return False

    def clearance_ok(self, q: Array) -> bool:
        """True when every distance exceeds the safety margin."""
        return bool(self.distance(q) > self.margin)


def _fcl_tf(T: Array) -> fcl.Transform:
    return fcl.Transform(T[:3, :3], T[:3, 3])
