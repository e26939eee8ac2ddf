"""Serial-arm kinematics from URDF: limits, forward kinematics, Jacobian, collision shapes.

The arm's degrees of freedom are the ``dof`` independent revolute, continuous or prismatic
joints on the chain from ``base_link`` to ``tip_link``. Each moving *body* b is the child
link of one moving joint together with every link fixed to it (camera, gripper, tool
frames hang off the last body). Bodies form a tree rooted at the base: the chain's joints
give bodies 0..dof-1 in chain order; a ``<mimic>`` joint that follows a chain joint adds a
body too (in the chain or off it), moving as q_b = m_b·q[master_b] + o_b. Every other
moving joint off the chain (a gripper's fingers, a second arm) is *held*: at the value
the cell declares (``held``), else 0 clipped into its limits, and its links' geometry is
kept, fixed to the body they hang from. Links above ``base_link`` are placed relative to
it the same way.

Forward kinematics, batched over M configurations::

    T_b = T_parent(b) · O_b · X_b(q_b),  X_b = Rot(a_b, q_b) (revolute) or Trans(a_b·q_b) (prismatic)

Geometric Jacobian of a frame origin p on body b (base frame, rows vx vy vz ωx ωy ωz),
summed over the ancestors a of b (b included) into the column of a's master joint::

    J[:, master_a] += m_a · [z_a × (p − o_a); z_a]   (revolute),   m_a · [z_a; 0]   (prismatic)

with z_a the body's joint axis and o_a its origin in the base frame.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from planner.shapes import Shape
from planner.transforms import Array, cross, inv_transform
from planner.urdf import UrdfError, UrdfJoint, UrdfModel, parse_urdf

if TYPE_CHECKING:  # annotations only: the cell module reads robots (to check a cell), never the other way round
    from planner.cell import Cell


@dataclass(frozen=True)
class BodyShape:
    """A collision shape carried by body ``body`` (-1 is the fixed base)."""

    body: int
    link: str
    shape: Shape


def joint_motion(j: UrdfJoint, value: float) -> Array:
    """X(q) (4, 4) of one joint: rotation about or translation along its axis."""
    X = np.eye(4)
    if j.type == "prismatic":
        X[:3, 3] = j.axis * value
    elif j.type in ("revolute", "continuous"):
        x, y, z = j.axis
        K = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
        X[:3, :3] = np.eye(3) + np.sin(value) * K + (1.0 - np.cos(value)) * (K @ K)
    return X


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
        body_parent: Sequence[int] | None = None,
        body_master: Sequence[int] | None = None,
        body_multiplier: Sequence[float] | None = None,
        body_offset: Sequence[float] | None = None,
        prismatic: Sequence[bool] | None = None,
        held: Mapping[str, float] | None = None,
        body_joints: Sequence[str] | None = None,
    ) -> None:
        self.name = name
        self.joint_names = joint_names
        self.joint_origins = np.asarray(joint_origins, dtype=float).reshape(-1, 4, 4)  # (n_bodies, 4, 4): O_b
        self.axes = np.asarray(axes, dtype=float).reshape(-1, 3)  # (n_bodies, 3), unit, in body b's frame
        nb = len(self.axes)
        dof = len(joint_names)
        self.lower = lower
        self.upper = upper
        self.velocity_limit = velocity_limit
        self.frames = frames  # link -> (body, offset in body frame)
        self.shapes = shapes
        self.tip_link = tip_link
        self.base_link = base_link
        self.source = source
        self.body_parent = np.asarray(range(-1, nb - 1) if body_parent is None else body_parent, dtype=int)
        self.body_master = np.asarray(range(nb) if body_master is None else body_master, dtype=int)
        self.body_multiplier = np.ones(nb) if body_multiplier is None else np.asarray(body_multiplier, dtype=float)
        self.body_offset = np.zeros(nb) if body_offset is None else np.asarray(body_offset, dtype=float)
        self.prismatic = np.zeros(nb, dtype=bool) if prismatic is None else np.asarray(prismatic, dtype=bool)
        self.held = dict(held or {})  # off-chain joints and the values they are held at
        self.body_joints = list(joint_names) if body_joints is None else list(body_joints)
        if np.any(self.body_parent >= np.arange(nb)) or np.any(self.body_master >= dof) or np.any(self.body_master < 0):
            raise ValueError("bodies must come after their parents and follow one of the dof joints")
        self._tip_body, self._tip_offset = frames[tip_link]
        K = np.zeros((nb, 4, 4))
        for k, (x, y, z) in enumerate(self.axes):
            if self.prismatic[k]:
                K[k, :3, 3] = [x, y, z]
            else:
                K[k, :3, :3] = [[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]]
        # body_transforms' L_b = O_b + sin q·O_b·K_b + (1 − cos q)·O_b·K_b²: the coefficient
        # of sin q (of q for a prismatic body) and of 1 − cos q (zero for a prismatic body)
        self._sin_coeff = self.joint_origins @ K
        self._vers_coeff = self.joint_origins @ K @ K
        self._simple = (
            nb == dof
            and not self.prismatic.any()
            and np.array_equal(self.body_parent, np.arange(-1, nb - 1))
            and np.array_equal(self.body_master, np.arange(nb))
            and np.all(self.body_multiplier == 1.0)
            and np.all(self.body_offset == 0.0)
        )
        # ancestors (body b's chain to the base, b included) and the Jacobian's body -> joint map
        anc = np.zeros((nb, nb), dtype=bool)
        for b in range(nb):
            a = b
            while a >= 0:
                anc[b, a] = True
                a = self.body_parent[a]
        self.ancestors = anc
        P = np.zeros((nb, dof))
        P[np.arange(nb), self.body_master] = self.body_multiplier
        self._jmap = np.concatenate([anc[:, :, None] * P[None], np.zeros((1, nb, dof))])  # row nb: the base

    @property
    def dof(self) -> int:
        return len(self.joint_names)

    @property
    def n_bodies(self) -> int:
        """Moving bodies: ``dof`` plus one per mimic joint that follows a chain joint."""
        return len(self.axes)

    @property
    def joint_prismatic(self) -> Array:
        """(dof,) bool: which degrees of freedom are prismatic (metres, not radians)."""
        return np.array([self.prismatic[self.body_joints.index(n)] for n in self.joint_names], dtype=bool)

    def body_values(self, Q: Array) -> Array:
        """q_b = m_b·q[master_b] + o_b for every body: (..., n_bodies)."""
        Q = np.asarray(Q, dtype=float)
        if self._simple:
            return Q
        return Q[..., self.body_master] * self.body_multiplier + self.body_offset

    # ------------------------------------------------------------------ loading
    @classmethod
    def from_urdf(
        cls,
        path: str | Path,
        base_link: str | None = None,
        tip_link: str | None = None,
        held: Mapping[str, float] | None = None,
        package_path: Sequence[str | Path] = (),
    ) -> Robot:
        model = parse_urdf(path, package_path)
        return cls.from_model(model, base_link, tip_link, held)

    @classmethod
    def from_cell(cls, cell: Cell) -> Robot:
        """The cell's robot, with the cell's joint limits, held joints and velocity scale applied."""
        robot = cls.from_urdf(cell.urdf_path(), cell.robot.base_link, cell.robot.tip_link, cell.held_values(), cell.package_path())
        robot.lower, robot.upper = joint_limits(cell, robot)
        robot.velocity_limit = robot.velocity_limit * cell.robot.velocity_scale
        return robot

    @classmethod
    def from_model(
        cls, model: UrdfModel, base_link: str | None = None, tip_link: str | None = None, held: Mapping[str, float] | None = None
    ) -> Robot:
        path = model.path
        held = dict(held or {})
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
        chain = [j for j in path_joints if j.type != "fixed" and j.mimic is None]
        if not chain:
            raise UrdfError(f"{path}: no moving joint between {base_link!r} and {tip_link!r}")
        dof_index = {j.name: i for i, j in enumerate(chain)}
        joints = {j.name: j for j in model.joints}
        for name in held:
            if name not in joints:
                raise UrdfError(f"{path}: held joint {name!r} is not a joint of this URDF")
            if name in dof_index:
                raise UrdfError(f"{path}: held joint {name!r} is on the chain {base_link!r} -> {tip_link!r}; it is a degree of freedom")
            if joints[name].mimic is not None:
                raise UrdfError(f"{path}: held joint {name!r} mimics {joints[name].mimic[0]!r}; hold the master instead")
            if joints[name].type == "fixed":
                raise UrdfError(f"{path}: held joint {name!r} is fixed")

        def resolve(j: UrdfJoint) -> tuple[int | None, float, float]:
            """(dof index or None if constant, multiplier, offset) of joint j's value."""
            mult, off = 1.0, 0.0
            while j.mimic is not None:  # q = m·q_master + o, composed along the mimic chain
                master, m, o = j.mimic
                off, mult = off + mult * o, mult * m
                j = joints[master]
            if j.name in dof_index:
                return dof_index[j.name], mult, off
            lo, hi = (j.lower, j.upper) if np.isfinite(j.lower) else (-np.pi, np.pi)
            v = float(held.get(j.name, np.clip(0.0, lo, hi)))
            if not (np.isfinite(v) and lo - 1e-12 <= v <= hi + 1e-12):
                raise UrdfError(f"{path}: held joint {j.name!r} value {v} outside its limits [{lo}, {hi}]")
            return None, 0.0, mult * v + off

        frames: dict[str, tuple[int, Array]] = {base_link: (-1, np.eye(4))}
        origins, axes, names, lo, hi, vel = [], [], [], [], [], []
        parent, master, mults, offs, prism, bjoints = [], [], [], [], [], []
        held_used: dict[str, float] = {}

        def add_body(j: UrdfJoint, par: int, pre: Array, m_idx: int, mult: float, off: float) -> int:
            origins.append(pre @ j.origin)
            axes.append(j.axis)
            parent.append(par)
            master.append(m_idx)
            mults.append(mult)
            offs.append(off)
            prism.append(j.type == "prismatic")
            bjoints.append(j.name)
            return len(origins) - 1

        body, acc = -1, np.eye(4)
        for j in path_joints:
            if j.type == "fixed":
                acc = acc @ j.origin
            else:
                idx, mult, off = resolve(j) if j.mimic is not None else (dof_index[j.name], 1.0, 0.0)
                if idx is None:
                    acc = acc @ j.origin @ joint_motion(j, off)
                    held_used[j.name] = off
                else:
                    if j.mimic is None:
                        names.append(j.name)
                        lo.append(j.lower)
                        hi.append(j.upper)
                        vel.append(j.velocity)
                    body, acc = add_body(j, body, acc, idx, mult, off), np.eye(4)
            frames[j.child] = (body, acc.copy())

        # the rest of the tree, from every placed link outwards (children and, above the base, parents)
        on_path = {j.name for j in path_joints}
        stack = list(frames)
        while stack:
            ln = stack.pop()
            b, off_l = frames[ln]
            for j in model.child_joints(ln):
                if j.name in on_path or j.child in frames:
                    continue
                if j.type == "fixed":
                    frames[j.child] = (b, off_l @ j.origin)
                else:
                    idx, mult, off = resolve(j)
                    if idx is None:
                        frames[j.child] = (b, off_l @ j.origin @ joint_motion(j, off))
                        held_used[j.name] = off
                    else:
                        frames[j.child] = (add_body(j, b, off_l, idx, mult, off), np.eye(4))
                stack.append(j.child)
            pj = model.parent_joint(ln)
            if pj is not None and pj.parent not in frames and b == -1:
                if pj.type == "fixed":
                    X = pj.origin
                else:
                    idx, _, off = resolve(pj)
                    if idx is not None:
                        raise UrdfError(
                            f"{path}: joint {pj.name!r} above base_link {base_link!r} mimics a chain joint: the base would move"
                        )
                    X = pj.origin @ joint_motion(pj, off)
                    held_used[pj.name] = off
                frames[pj.parent] = (-1, off_l @ inv_transform(X))
                stack.append(pj.parent)
        unplaced = [ln for ln in model.links if ln not in frames]
        if unplaced:
            raise UrdfError(f"{path}: links {unplaced[:5]} are not connected to base_link {base_link!r}")

        shapes = [BodyShape(b, ln, _place(s, off)) for ln, (b, off) in frames.items() for s in model.links[ln]]
        for j in chain:
            if not np.isfinite(j.lower) or not np.isfinite(j.upper):
                raise UrdfError(f"{path}: joint {j.name!r} has no finite limits")
        for name, v in zip(names, vel):
            if not np.isfinite(v):
                raise UrdfError(f"{path}: joint {name!r} has no velocity limit: give its <limit> a velocity=... (rad/s, or m/s for a "
                                "prismatic joint); the servo bounds every command by it")
        return cls(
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
            parent,
            master,
            mults,
            offs,
            prism,
            {k: held_used[k] for k in sorted(held_used)},
            bjoints,
        )

    # --------------------------------------------------------------- kinematics
    def body_transforms(self, Q: Array) -> Array:
        """Body frames in the base frame: (M, n_bodies, 4, 4) for Q (M, dof), or (n_bodies, 4, 4) for q (dof,).

        With Rodrigues, O_b·Rot(a, q) = O_b + sin q · O_b·K + (1 − cos q) · O_b·K², and for a
        prismatic body O_b·Trans(a q) = O_b + q · O_b·K with K = [0 a; 0 0], so each body
        costs one precomputed linear combination and one product.
        """
        Q = np.asarray(Q, dtype=float)
        V = self.body_values(Q)
        nb = self.n_bodies
        s = np.where(self.prismatic, V, np.sin(V))
        c1 = np.where(self.prismatic, 0.0, 1.0 - np.cos(V))
        par = self.body_parent
        if Q.ndim == 1:
            out = np.empty((nb, 4, 4))
            T = np.eye(4)
            for k in range(nb):
                L = self.joint_origins[k] + s[k] * self._sin_coeff[k] + c1[k] * self._vers_coeff[k]
                if self._simple:
                    T = T @ L
                else:
                    T = L if par[k] < 0 else out[par[k]] @ L
                out[k] = T
            return out
        M = Q.shape[0]
        out = np.empty((M, nb, 4, 4))
        T = None
        for k in range(nb):
            L = self.joint_origins[k] + s[:, k, None, None] * self._sin_coeff[k] + c1[:, k, None, None] * self._vers_coeff[k]
            if self._simple:
                T = L if T is None else T @ L
            else:
                T = L if par[k] < 0 else out[:, par[k]] @ L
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
        T = (Tb[..., body, :, :] if body >= 0 else np.broadcast_to(np.eye(4), (*Tb.shape[:-3], 4, 4))) @ (
            off if offset is None else off @ offset
        )
        p = T[..., :3, 3]
        z = np.einsum("...kij,kj->...ki", Tb[..., :3, :3], self.axes)  # (..., n_bodies, 3)
        if self._simple:
            Jv = cross(z, p[..., None, :] - Tb[..., :3, 3])
            mask = np.arange(self.dof) <= body
            J = np.concatenate([Jv, z], axis=-1) * mask[:, None]
            return T, np.swapaxes(J, -1, -2)
        Jv = np.where(self.prismatic[:, None], z, cross(z, p[..., None, :] - Tb[..., :3, 3]))
        Jw = np.where(self.prismatic[:, None], 0.0, z)
        cols = np.swapaxes(np.concatenate([Jv, Jw], axis=-1), -1, -2)  # (..., 6, n_bodies)
        return T, cols @ self._jmap[body]

    def within_limits(self, q: Array, tol: float = 0.0) -> bool:
        q = np.asarray(q)
        return bool(np.all(q >= self.lower - tol) and np.all(q <= self.upper + tol))


def joint_limits(cell: Cell, robot: Robot) -> tuple[Array, Array]:
    """The cell's joint limits: the URDF's, tightened by robot.lower_deg / upper_deg."""
    lo, hi = robot.lower.copy(), robot.upper.copy()
    scale = np.where(robot.joint_prismatic, 1e-3, math.pi / 180.0)
    if cell.robot.lower_deg is not None:
        lo = np.maximum(lo, np.asarray(cell.robot.lower_deg) * scale)
    if cell.robot.upper_deg is not None:
        hi = np.minimum(hi, np.asarray(cell.robot.upper_deg) * scale)
    return lo, hi


def _place(shape: Shape, offset: Array) -> Shape:
    return Shape(shape.kind, shape.size, offset @ shape.origin, shape.name, shape.mesh_path, shape.mesh)


def _default_tip(model: UrdfModel, base: str) -> str:
    """The end of the longest chain of independent moving joints below ``base``, then down a unique fixed chain."""

    def depth(link: str) -> tuple[int, list[str]]:
        best: tuple[int, list[str]] = (0, [link])
        tied = False
        for j in model.child_joints(link):
            d, tail = depth(j.child)
            d += j.type != "fixed" and j.mimic is None
            if d > best[0]:
                best, tied = (d, [link, *tail]), False
            elif d == best[0] and d > 0:
                tied = True
        if tied:
            raise UrdfError(f"{model.path}: two chains of equal length below {link!r}; name the tip_link")
        return best

    n, chain = depth(base)
    if n == 0:
        raise UrdfError(f"{model.path}: no moving joint below {base!r}")
    # stop at the last link reached by a moving joint, then follow single fixed children
    last = max(i for i, ln in enumerate(chain) if i > 0 and model.parent_joint(ln).type != "fixed" and model.parent_joint(ln).mimic is None)  # type: ignore[union-attr]
    tip = chain[last]
    while len(kids := model.child_joints(tip)) == 1 and kids[0].type == "fixed":
        tip = kids[0].child
    return tip
