"""A URDF reader for serial arms: joints, limits and collision geometry.

Only what the planner needs is read (no visuals, inertias or transmissions). Every
problem is reported as a ``UrdfError`` that names the file and the element.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from planner.shapes import Shape, load_mesh
from planner.transforms import Array, make_transform, rpy_matrix


class UrdfError(ValueError):
    """A URDF file that cannot be used, with the file and the reason."""


@dataclass
class UrdfJoint:
    name: str
    type: str  # revolute, continuous, fixed
    parent: str
    child: str
    origin: Array
    axis: Array
    lower: float = -np.inf
    upper: float = np.inf
    velocity: float = np.inf


@dataclass
class UrdfModel:
    name: str
    path: Path
    links: dict[str, list[Shape]] = field(default_factory=dict)
    joints: list[UrdfJoint] = field(default_factory=list)

    def child_joints(self, link: str) -> list[UrdfJoint]:
        return [j for j in self.joints if j.parent == link]

    def parent_joint(self, link: str) -> UrdfJoint | None:
        for j in self.joints:
            if j.child == link:
                return j
        return None


def _floats(path: Path, el: ET.Element, attr: str, n: int, default: str | None = None) -> Array:
    raw = el.get(attr, default)
    where = f"<{el.tag}{' name=' + repr(el.get('name')) if el.get('name') else ''}>"
    if raw is None:
        raise UrdfError(f"{path}: {where} is missing the attribute {attr!r}")
    try:
        vals = np.array([float(x) for x in raw.split()], dtype=float)
    except ValueError:
        raise UrdfError(f"{path}: {where} attribute {attr}={raw!r} is not {n} number(s)") from None
    if vals.size != n or not np.all(np.isfinite(vals)):
        raise UrdfError(f"{path}: {where} attribute {attr}={raw!r} must be {n} finite number(s)")
    return vals


def _origin(path: Path, parent: ET.Element) -> Array:
    o = parent.find("origin")
    if o is None:
        return np.eye(4)
    return make_transform(rpy_matrix(_floats(path, o, "rpy", 3, "0 0 0")), _floats(path, o, "xyz", 3, "0 0 0"))


def _shape(path: Path, link: str, col: ET.Element, index: int) -> Shape:
    name = col.get("name") or f"{link}_{index}"
    geom = col.find("geometry")
    if geom is None or len(geom) == 0:
        raise UrdfError(f"{path}: link {link!r} collision {name!r} has no <geometry>")
    g = geom[0]
    origin = _origin(path, col)
    if g.tag == "box":
        size = tuple(_floats(path, g, "size", 3))
    elif g.tag in ("cylinder", "capsule"):
        size = (float(_floats(path, g, "radius", 1)[0]), float(_floats(path, g, "length", 1)[0]))
    elif g.tag == "sphere":
        size = (float(_floats(path, g, "radius", 1)[0]),)
    elif g.tag == "mesh":
        fn = g.get("filename")
        if not fn:
            raise UrdfError(f"{path}: link {link!r} mesh {name!r} has no filename")
        mesh_path = Path(fn.removeprefix("file://"))
        if fn.startswith("package://"):
            mesh_path = Path(*Path(fn.removeprefix("package://")).parts[1:])
        if not mesh_path.is_absolute():
            mesh_path = path.parent / mesh_path
        if not mesh_path.is_file():
            raise UrdfError(f"{path}: link {link!r} mesh {name!r}: file {mesh_path} not found")
        scale = tuple(_floats(path, g, "scale", 3, "1 1 1"))
        try:
            mesh = load_mesh(mesh_path, scale)  # type: ignore[arg-type]
        except ValueError as exc:
            raise UrdfError(f"{path}: link {link!r}: {exc}") from None
        return Shape("mesh", scale, origin, name, mesh_path, mesh)
    else:
        raise UrdfError(f"{path}: link {link!r} collision {name!r}: unsupported geometry <{g.tag}>")
    if any(v <= 0 for v in size):
        raise UrdfError(f"{path}: link {link!r} collision {name!r}: <{g.tag}> dimensions must be positive, got {size}")
    return Shape(g.tag, size, origin, name)


def parse_urdf(path: str | Path) -> UrdfModel:
    path = Path(path)
    try:
        root = ET.parse(path).getroot()
    except FileNotFoundError:
        raise UrdfError(f"{path}: URDF file not found") from None
    except ET.ParseError as exc:
        raise UrdfError(f"{path}: not well-formed XML: {exc}") from None
    if root.tag != "robot":
        raise UrdfError(f"{path}: root element is <{root.tag}>, expected <robot>")
    model = UrdfModel(name=root.get("name", path.stem), path=path)
    for link in root.findall("link"):
        lname = link.get("name")
        if not lname:
            raise UrdfError(f"{path}: a <link> has no name")
        if lname in model.links:
            raise UrdfError(f"{path}: link {lname!r} is defined twice")
        model.links[lname] = [_shape(path, lname, c, i) for i, c in enumerate(link.findall("collision"))]
    for j in root.findall("joint"):
        jname = j.get("name") or "?"
        jtype = j.get("type")
        if jtype not in ("revolute", "continuous", "fixed"):
            raise UrdfError(f"{path}: joint {jname!r} has type {jtype!r}; supported: revolute, continuous, fixed")
        p, c = j.find("parent"), j.find("child")
        if p is None or c is None or not p.get("link") or not c.get("link"):
            raise UrdfError(f"{path}: joint {jname!r} needs <parent link=...> and <child link=...>")
        for ln in (p.get("link"), c.get("link")):
            if ln not in model.links:
                raise UrdfError(f"{path}: joint {jname!r} refers to unknown link {ln!r}")
        axis = np.array([1.0, 0.0, 0.0])
        if (a := j.find("axis")) is not None:
            axis = _floats(path, a, "xyz", 3)
        if jtype != "fixed":
            n = np.linalg.norm(axis)
            if n < 1e-9:
                raise UrdfError(f"{path}: joint {jname!r} has a zero axis")
            axis = axis / n
        uj = UrdfJoint(jname, jtype, str(p.get("link")), str(c.get("link")), _origin(path, j), axis)
        lim = j.find("limit")
        if jtype == "revolute":
            if lim is None:
                raise UrdfError(f"{path}: revolute joint {jname!r} has no <limit>")
            uj.lower = float(_floats(path, lim, "lower", 1)[0])
            uj.upper = float(_floats(path, lim, "upper", 1)[0])
            if not uj.lower < uj.upper:
                raise UrdfError(f"{path}: joint {jname!r} has lower limit {uj.lower} >= upper limit {uj.upper}")
        if lim is not None and jtype != "fixed" and lim.get("velocity") is not None:
            uj.velocity = float(_floats(path, lim, "velocity", 1)[0])
            if not uj.velocity > 0:
                raise UrdfError(f"{path}: joint {jname!r} has a non-positive velocity limit {uj.velocity}")
        if jtype == "continuous":
            uj.lower, uj.upper = -np.pi, np.pi
        model.joints.append(uj)
    children = [j.child for j in model.joints]
    if len(set(children)) != len(children):
        raise UrdfError(f"{path}: a link has more than one parent joint (not a tree)")
    if not model.links:
        raise UrdfError(f"{path}: no links")
    return model
