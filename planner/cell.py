"""The cell: one robot cell as plain, validated data.

A cell names the robot (URDF), the camera and its mounting, the obstacles, the target
(model, estimated pose, actual pose for simulation), the desired image or desired camera
pose, the start configuration, limits, MPC parameters and the safety margin. It lives in
the bottom layer because every layer reads it; the camera *model* that uses its
intrinsics is in ``controller``.

Cells are TOML files. Bundled ones are found by name (``load_cell("paper-experiment")``),
any other by path. The same schema validates a ``POST /v1/sessions`` body.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import tomllib
from collections.abc import Mapping, Sequence
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, PrivateAttr, ValidationError, field_validator, model_validator

from planner.transforms import Array, make_transform, parse_rotation

FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
Vec3 = Annotated[list[FiniteFloat], Field(min_length=3, max_length=3)]
Pixel = Annotated[list[FiniteFloat], Field(min_length=2, max_length=2)]

BUNDLED_CELLS = ("paper-experiment", "paper-simulation", "ur5-shelf")


class CellError(ValueError):
    """A cell that cannot be used: names the file (or source), the field and the problem."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Pose(_Strict):
    """A frame: its origin ``xyz`` [m] and orientation ``rot`` ("Rz(90) Ry(-12.5)", degrees, left to right)."""

    xyz: Vec3 = [0.0, 0.0, 0.0]
    rot: str = ""

    @field_validator("rot")
    @classmethod
    def _rot_parses(cls, v: str) -> str:
        parse_rotation(v)
        return v

    def matrix(self) -> Array:
        return make_transform(parse_rotation(self.rot), self.xyz)


class RobotSpec(_Strict):
    urdf: str = Field(description="URDF file: a bundled robot's file name, or a path relative to the cell file")
    base_link: str | None = None
    tip_link: str | None = None
    velocity_scale: float = Field(1.0, gt=0.0, le=1.0, description="fraction of the URDF velocity limits to use")
    lower_deg: list[FiniteFloat] | None = Field(None, description="tighter lower joint limits [deg; mm for prismatic joints]")
    upper_deg: list[FiniteFloat] | None = Field(None, description="tighter upper joint limits [deg; mm for prismatic joints]")
    held: dict[str, FiniteFloat] = Field(
        default_factory=dict,
        description="joints off the base->tip chain held at these values [rad, m]; unlisted ones at 0 clipped into their limits",
    )
    package_path: list[str] = Field(
        default_factory=list, description="directories searched for package:// meshes, relative to the cell file (before ROS_PACKAGE_PATH)"
    )


class CameraSpec(_Strict):
    f: float = Field(gt=0.0, description="focal length [m]")
    ku: float = Field(gt=0.0, description="pixels per metre along u")
    kv: float = Field(gt=0.0, description="pixels per metre along v")
    u0: FiniteFloat
    v0: FiniteFloat
    width: int = Field(gt=0)
    height: int = Field(gt=0)
    skew_deg: float = Field(90.0, gt=0.0, lt=180.0, description="skew angle beta between the pixel axes")
    umin: FiniteFloat | None = None
    umax: FiniteFloat | None = None
    vmin: FiniteFloat | None = None
    vmax: FiniteFloat | None = None
    mount: Pose = Field(description="cTe: the flange (end-effector) frame in camera coordinates")

    @model_validator(mode="after")
    def _bounds(self) -> CameraSpec:
        umin, umax, vmin, vmax = self.bounds
        if not (umin < umax and vmin < vmax):
            raise ValueError(f"image bounds must satisfy umin < umax and vmin < vmax, got {self.bounds}")
        return self

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        return (
            0.0 if self.umin is None else self.umin,
            self.width - 1.0 if self.umax is None else self.umax,
            0.0 if self.vmin is None else self.vmin,
            self.height - 1.0 if self.vmax is None else self.vmax,
        )


class Obstacle(_Strict):
    name: str
    shape: Literal["box", "cylinder", "sphere", "capsule"]
    size: list[float] = Field(description="box [lx, ly, lz]; cylinder/capsule [radius, length]; sphere [radius] (m)")
    pose: Pose = Pose()

    @model_validator(mode="after")
    def _size(self) -> Obstacle:
        need = {"box": 3, "cylinder": 2, "capsule": 2, "sphere": 1}[self.shape]
        if len(self.size) != need:
            raise ValueError(f"obstacle {self.name!r}: a {self.shape} takes {need} size value(s), got {len(self.size)}")
        if not all(math.isfinite(s) and s > 0 for s in self.size):
            raise ValueError(f"obstacle {self.name!r}: sizes must be positive, got {self.size}")
        return self


class TargetSpec(_Strict):
    points: list[Vec3] = Field(min_length=4, max_length=64, description="feature points in the object frame [m]")
    estimate: Pose = Field(description="bTo as the controller believes it")
    actual: Pose | None = Field(None, description="bTo as it really is (simulation truth); defaults to the estimate")

    @field_validator("points")
    @classmethod
    def _not_degenerate(cls, pts: list[list[float]]) -> list[list[float]]:
        P = np.asarray(pts)
        if np.linalg.matrix_rank(P - P.mean(axis=0), tol=1e-6) < 2:
            raise ValueError("target points are collinear or coincide; at least 3 non-collinear points are needed")
        return pts


class DesiredSpec(_Strict):
    camera_pose: Pose | None = Field(None, description="oTc: desired camera frame in the object frame")
    features: list[Pixel] | None = Field(None, description="desired pixels, one [u, v] per target point")

    @model_validator(mode="after")
    def _one_of(self) -> DesiredSpec:
        if (self.camera_pose is None) == (self.features is None):
            raise ValueError("give exactly one of desired.camera_pose or desired.features")
        return self


class StartSpec(_Strict):
    q_deg: list[FiniteFloat] = Field(description="start configuration [deg; mm for prismatic joints]")


class MpcSpec(_Strict):
    Np: int = Field(10, ge=2, le=50, description="prediction horizon")
    Nc: int = Field(1, ge=1, le=10, description="control horizon")
    dt: float = Field(0.1, gt=0.0, le=1.0, description="MPC time step [s]")
    Q: float = Field(1.0, gt=0.0, description="image error weight (times identity)")
    W: float = Field(10000.0, gt=0.0, description="joint velocity weight (times identity)")
    fov_margin_px: float = Field(10.0, ge=0.0, description="keep features this far inside the image bounds")
    converged_px: float = Field(2.0, gt=0.0, description="mean pixel error that counts as converged")

    @model_validator(mode="after")
    def _horizons(self) -> MpcSpec:
        if self.Nc > self.Np:
            raise ValueError(f"control horizon Nc={self.Nc} must not exceed prediction horizon Np={self.Np}")
        return self


class CollisionSpec(_Strict):
    margin: float = Field(0.01, ge=0.0, le=0.2, description="safety margin delta [m]")
    self_collision: bool = False
    ignore_pairs: list[Annotated[list[str], Field(min_length=2, max_length=2)]] = Field(
        default_factory=list, description="link pairs never checked against each other (self-collision)"
    )


class Cell(_Strict):
    name: str = Field(min_length=1, max_length=100)
    description: str = ""
    robot: RobotSpec
    camera: CameraSpec
    actual_camera: CameraSpec | None = Field(None, description="the real camera (simulation truth); defaults to camera")
    obstacles: list[Obstacle] = Field(default_factory=list, max_length=1000)
    target: TargetSpec
    desired: DesiredSpec
    start: StartSpec
    mpc: MpcSpec = MpcSpec()
    collision: CollisionSpec = CollisionSpec()
    source: str | None = Field(None, exclude=True, description="where the cell was read from")
    _joint_scale: Any = PrivateAttr(None)  # per joint: file units (deg, mm) -> rad, m; set once the robot is read
    _mesh_files: Any = PrivateAttr(())  # the robot's collision mesh files, hashed with its URDF
    _robot_file: Any = PrivateAttr(None)  # (URDF path, package path) of a robot served by name (parse_cell robots=)

    @model_validator(mode="after")
    def _features_match(self) -> Cell:
        if self.desired.features is not None and len(self.desired.features) != len(self.target.points):
            raise ValueError(
                f"desired.features has {len(self.desired.features)} points but target.points has {len(self.target.points)}"
            )
        names = [o.name for o in self.obstacles]
        if len(set(names)) != len(names):
            raise ValueError("obstacle names must be unique")
        return self

    def urdf_path(self) -> Path:
        """The robot's URDF: a robot served by name, else relative to the cell file if it is there, else a bundled robot."""
        if self._robot_file is not None:
            return self._robot_file[0]
        p = Path(self.robot.urdf)
        if p.is_absolute():
            return p
        if self.source and (Path(self.source).parent / p).is_file():
            return Path(self.source).parent / p
        bundled = Path(str(resources.files("planner.robots").joinpath(self.robot.urdf)))
        return bundled

    def package_path(self) -> list[Path]:
        """``robot.package_path`` resolved against the cell file's directory."""
        base = Path(self.source).parent if self.source and Path(self.source).is_file() else Path.cwd()
        own = [p if (p := Path(d)).is_absolute() else base / p for d in self.robot.package_path]
        return own + (list(self._robot_file[1]) if self._robot_file is not None else [])

    def held_values(self) -> dict[str, float]:
        return dict(self.robot.held)

    @property
    def joint_scale(self) -> Array:
        """Per joint, the factor from the file's units to the robot's: π/180 (deg -> rad) or 1e-3 (mm -> m)."""
        if self._joint_scale is None:
            return np.full(len(self.start.q_deg), math.pi / 180.0)
        return self._joint_scale

    def content_hash(self) -> str:
        """SHA-256 of what determines collision geometry and limits: robot file and its meshes, limits, held joints, obstacles, margin."""
        return self._hash({
            "robot": self._robot_dump(),
            "obstacles": [o.model_dump(mode="json") for o in self.obstacles],
            "collision": self.collision.model_dump(mode="json"),
        })

    def robot_hash(self) -> str:
        """SHA-256 of the robot alone: its URDF file and the cell's robot settings (limits, velocity scale)."""
        return self._hash(self._robot_dump())

    def _robot_dump(self) -> dict[str, Any]:
        """robot settings for hashing; the fields added for other arms only when set, so the
        hashes of cells that do not use them (and their roadmaps) stay what they were."""
        d = self.robot.model_dump(mode="json")
        for k in ("held", "package_path"):
            if not d[k]:
                del d[k]
        return d

    def _hash(self, payload: object) -> str:
        h = hashlib.sha256(json.dumps(payload, sort_keys=True).encode())
        for path in (self.urdf_path(), *self._mesh_files):
            try:
                h.update(Path(path).read_bytes())
            except OSError:
                pass
        return h.hexdigest()

    @property
    def q0(self) -> Array:
        return np.asarray(self.start.q_deg, dtype=float) * self.joint_scale


def _format_validation(err: ValidationError) -> str:
    lines = []
    for e in err.errors():
        loc = ".".join(str(x) for x in e["loc"]) or "(top level)"
        msg = e["msg"].removeprefix("Value error, ")
        if e["type"] == "extra_forbidden":
            msg = "unknown field (misspelt?)"
        lines.append(f"  {loc}: {msg}")
    return "\n".join(lines)


def parse_cell(
    data: dict[str, Any], source: str = "<inline cell>", robots: Mapping[str, tuple[Path, Sequence[Path]]] | None = None
) -> Cell:
    """Validate a cell given as a mapping; errors name ``source``, the field and the problem.

    ``robots`` maps robot file names to (URDF path, package path) of robots served beside
    the bundled ones: a cell whose ``robot.urdf`` is such a name uses that file."""
    if not isinstance(data, dict):
        raise CellError(f"{source}: a cell must be a table/object, got {type(data).__name__}")
    try:
        cell = Cell.model_validate({**data, "source": source})
    except ValidationError as err:
        raise CellError(f"{source}: invalid cell\n{_format_validation(err)}") from None
    except ValueError as err:  # e.g. rotation strings, raised outside pydantic's wrapping
        raise CellError(f"{source}: invalid cell: {err}") from None
    if robots and cell.robot.urdf in robots:
        urdf, pkg = robots[cell.robot.urdf]
        cell._robot_file = (Path(urdf), tuple(Path(p) for p in pkg))
    _check_robot(cell, source)
    return cell


def _check_robot(cell: Cell, source: str) -> None:
    from planner.robot import Robot
    from planner.urdf import UrdfError

    path = cell.urdf_path()
    if not path.is_file():
        raise CellError(f"{source}: robot.urdf: file {cell.robot.urdf!r} not found (looked at {path})")
    try:
        robot = Robot.from_urdf(path, cell.robot.base_link, cell.robot.tip_link, cell.held_values(), cell.package_path())
    except UrdfError as err:
        raise CellError(f"{source}: robot.urdf: {err}") from None
    cell._joint_scale = np.where(robot.joint_prismatic, 1e-3, math.pi / 180.0)
    cell._mesh_files = tuple(sorted({str(bs.shape.mesh_path) for bs in robot.shapes if bs.shape.mesh_path is not None}))
    for field_name, vals in (("start.q_deg", cell.start.q_deg), ("robot.lower_deg", cell.robot.lower_deg), ("robot.upper_deg", cell.robot.upper_deg)):
        if vals is not None and len(vals) != robot.dof:
            raise CellError(f"{source}: {field_name}: the robot has {robot.dof} joints, got {len(vals)} values")
    lo, hi = joint_limits(cell, robot)
    if not np.all(lo < hi):
        raise CellError(f"{source}: robot.lower_deg/upper_deg: every lower limit must be below its upper limit")
    q0 = cell.q0
    if np.any(q0 < lo - 1e-9) or np.any(q0 > hi + 1e-9):
        bad = [i + 1 for i in range(robot.dof) if not lo[i] - 1e-9 <= q0[i] <= hi[i] + 1e-9]
        raise CellError(f"{source}: start.q_deg: joint(s) {bad} outside the joint limits")


def joint_limits(cell: Cell, robot: Any) -> tuple[Array, Array]:
    """The cell's joint limits: the URDF's, tightened by robot.lower_deg / upper_deg."""
    lo, hi = robot.lower.copy(), robot.upper.copy()
    scale = np.where(robot.joint_prismatic, 1e-3, math.pi / 180.0)
    if cell.robot.lower_deg is not None:
        lo = np.maximum(lo, np.asarray(cell.robot.lower_deg) * scale)
    if cell.robot.upper_deg is not None:
        hi = np.minimum(hi, np.asarray(cell.robot.upper_deg) * scale)
    return lo, hi


CELLS_ENV = "SERVOPLAN_CELLS"


def cell_files(directory: Path) -> list[Path]:
    """The cell files of an operator's cell directory: ``*.toml`` in it and one level down."""
    return sorted({*directory.glob("*.toml"), *directory.glob("*/*.toml")})


def find_cell_file(name: str, directory: Path) -> Path | None:
    """The file in ``directory`` (see :func:`cell_files`) whose cell is called ``name``."""
    for path in cell_files(directory):
        try:
            if tomllib.loads(path.read_text(encoding="utf-8")).get("name") == name:
                return path
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
            continue
    return None


def load_cell(name_or_path: str | Path, cells_dir: str | Path | None = None) -> Cell:
    """A bundled cell by name (``paper-experiment``, ``paper-simulation``, ``ur5-shelf``), a TOML
    file by path, or a cell by name from ``cells_dir`` (default ``$SERVOPLAN_CELLS``), the
    directory ``servoplan serve --cells`` serves."""
    s = str(name_or_path)
    if s in BUNDLED_CELLS:
        path = Path(str(resources.files("planner.cells").joinpath(f"{s.replace('-', '_')}.toml")))
    else:
        path = Path(s)
        if not path.is_file():
            directory = cells_dir if cells_dir is not None else os.environ.get(CELLS_ENV) or None
            found = find_cell_file(s, Path(directory)) if directory is not None and Path(directory).is_dir() else None
            if found is None:
                known = ", ".join(BUNDLED_CELLS)
                where = f", nor a cell in {directory}" if directory is not None else f" (set {CELLS_ENV} to name cells of a directory)"
                raise CellError(f"{s}: no such cell file, and not a bundled cell name ({known}){where}")
            path = found
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as err:
        raise CellError(f"{path}: not valid TOML: {err}") from None
    except (OSError, UnicodeDecodeError) as err:
        raise CellError(f"{path}: cannot read: {err}") from None
    return parse_cell(data, str(path))
