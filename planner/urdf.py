"""URDF files read through yourdfpy, checked strictly, with ``package://`` resolved.

yourdfpy (pure Python, maintained, the URDF reader of the trimesh ecosystem) builds the
model: links, collision elements, joints with origins, axes, limits and ``<mimic>``. It
is lenient by design (it recovers from malformed XML and accepts missing numbers), so
the file is first parsed strictly here and every number the planner uses is checked
(finite, the right count, positive sizes, ordered limits). Every problem is a
``UrdfError`` naming the file, the joint or link, and why. Only what the planner needs
is read: no visuals, inertias or transmissions.

Mesh files are found by :func:`resolve_mesh`: ``package://pkg/rest`` through a search
path (``package_path`` arguments, then ``ROS_PACKAGE_PATH``, then the directories above
the URDF), ``file://`` and plain paths relative to the URDF's directory.
"""

from __future__ import annotations

import io
import os
import re
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from planner.extents import MAX_MESH_SCALE, MAX_REACH_M, MAX_SIZE_M
from planner.shapes import Shape, load_mesh
from planner.transforms import Array

JOINT_TYPES = ("revolute", "continuous", "prismatic", "fixed")
MAX_JOINT_VALUE = 1e3  # |revolute joint limit| [rad] (a prismatic one is bounded by MAX_REACH_M)
MAX_JOINT_SPEED = 1e3  # velocity limit [rad/s or m/s]
MAX_ANGLE = 1e3  # |rpy| [rad]: any angle, but no number whose sine has lost its precision
MAX_MIMIC_MULTIPLIER = 100.0
MAX_AXIS = 1e3  # |axis component| (the axis is normalised; a huge one overflows its norm)


class UrdfError(ValueError):
    """A URDF file that cannot be used, with the file and the reason."""


@dataclass
class UrdfJoint:
    name: str
    type: str  # revolute, continuous, prismatic, fixed
    parent: str
    child: str
    origin: Array
    axis: Array
    lower: float = -np.inf
    upper: float = np.inf
    velocity: float = np.inf
    mimic: tuple[str, float, float] | None = None  # (master joint, multiplier, offset): q = m·q_master + o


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

    def joint(self, name: str) -> UrdfJoint:
        for j in self.joints:
            if j.name == name:
                return j
        raise KeyError(name)


# ------------------------------------------------------------------ search path
def package_search_path(extra: Sequence[str | Path] = ()) -> list[Path]:
    """Directories searched for ``package://`` packages: ``extra``, then ``ROS_PACKAGE_PATH``."""
    dirs = [Path(p) for p in extra]
    dirs += [Path(p) for p in os.environ.get("ROS_PACKAGE_PATH", "").split(os.pathsep) if p]
    return dirs


def prepend_package_path(dirs: Sequence[str | Path]) -> None:
    """Put ``dirs`` first in ``ROS_PACKAGE_PATH`` for this process and the ones it starts
    (``--package-path`` of the CLI: service workers and campaign processes inherit it)."""
    old = [p for p in os.environ.get("ROS_PACKAGE_PATH", "").split(os.pathsep) if p]
    os.environ["ROS_PACKAGE_PATH"] = os.pathsep.join([str(Path(d).resolve()) for d in dirs] + old)


_PKG_NAME = re.compile(r"<name>\s*([^<\s]+)\s*</name>")


def _declares(directory: Path, package: str) -> bool:
    """Whether ``directory`` is ROS package ``package``: by its name, or its package.xml's <name>."""
    if directory.name == package:
        return True
    xml = directory / "package.xml"
    if not xml.is_file():
        return False
    try:
        m = _PKG_NAME.search(xml.read_text(encoding="utf-8", errors="replace"))
    except OSError:
        return False
    return bool(m and m.group(1) == package)


def find_package(package: str, search: Sequence[Path], urdf_path: Path, depth: int = 3) -> Path | None:
    """The directory of ROS package ``package``: a search-path entry that is the package, or
    holds it up to ``depth`` levels down; failing that a directory above the URDF that is it."""
    for root in search:
        if not root.is_dir():
            continue
        level = [root]
        for _ in range(depth + 1):
            nxt = []
            for d in level:
                if _declares(d, package):
                    return d
                try:
                    nxt += sorted(c for c in d.iterdir() if c.is_dir() and not c.name.startswith("."))
                except OSError:
                    continue
            level = nxt
    for d in urdf_path.resolve().parents:
        if _declares(d, package):
            return d
    return None


def resolve_mesh(uri: str, urdf_path: Path, search: Sequence[Path]) -> Path:
    """The file a URDF mesh ``filename`` names; raises ``FileNotFoundError`` saying where it looked."""
    if uri.startswith("package://"):
        rest = uri.removeprefix("package://")
        package, _, sub = rest.partition("/")
        pkg_dir = find_package(package, search, urdf_path)
        if pkg_dir is None:
            where = ", ".join(str(s) for s in search) or "nothing (no --package-path, ROS_PACKAGE_PATH unset)"
            raise FileNotFoundError(f"package {package!r} of {uri!r} not found in the package path ({where}) nor above the URDF")
        p = pkg_dir / sub
    else:
        p = Path(uri.removeprefix("file://"))
        if not p.is_absolute():
            p = urdf_path.parent / p
    if not p.is_file():
        raise FileNotFoundError(f"{uri!r}: file {p} not found")
    return p


# ---------------------------------------------------------------- strict checks
def _attr_floats(path: Path, el: ET.Element, attr: str, n: int, where: str, default: str | None = None, bound: float | None = None,
                 unit: str = "") -> Array:
    """The attribute ``attr`` of ``el`` (or ``default``) as exactly ``n`` finite floats, each
    at most ``bound`` (in ``unit``) in magnitude when given; a ``UrdfError`` naming the file,
    the element and the attribute otherwise."""
    raw = el.get(attr, default)
    if raw is None:
        raise UrdfError(f"{path}: {where}: <{el.tag}> is missing the attribute {attr!r}")
    try:
        vals = np.array([float(x) for x in raw.split()], dtype=float)
    except ValueError:
        raise UrdfError(f"{path}: {where}: <{el.tag}> attribute {attr}={raw!r} is not {n} number(s)") from None
    if vals.size != n or not np.all(np.isfinite(vals)):
        raise UrdfError(f"{path}: {where}: <{el.tag}> attribute {attr}={raw!r} must be {n} finite number(s)")
    if bound is not None and np.any(np.abs(vals) > bound):
        raise UrdfError(f"{path}: {where}: <{el.tag}> attribute {attr}={raw!r}: each value must be at most {bound:g}{unit} in magnitude")
    return vals


def _check_origin(path: Path, parent: ET.Element, where: str) -> None:
    o = parent.find("origin")
    if o is not None:
        _attr_floats(path, o, "xyz", 3, where, "0 0 0", MAX_REACH_M, " m")
        _attr_floats(path, o, "rpy", 3, where, "0 0 0", MAX_ANGLE, " rad")


def _check_xml(path: Path, root: ET.Element) -> set[tuple[str, int]]:
    """Everything yourdfpy would accept silently: missing names, bad numbers, unknown links.

    Returns the (link, index) of each ``<capsule>`` (a drake/pybullet extension yourdfpy does
    not know); they are renamed ``<cylinder>`` in ``root`` and turned back into capsules later.
    """
    links: set[str] = set()
    capsules: set[tuple[str, int]] = set()
    for link in root.findall("link"):
        name = link.get("name")
        if not name:
            raise UrdfError(f"{path}: a <link> has no name")
        if name in links:
            raise UrdfError(f"{path}: link {name!r} is defined twice")
        links.add(name)
        for i, col in enumerate(link.findall("collision")):
            where = f"link {name!r} collision {col.get('name') or i}"
            _check_origin(path, col, where)
            geom = col.find("geometry")
            if geom is None or len(geom) == 0:
                raise UrdfError(f"{path}: {where} has no <geometry>")
            g = geom[0]
            if g.tag == "box":
                size = _attr_floats(path, g, "size", 3, where, bound=MAX_SIZE_M, unit=" m")
            elif g.tag in ("cylinder", "capsule"):
                size = np.concatenate([_attr_floats(path, g, "radius", 1, where, bound=MAX_SIZE_M, unit=" m"),
                                       _attr_floats(path, g, "length", 1, where, bound=MAX_SIZE_M, unit=" m")])
                if g.tag == "capsule":
                    capsules.add((name, i))
                    g.tag = "cylinder"
            elif g.tag == "sphere":
                size = _attr_floats(path, g, "radius", 1, where, bound=MAX_SIZE_M, unit=" m")
            elif g.tag == "mesh":
                if not g.get("filename"):
                    raise UrdfError(f"{path}: {where}: <mesh> has no filename")
                raw = g.get("scale", "1 1 1").split()
                size = _attr_floats(path, g, "scale", 1, where, bound=MAX_MESH_SCALE) if len(raw) == 1 else _attr_floats(path, g, "scale", 3, where, "1 1 1", MAX_MESH_SCALE)
            else:
                raise UrdfError(f"{path}: {where}: unsupported geometry <{g.tag}> (supported: box, cylinder, sphere, capsule, mesh)")
            if np.any(size <= 0):
                raise UrdfError(f"{path}: {where}: <{g.tag}> dimensions must be positive, got {size.tolist()}")
    names: set[str] = set()
    for j in root.findall("joint"):
        jname = j.get("name")
        if not jname:
            raise UrdfError(f"{path}: a <joint> has no name")
        if jname in names:
            raise UrdfError(f"{path}: joint {jname!r} is defined twice")
        names.add(jname)
        jtype = j.get("type")
        where = f"joint {jname!r}"
        if jtype not in JOINT_TYPES:
            raise UrdfError(f"{path}: {where} has type {jtype!r}; supported: {', '.join(JOINT_TYPES)} (a {jtype} joint has no single-axis motion this planner can bound)")
        p, c = j.find("parent"), j.find("child")
        if p is None or c is None or not p.get("link") or not c.get("link"):
            raise UrdfError(f"{path}: {where} needs <parent link=...> and <child link=...>")
        for ln in (p.get("link"), c.get("link")):
            if ln not in links:
                raise UrdfError(f"{path}: {where} refers to unknown link {ln!r}")
        _check_origin(path, j, where)
        if (a := j.find("axis")) is not None:
            axis = _attr_floats(path, a, "xyz", 3, where, bound=MAX_AXIS)
            if jtype != "fixed" and np.linalg.norm(axis) < 1e-9:
                raise UrdfError(f"{path}: {where} has a zero axis")
        lim = j.find("limit")
        if jtype in ("revolute", "prismatic"):
            if lim is None:
                raise UrdfError(f"{path}: {jtype} {where} has no <limit>")
            top, unit = (MAX_REACH_M, " m") if jtype == "prismatic" else (MAX_JOINT_VALUE, " rad")
            lo = float(_attr_floats(path, lim, "lower", 1, where, "0", top, unit)[0])
            hi = float(_attr_floats(path, lim, "upper", 1, where, "0", top, unit)[0])
            if not lo < hi:
                raise UrdfError(f"{path}: {where} has lower limit {lo} >= upper limit {hi}")
        if lim is not None and jtype != "fixed" and lim.get("velocity") is not None:
            v = float(_attr_floats(path, lim, "velocity", 1, where, bound=MAX_JOINT_SPEED, unit=" rad/s (m/s)")[0])
            if not v > 0:
                raise UrdfError(f"{path}: {where} has a non-positive velocity limit {v}")
        if (m := j.find("mimic")) is not None:
            if not m.get("joint"):
                raise UrdfError(f"{path}: {where}: <mimic> names no joint")
            _attr_floats(path, m, "multiplier", 1, where, "1", MAX_MIMIC_MULTIPLIER)
            _attr_floats(path, m, "offset", 1, where, "0", MAX_REACH_M)
    return capsules


def parse_urdf(path: str | Path, package_path: Sequence[str | Path] = ()) -> UrdfModel:
    """Read a URDF: strict checks, then yourdfpy's model, then mesh files resolved and loaded."""
    import yourdfpy

    path = Path(path)
    try:
        root = ET.parse(path).getroot()
    except FileNotFoundError:
        raise UrdfError(f"{path}: URDF file not found") from None
    except ET.ParseError as exc:
        raise UrdfError(f"{path}: not well-formed XML: {exc}") from None
    except OSError as exc:
        raise UrdfError(f"{path}: cannot read: {exc}") from None
    if root.tag != "robot":
        raise UrdfError(f"{path}: root element is <{root.tag}>, expected <robot>")
    capsules = _check_xml(path, root)
    try:
        urdf = yourdfpy.URDF.load(
            io.BytesIO(ET.tostring(root)), build_scene_graph=False, build_collision_scene_graph=False, load_meshes=False, load_collision_meshes=False
        )
    except Exception as exc:  # noqa: BLE001 - yourdfpy raises bare KeyError/ValueError/AttributeError
        raise UrdfError(f"{path}: yourdfpy cannot read it: {type(exc).__name__}: {exc}") from None

    search = package_search_path(package_path)
    model = UrdfModel(name=urdf.robot.name or path.stem, path=path)
    for link in urdf.robot.links:
        model.links[link.name] = [
            _shape(path, link.name, c, i, search, (link.name, i) in capsules) for i, c in enumerate(link.collisions)
        ]
    for j in urdf.robot.joints:
        axis = np.array([1.0, 0.0, 0.0]) if j.axis is None else np.asarray(j.axis, dtype=float)
        if j.type != "fixed":
            axis = axis / np.linalg.norm(axis)
        origin = np.eye(4) if j.origin is None else np.asarray(j.origin, dtype=float)
        uj = UrdfJoint(j.name, j.type, j.parent, j.child, origin, axis)
        if j.type in ("revolute", "prismatic"):
            uj.lower, uj.upper = float(j.limit.lower or 0.0), float(j.limit.upper or 0.0)
        elif j.type == "continuous":
            uj.lower, uj.upper = -np.pi, np.pi
        if j.limit is not None and j.limit.velocity is not None and j.type != "fixed":
            uj.velocity = float(j.limit.velocity)
        if j.mimic is not None:
            mult = 1.0 if j.mimic.multiplier is None else float(j.mimic.multiplier)
            off = 0.0 if j.mimic.offset is None else float(j.mimic.offset)
            uj.mimic = (j.mimic.joint, mult, off)
        model.joints.append(uj)
    _check_tree(model)
    return model


def _check_tree(model: UrdfModel) -> None:
    path = model.path
    if not model.links:
        raise UrdfError(f"{path}: no links")
    children = [j.child for j in model.joints]
    for c in set(children):
        if children.count(c) > 1:
            raise UrdfError(f"{path}: link {c!r} has more than one parent joint (not a tree)")
    names = {j.name: j for j in model.joints}
    for j in model.joints:
        if j.mimic is None:
            continue
        if j.type == "fixed":
            raise UrdfError(f"{path}: fixed joint {j.name!r} has a <mimic>")
        seen = {j.name}
        m = j
        while m.mimic is not None:
            master = names.get(m.mimic[0])
            if master is None:
                raise UrdfError(f"{path}: joint {m.name!r} mimics unknown joint {m.mimic[0]!r}")
            if master.type == "fixed":
                raise UrdfError(f"{path}: joint {m.name!r} mimics fixed joint {master.name!r}")
            if master.name in seen:
                raise UrdfError(f"{path}: joint {j.name!r}: <mimic> joints form a cycle through {master.name!r}")
            seen.add(master.name)
            m = master
        if (m.type == "prismatic") != (j.type == "prismatic"):
            raise UrdfError(f"{path}: joint {j.name!r} ({j.type}) mimics {m.name!r} ({m.type}); mixed units are not supported")


def _shape(path: Path, link: str, col, index: int, search: Sequence[Path], capsule: bool) -> Shape:
    name = col.name or f"{link}_{index}"
    origin = np.eye(4) if col.origin is None else np.asarray(col.origin, dtype=float)
    g = col.geometry
    if g.box is not None:
        return Shape("box", tuple(float(x) for x in g.box.size), origin, name)
    if g.cylinder is not None:
        return Shape("capsule" if capsule else "cylinder", (float(g.cylinder.radius), float(g.cylinder.length)), origin, name)
    if g.sphere is not None:
        return Shape("sphere", (float(g.sphere.radius),), origin, name)
    if g.mesh is not None:
        try:
            mesh_path = resolve_mesh(g.mesh.filename, path, search)
        except FileNotFoundError as exc:
            raise UrdfError(f"{path}: link {link!r} collision {name!r}: {exc}") from None
        s = g.mesh.scale
        scale = (1.0, 1.0, 1.0) if s is None else tuple(float(x) for x in np.broadcast_to(np.asarray(s, dtype=float), (3,)))
        try:
            mesh = load_mesh(mesh_path, scale)  # type: ignore[arg-type]
        except ValueError as exc:
            raise UrdfError(f"{path}: link {link!r} collision {name!r}: {exc}") from None
        reach = float(np.max(np.abs(mesh[0]))) if len(mesh[0]) else 0.0
        if not reach <= MAX_REACH_M:
            raise UrdfError(f"{path}: link {link!r} collision {name!r}: mesh {mesh_path.name} reaches {reach:g} m from its origin "
                            f"(scale included); at most {MAX_REACH_M:g} m (is it in millimetres without scale=\"0.001 0.001 0.001\"?)")
        return Shape("mesh", scale, origin, name, mesh_path, mesh)
    raise UrdfError(f"{path}: link {link!r} collision {name!r}: no geometry yourdfpy understands (capsule?)")
