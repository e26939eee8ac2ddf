"""Serial-arm kinematics from URDF: limits, forward kinematics, Jacobian, collision shapes.

The arm is a chain of ``dof`` revolute joints from ``base_link`` to ``tip_link``. Each
moving *body* k is the child link of joint k together with every link fixed to it
(camera, gripper, tool frames hang off the last body). Body frames are the URDF child
link frames of the joints, so joint k turns body k about ``axis[k]`` through the body
frame origin.

Forward kinematics, batched over M configurations::

    T_k = T_{k-1} · O_k · Rot(axis_k, q_k),   T_{-1} = I (the base frame)

Geometric Jacobian of the tool frame origin p (base frame, rows vx vy vz ωx ωy ωz)::

    J[:3, k] = z_k × (p − o_k),   J[3:, k] = z_k

with z_k the joint axis and o_k the body-frame origin in the base frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from planner.cell import Cell, joint_limits
from planner.shapes import Shape
from planner.transforms import Array, cross
from planner.urdf import UrdfError, UrdfModel, parse_urdf


@dataclass(frozen=True)
class BodyShape:
    """A collision shape carried by body ``body`` (-1 is the fixed base)."""

    body: int
    link: str
    shape: Shape


class Robot:
    def __init__(
        self,
        name: str,
        joint_names: list[str],
        joint_origins: Array,
        axes: Array,
        lower: Array,
        upper: Array,
        velocity_limit: Array,
        frames: dict[str, tuple[int, Array]],
        shapes: list[BodyShape],
        tip_link: str,
        base_link: str,
        source: Path | None = None,
    ) -> None:
        self.name = name
        self.joint_names = joint_names
        self.joint_origins = joint_origins  # (dof, 4, 4): O_k
        self.axes = axes  # (dof, 3), unit, in body k's frame
        self.lower = lower
        self.upper = upper
        self.velocity_limit = velocity_limit
        self.frames = frames  # link -> (body, offset in body frame)
        self.shapes = shapes
        self.tip_link = tip_link
        self.base_link = base_link
        self.source = source
        self._tip_body, self._tip_offset = frames[tip_link]
        K = np.zeros((self.dof, 4, 4))
        for k, (x, y, z) in enumerate(axes):
            K[k, :3, :3] = [[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]]
        self._O = joint_origins
        self._OK = joint_origins @ K
        self._OK2 = joint_origins @ K @ K

    @property
    def dof(self) -> int:
        return len(self.joint_names)

    # ------------------------------------------------------------------ loading
    @classmethod
    def from_urdf(cls, path: str | Path, base_link: str | None = None, tip_link: str | None = None) -> Robot:
        model = parse_urdf(path)
        return cls.from_model(model, base_link, tip_link)

    @classmethod
    def from_cell(cls, cell: Cell) -> Robot:
        """The cell's robot, with the cell's joint limits and velocity scale applied."""
        robot = cls.from_urdf(cell.urdf_path(), cell.robot.base_link, cell.robot.tip_link)
        robot.lower, robot.upper = joint_limits(cell, robot)
        robot.velocity_limit = robot.velocity_limit * cell.robot.velocity_scale
        return robot

    @classmethod
    def from_model(cls, model: UrdfModel, base_link: str | None = None, tip_link: str | None = None) -> Robot:
        path = model.path
        roots = [ln for ln in model.links if model.parent_joint(ln) is None]
        if base_link is None:
            if len(roots) != 1:
                raise UrdfError(f"{path}: {len(roots)} root links {roots}; name the base_link")
            base_link = roots[0]
        if base_link not in model.links:
            raise UrdfError(f"{path}: base_link {base_link!r} is not a link of this URDF")
        if tip_link is None:
            tip_link = _default_tip(model, base_link)
        if tip_link not in model.links:
            raise UrdfError(f"{path}: tip_link {tip_link!r} is not a link of this URDF")

        path_joints = []
        link = tip_link
        while link != base_link:
            j = model.parent_joint(link)
            if j is None:
                raise UrdfError(f"{path}: tip_link {tip_link!r} is not below base_link {base_link!r}")
            path_joints.append(j)
            link = j.parent
        path_joints.reverse()

        frames: dict[str, tuple[int, Array]] = {base_link: (-1, np.eye(4))}
        origins, axes, names, lo, hi, vel = [], [], [], [], [], []
        body, acc = -1, np.eye(4)
        for j in path_joints:
            if j.type == "fixed":
                acc = acc @ j.origin
            else:
                origins.append(acc @ j.origin)
                axes.append(j.axis)
                names.append(j.name)
                lo.append(j.lower)
                hi.append(j.upper)
                vel.append(j.velocity)
                body, acc = body + 1, np.eye(4)
            frames[j.child] = (body, acc.copy())
        if not names:
            raise UrdfError(f"{path}: no revolute joint between {base_link!r} and {tip_link!r}")

        # links fixed to a chain link but not on the chain (camera, gripper, tool, ...)
        on_path = {j.name for j in path_joints}
        stack = list(frames)
        while stack:
            ln = stack.pop()
            b, off = frames[ln]
            for j in model.child_joints(ln):
                if j.name in on_path or j.type != "fixed" or j.child in frames:
                    continue
                frames[j.child] = (b, off @ j.origin)
                stack.append(j.child)

        shapes = [
            BodyShape(b, ln, _place(s, off)) for ln, (b, off) in frames.items() for s in model.links[ln]
        ]
        robot = cls(
            model.name,
            names,
            np.array(origins),
            np.array(axes),
            np.array(lo, dtype=float),
            np.array(hi, dtype=float),
            np.array(vel, dtype=float),
            frames,
            shapes,
            tip_link,
            base_link,
            path,
        )
        return robot

    # --------------------------------------------------------------- kinematics
    def body_transforms(self, Q: Array) -> Array:
        """Body frames in the base frame: (M, dof, 4, 4) for Q (M, dof), or (dof, 4, 4) for q (dof,).

        With Rodrigues, O_k·Rot(a, q) = O_k + sin q · O_k·K + (1 − cos q) · O_k·K², so each
        joint costs one precomputed linear combination and one product.
        """
        Q = np.asarray(Q, dtype=float)
        s, c1 = np.sin(Q), 1.0 - np.cos(Q)
        if Q.ndim == 1:
            out = np.empty((self.dof, 4, 4))
            T = np.eye(4)
            for k in range(self.dof):
                T = T @ (self._O[k] + s[k] * self._OK[k] + c1[k] * self._OK2[k])
                out[k] = T
            return out
        M = Q.shape[0]
        out = np.empty((M, self.dof, 4, 4))
        T = None
        for k in range(self.dof):
            L = self._O[k] + s[:, k, None, None] * self._OK[k] + c1[:, k, None, None] * self._OK2[k]
            T = L if T is None else T @ L
            out[:, k] = T
        return out

    def frame(self, q: Array, link: str) -> Array:
        """Pose (4, 4) of any link frame at q (or (M, 4, 4) for Q (M, dof))."""
        body, off = self.frames[link]
        if body < 0:
            q = np.asarray(q)
            return off.copy() if q.ndim == 1 else np.broadcast_to(off, (q.shape[0], 4, 4)).copy()
        return self.body_transforms(q)[..., body, :, :] @ off

    def fk(self, q: Array) -> Array:
        """Tool (tip link) pose in the base frame: (4, 4), or (M, 4, 4) for Q (M, dof)."""
        return self.body_transforms(q)[..., self._tip_body, :, :] @ self._tip_offset

    def jacobian(self, q: Array, link: str | None = None) -> Array:
        """Geometric Jacobian (6, dof) of ``link``'s origin (default: the tip), or (M, 6, dof)."""
        return self.pose_and_jacobian(q, link)[1]

    def pose_and_jacobian(self, q: Array, link: str | None = None, offset: Array | None = None) -> tuple[Array, Array]:
        """Pose of ``link`` (default: the tip) times ``offset``, and the geometric Jacobian of that
        frame's origin, from one forward-kinematics pass: ((4, 4), (6, dof)) or ((M, 4, 4), (M, 6, dof))."""
        Tb = self.body_transforms(q)
        body, off = self.frames[link or self.tip_link]
        T = Tb[..., body, :, :] @ (off if offset is None else off @ offset)
        p = T[..., :3, 3]
        z = np.einsum("...kij,kj->...ki", Tb[..., :3, :3], self.axes)  # (..., dof, 3)
        Jv = cross(z, p[..., None, :] - Tb[..., :3, 3])
        mask = np.arange(self.dof) <= body
        J = np.concatenate([Jv, z], axis=-1) * mask[:, None]
        return T, np.swapaxes(J, -1, -2)

    def within_limits(self, q: Array, tol: float = 0.0) -> bool:
        q = np.asarray(q)
        return bool(np.all(q >= self.lower - tol) and np.all(q <= self.upper + tol))


def _place(shape: Shape, offset: Array) -> Shape:
    return Shape(shape.kind, shape.size, offset @ shape.origin, shape.name, shape.mesh_path, shape.mesh)


def _default_tip(model: UrdfModel, base: str) -> str:
    """The end of the longest revolute chain below ``base``, then down a unique fixed chain."""

    def depth(link: str) -> tuple[int, list[str]]:
        best: tuple[int, list[str]] = (0, [link])
        tied = False
        for j in model.child_joints(link):
            d, tail = depth(j.child)
            d += j.type != "fixed"
            if d > best[0]:
                best, tied = (d, [link, *tail]), False
            elif d == best[0] and d > 0:
                tied = True
        if tied:
            raise UrdfError(f"{model.path}: two chains of equal length below {link!r}; name the tip_link")
        return best

    n, chain = depth(base)
    if n == 0:
        raise UrdfError(f"{model.path}: no revolute joint below {base!r}")
    # stop at the last link reached by a revolute joint, then follow single fixed children
    last = max(i for i, ln in enumerate(chain) if i > 0 and model.parent_joint(ln).type != "fixed")  # type: ignore[union-attr]
    tip = chain[last]
    while len(kids := model.child_joints(tip)) == 1 and kids[0].type == "fixed":
        tip = kids[0].child
    return tip
