"""Collision primitives: one description for URDF link geometry and cell obstacles.

Cylinders and capsules have their axis along the shape frame's z; a capsule's
``length`` is that of its cylindrical part (the URDF capsule convention).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import fcl
import numpy as np

from planner.extents import MAX_MESH_SCALE, MAX_SIZE_M
from planner.transforms import Array

SHAPE_KINDS = ("box", "cylinder", "sphere", "capsule", "mesh")
BOX_SPLIT_EXCESS = 0.005  # m: a box whose bounding capsule stands farther than this off a face is covered by four


@dataclass(frozen=True)
class Shape:
    """A primitive placed by ``origin`` (4, 4) in the frame of the body that carries it."""

    kind: str
    size: tuple[float, ...]  # box (lx, ly, lz); cylinder/capsule (radius, length); sphere (radius,); mesh scale
    origin: Array
    name: str = ""
    mesh_path: Path | None = None
    mesh: tuple[Array, Array] | None = field(default=None, compare=False, repr=False)  # (vertices, faces)

    def fcl_geometry(self) -> fcl.CollisionGeometry:
        if self.kind == "box":
            return fcl.Box(*self.size)
        if self.kind == "cylinder":
            return fcl.Cylinder(self.size[0], self.size[1])
        if self.kind == "capsule":
            return fcl.Capsule(self.size[0], self.size[1])
        if self.kind == "sphere":
            return fcl.Sphere(self.size[0])
        if self.kind == "mesh":
            assert self.mesh is not None
            verts, faces = self.mesh
            model = fcl.BVHModel()
            model.beginModel(len(verts), len(faces))
            model.addSubModel(verts, faces)
            model.endModel()
            return model
        raise ValueError(f"unknown shape kind {self.kind!r}")

    def swept_sphere(self) -> Shape:
        """This shape if it is a sphere or capsule, else the capsule that bounds it.

        The collision world gives the robot swept-sphere shapes only, whose distances to
        boxes, cylinders, spheres and capsules have exact closed forms (``planner.distance``);
        the bounding capsule is conservative, never optimistic. (FCL's GJK, used before,
        over-estimates flat-faced pairs by centimetres: tests/test_collision.py::
        test_fcl_flat_pair_degeneracy.)

        For half extents a >= b >= c (box) the capsule runs along a with radius
        sqrt(b² + c²) and cylindrical part 2a, which covers every corner. A mesh gets the
        capsule along its principal axis whose radius is the largest distance of a vertex
        from that axis, with the cylindrical part shortened as far as the hemispherical
        caps still contain every vertex (so the convex hull, hence the mesh, is inside).
        """
        if self.kind in ("sphere", "capsule"):
            return self
        if self.kind == "cylinder":
            return Shape("capsule", self.size, self.origin, self.name)
        P = self.local_support_points()
        centre = (P.max(axis=0) + P.min(axis=0)) / 2.0
        Pc = P - centre
        if self.kind == "box":
            axis = np.eye(3)[int(np.argmax(self.size))]
        else:
            axis = np.linalg.svd(Pc, full_matrices=False)[2][0]
        t = Pc @ axis
        perp = Pc - np.outer(t, axis)
        rho = np.linalg.norm(perp, axis=1)
        radius = float(rho.max())
        mid = (t.max() + t.min()) / 2.0
        # the shortest cylindrical part whose end caps still reach every point:
        # a point (t, ρ) is covered when ρ² + max(0, |t − mid| − half)² <= radius²
        cap = np.sqrt(np.maximum(radius * radius - rho * rho, 0.0))
        half = float(max(np.max(np.abs(t - mid) - cap), 0.0))
        z = axis
        x = np.cross(z, [1.0, 0.0, 0.0] if abs(z[0]) < 0.9 else [0.0, 1.0, 0.0])
        x /= np.linalg.norm(x)
        R = np.column_stack([x, np.cross(z, x), z])
        local = np.eye(4)
        local[:3, :3] = R
        local[:3, 3] = centre + mid * axis
        return Shape("capsule", (max(radius, 1e-6), max(2.0 * half, 1e-9)), self.origin @ local, self.name)

    def swept_spheres(self) -> list[Shape]:
        """Swept-sphere shapes whose union covers this one: ``[swept_sphere()]``, except for a
        box whose single bounding capsule stands more than ``BOX_SPLIT_EXCESS`` off a face.

        For half extents a >= b >= c the single capsule has radius sqrt(b² + c²), so it
        stands sqrt(b² + c²) − c off the box's widest faces and its caps sqrt(b² + c²) past
        the box's ends (a 29 × 29 × 30 mm camera: 6.0 mm and 20.5 mm, more than a 5 mm self
        margin). Such a box is split into 2 × 2 boxes across its long axis, each covered by
        its own bounding capsule (radius sqrt(b² + c²) / 2): every point of the box lies in
        one of the four, so the union is still conservative, with half the excess."""
        if self.kind != "box":
            return [self.swept_sphere()]
        h = np.asarray(self.size, dtype=float) / 2.0
        ia, ib, ic = (int(i) for i in np.argsort(-h, kind="stable"))
        if float(np.hypot(h[ib], h[ic]) - h[ic]) <= BOX_SPLIT_EXCESS:
            return [self.swept_sphere()]
        part = h.copy()
        part[ib] /= 2.0
        part[ic] /= 2.0
        out = []
        for sb in (-1.0, 1.0):
            for sc in (-1.0, 1.0):
                local = np.eye(4)
                local[ib, 3] = sb * part[ib]
                local[ic, 3] = sc * part[ic]
                sub = Shape("box", tuple(float(x) for x in 2.0 * part), self.origin @ local, self.name)
                out.append(sub.swept_sphere())
        return out

    def local_support_points(self) -> Array:
        """Points (n, 3) in the shape frame whose convex hull contains the shape.

        For cylinders and capsules these are the end-cap centres; ``radius_margin``
        gives what must be added around them.
        """
        if self.kind == "box":
            h = np.asarray(self.size) / 2.0
            signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
            return signs * h
        if self.kind in ("cylinder", "capsule"):
            half = self.size[1] / 2.0
            return np.array([[0.0, 0.0, -half], [0.0, 0.0, half]])
        if self.kind == "sphere":
            return np.zeros((1, 3))
        if self.kind == "mesh":
            assert self.mesh is not None
            return self.mesh[0]
        raise ValueError(f"unknown shape kind {self.kind!r}")

    @property
    def radius_margin(self) -> float:
        """Radius to add around ``local_support_points`` so the union covers the shape."""
        if self.kind in ("cylinder", "capsule", "sphere"):
            return float(self.size[0])
        return 0.0

    def support_points(self) -> Array:
        """``local_support_points`` in the carrying body's frame."""
        P = self.local_support_points()
        return P @ self.origin[:3, :3].T + self.origin[:3, 3]

    def max_distance_from(self, point: Array) -> float:
        """An upper bound (exact for box, sphere, capsule, mesh) on |x - point| over the shape."""
        d = np.linalg.norm(self.support_points() - point, axis=1).max()
        return float(d + self.radius_margin)

    def max_distance_from_line(self, point: Array, direction: Array) -> float:
        """An upper bound on the distance from the line (point, unit direction) to the shape."""
        rel = self.support_points() - point
        perp = rel - np.outer(rel @ direction, direction)
        return float(np.linalg.norm(perp, axis=1).max() + self.radius_margin)

    def sample_surface(self, rng: np.random.Generator, n: int) -> Array:
        """Points (n, 3) on the shape's surface, in the carrying body's frame (for tests)."""
        if self.kind == "box":
            h = np.asarray(self.size) / 2.0
            P = rng.uniform(-h, h, size=(n, 3))
            axis = rng.integers(0, 3, n)
            P[np.arange(n), axis] = h[axis] * rng.choice([-1.0, 1.0], n)
        elif self.kind == "sphere":
            d = rng.normal(size=(n, 3))
            P = self.size[0] * d / np.linalg.norm(d, axis=1, keepdims=True)
        elif self.kind in ("cylinder", "capsule"):
            r, half = self.size[0], self.size[1] / 2.0
            phi = rng.uniform(0.0, 2.0 * np.pi, n)
            P = np.stack([r * np.cos(phi), r * np.sin(phi), rng.uniform(-half, half, n)], axis=1)
            ends = rng.random(n) < 0.5
            m = int(ends.sum())
            if self.kind == "cylinder":
                rr = r * np.sqrt(rng.random(m))
                P[ends] = np.stack([rr * np.cos(phi[ends]), rr * np.sin(phi[ends]), rng.choice([-half, half], m)], axis=1)
            else:
                d = rng.normal(size=(m, 3))
                d /= np.linalg.norm(d, axis=1, keepdims=True)
                P[ends] = r * d + np.outer(np.where(d[:, 2] >= 0, half, -half), [0.0, 0.0, 1.0])
        elif self.kind == "mesh":
            assert self.mesh is not None
            verts, faces = self.mesh
            f = faces[rng.integers(0, len(faces), n)]
            w = rng.dirichlet(np.ones(3), n)
            P = np.einsum("nk,nkd->nd", w, verts[f])
        else:
            raise ValueError(f"unknown shape kind {self.kind!r}")
        return P @ self.origin[:3, :3].T + self.origin[:3, 3]


def robot_shape_problem(shape: Shape) -> str:
    """Why a robot's collision shape cannot be used ("" when it can): a primitive's sizes
    positive, finite and at most ``MAX_SIZE_M``, a mesh's scale positive, finite and at most
    ``MAX_MESH_SCALE`` (its extent is the URDF reader's to bound), and a finite placement."""
    size = np.asarray(shape.size, dtype=float)
    top, what = (MAX_MESH_SCALE, "a mesh's scale factors") if shape.kind == "mesh" else (MAX_SIZE_M, "sizes")
    if not np.all(np.isfinite(size)) or np.any(size <= 0) or np.any(size > top):
        return f"{what} must be positive, finite and at most {top:g}{'' if shape.kind == 'mesh' else ' m'}, got {list(shape.size)}"
    if not np.all(np.isfinite(shape.origin)):
        return "its origin is not finite"
    return ""


def robot_shapes_problem(body_shapes: Iterable[Any]) -> str:
    """"robot link 'x': <why>" for the first of a robot's ``BodyShape``s that
    ``robot_shape_problem`` refuses, "" when none."""
    for bs in body_shapes:
        problem = robot_shape_problem(bs.shape)
        if problem:
            return f"robot link {bs.link!r}: {problem}"
    return ""


def load_mesh(path: Path, scale: tuple[float, float, float]) -> tuple[Array, Array]:
    """Vertices (n, 3) and triangles (m, 3) of a mesh file (STL, OBJ, PLY, ... via trimesh)."""
    import trimesh

    try:
        mesh = trimesh.load(str(path), force="mesh")
    except Exception as exc:
        raise ValueError(f"{path}: cannot read mesh: {exc}") from exc
    if not hasattr(mesh, "faces") or len(mesh.faces) == 0:
        raise ValueError(f"{path}: mesh has no triangles")
    verts = np.asarray(mesh.vertices, dtype=float) * np.asarray(scale, dtype=float)
    return verts, np.asarray(mesh.faces, dtype=np.int32)
