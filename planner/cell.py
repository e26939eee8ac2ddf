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
import tomllib
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from planner.transforms import Array, make_transform, parse_rotation

FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
Vec3 = Annotated[list[FiniteFloat], Field(min_length=3, max_length=3)]
Pixel = Annotated[list[FiniteFloat], Field(min_length=2, max_length=2)]

BUNDLED_CELLS = ("paper-experiment", "paper-simulation")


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
    lower_deg: list[FiniteFloat] | None = Field(None, description="tighter lower joint limits [deg]")
    upper_deg: list[FiniteFloat] | None = Field(None, description="tighter upper joint limits [deg]")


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
    q_deg: list[FiniteFloat] = Field(description="start configuration [deg]")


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


A465_ACCEL_LIMITS = (12.566, 12.566, 12.566, 24.958, 24.958, 24.958)  # rad/s², the arm's manual


class QuinticPidGains(_Strict):
    """The inner loop's PID on each joint (a = r̈ + Kp·e + Ki·∫e + Kd·ė, reference feed-forward)."""

    kp: float = Field(2500.0, gt=0.0, le=1e8, allow_inf_nan=False, description="proportional gain [1/s²] (ω², ω = 50 rad/s)")
    ki: float = Field(12500.0, ge=0.0, le=1e10, allow_inf_nan=False, description="integral gain [1/s³] (ω³/10)")
    kd: float = Field(100.0, ge=0.0, le=1e5, allow_inf_nan=False, description="derivative gain [1/s] (2ω)")


class ExecutionSpec(_Strict):
    """How the cell executes a command: the timing and the inner loop the certificate covers.

    Time line of one step, in the cell controller's clock ``t`` (the step's ``t``): the
    joints were read at t − ``q_latency_s``, the image was captured at
    t − ``feature_latency_s``; the answer's command takes effect at t + ``command_latency_s``
    and is in force for ``dt`` (the MPC period). Until then the previous command is in
    force. ``inner_loop = "quintic-pid"``: over each period the joint reference is the
    quintic from the arm's state when the command takes effect to q_ref, arriving with
    velocity q̇ and zero acceleration, tracked at ``rate_hz`` by PID (``gains``), with
    accelerations limited to ``accel_limit_rad_s2``; ``"ideal"``: the joints move with q̇
    exactly. A stop is a braking ramp (min-jerk velocity profile, peak deceleration
    ``accel_limit_rad_s2``).

    ``tracking_tolerance_rad`` is the promise the inner loop makes (per joint): the
    executed q stays within it of the nominal motion (the reference's straight part from
    the extrapolated q to q_ref, plus the quintic's bounded blend from the previous
    velocity, and the brake ramp). ``q_noise_rad`` bounds the encoder error of the
    measured q. ``velocity_margin`` is the share of each velocity limit kept free for the
    PID's velocity error. Defaults are the paper's cell: 30 fps camera with one frame of
    tracker delay, 10 Hz outer loop, quintic interpolation and a 1 kHz PID.
    """

    q_latency_s: float = Field(0.002, ge=0.0, le=0.5, allow_inf_nan=False, description="age of the measured q at t [s]")
    feature_latency_s: float = Field(1.0 / 30.0, ge=0.0, le=1.0, allow_inf_nan=False, description="age of the image features at t [s] (one frame at 30 fps)")
    command_latency_s: float = Field(0.005, ge=0.0, le=0.5, allow_inf_nan=False, description="from t until the answer's command takes effect [s]")
    frame_rate_hz: float = Field(30.0, gt=0.0, le=10000.0, allow_inf_nan=False, description="camera frame rate [Hz] (simulation)")
    inner_loop: Literal["ideal", "quintic-pid"] = "quintic-pid"
    rate_hz: float = Field(1000.0, ge=10.0, le=100000.0, allow_inf_nan=False, description="inner loop rate [Hz]")
    gains: QuinticPidGains = QuinticPidGains()
    accel_limit_rad_s2: list[Annotated[float, Field(gt=0.0, le=1e4, allow_inf_nan=False)]] | None = Field(
        None, description="joint acceleration limits [rad/s²], one per joint (default: the A465's)"
    )
    tracking_tolerance_rad: list[Annotated[float, Field(ge=0.0, le=0.5, allow_inf_nan=False)]] | float = Field(
        0.0005, description="largest deviation of the executed q from the nominal motion, per joint or one for all [rad]"
    )
    q_noise_rad: float = Field(1e-4, ge=0.0, le=0.05, allow_inf_nan=False, description="bound on the encoder error of the measured q [rad]")
    velocity_margin: float = Field(0.1, ge=0.0, lt=0.5, allow_inf_nan=False, description="share of each velocity limit kept for the PID's velocity error")

    @classmethod
    def ideal(cls) -> ExecutionSpec:
        """No latency, exact execution: the plant that moves q += dt·q̇."""
        return cls(q_latency_s=0.0, feature_latency_s=0.0, command_latency_s=0.0, inner_loop="ideal", tracking_tolerance_rad=0.0, q_noise_rad=0.0, velocity_margin=0.0)

    def accel(self, dof: int) -> Array:
        if self.accel_limit_rad_s2 is not None:
            return np.asarray(self.accel_limit_rad_s2, dtype=float)
        a = np.full(dof, A465_ACCEL_LIMITS[-1])
        a[: min(dof, 6)] = A465_ACCEL_LIMITS[: min(dof, 6)]
        return a

    def tolerance(self, dof: int) -> Array:
        t = self.tracking_tolerance_rad
        return np.full(dof, float(t)) if isinstance(t, (int, float)) else np.asarray(t, dtype=float)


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
    execution: ExecutionSpec = ExecutionSpec()
    source: str | None = Field(None, exclude=True, description="where the cell was read from")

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
        """The robot's URDF: relative to the cell file if it is there, else a bundled robot."""
        p = Path(self.robot.urdf)
        if p.is_absolute():
            return p
        if self.source and (Path(self.source).parent / p).is_file():
            return Path(self.source).parent / p
        bundled = Path(str(resources.files("planner.robots").joinpath(self.robot.urdf)))
        return bundled

    def content_hash(self) -> str:
        """SHA-256 of what determines collision geometry and limits: robot file, limits, obstacles, margin."""
        return self._hash({
            "robot": self.robot.model_dump(mode="json"),
            "obstacles": [o.model_dump(mode="json") for o in self.obstacles],
            "collision": self.collision.model_dump(mode="json"),
        })

    def robot_hash(self) -> str:
        """SHA-256 of the robot alone: its URDF file and the cell's robot settings (limits, velocity scale)."""
        return self._hash(self.robot.model_dump(mode="json"))

    def _hash(self, payload: object) -> str:
        h = hashlib.sha256(json.dumps(payload, sort_keys=True).encode())
        try:
            h.update(self.urdf_path().read_bytes())
        except OSError:
            pass
        return h.hexdigest()

    @property
    def q0(self) -> Array:
        return np.radians(np.asarray(self.start.q_deg, dtype=float))


def _format_validation(err: ValidationError) -> str:
    lines = []
    for e in err.errors():
        loc = ".".join(str(x) for x in e["loc"]) or "(top level)"
        msg = e["msg"].removeprefix("Value error, ")
        if e["type"] == "extra_forbidden":
            msg = "unknown field (misspelt?)"
        lines.append(f"  {loc}: {msg}")
    return "\n".join(lines)


def parse_cell(data: dict[str, Any], source: str = "<inline cell>") -> Cell:
    """Validate a cell given as a mapping; errors name ``source``, the field and the problem."""
    if not isinstance(data, dict):
        raise CellError(f"{source}: a cell must be a table/object, got {type(data).__name__}")
    try:
        cell = Cell.model_validate({**data, "source": source})
    except ValidationError as err:
        raise CellError(f"{source}: invalid cell\n{_format_validation(err)}") from None
    except ValueError as err:  # e.g. rotation strings, raised outside pydantic's wrapping
        raise CellError(f"{source}: invalid cell: {err}") from None
    _check_robot(cell, source)
    return cell


def _check_robot(cell: Cell, source: str) -> None:
    from planner.robot import Robot
    from planner.urdf import UrdfError

    path = cell.urdf_path()
    if not path.is_file():
        raise CellError(f"{source}: robot.urdf: file {cell.robot.urdf!r} not found (looked at {path})")
    try:
        robot = Robot.from_urdf(path, cell.robot.base_link, cell.robot.tip_link)
    except UrdfError as err:
        raise CellError(f"{source}: robot.urdf: {err}") from None
    for field_name, vals in (("start.q_deg", cell.start.q_deg), ("robot.lower_deg", cell.robot.lower_deg), ("robot.upper_deg", cell.robot.upper_deg)):
        if vals is not None and len(vals) != robot.dof:
            raise CellError(f"{source}: {field_name}: the robot has {robot.dof} joints, got {len(vals)} values")
    ex = cell.execution
    for field_name, vals in (("execution.accel_limit_rad_s2", ex.accel_limit_rad_s2), ("execution.tracking_tolerance_rad", ex.tracking_tolerance_rad)):
        if isinstance(vals, list) and len(vals) != robot.dof:
            raise CellError(f"{source}: {field_name}: the robot has {robot.dof} joints, got {len(vals)} values")
    if ex.inner_loop == "quintic-pid" and cell.mpc.dt * ex.rate_hz < 2.0 - 1e-9:
        raise CellError(f"{source}: execution.rate_hz: the inner loop must run at least twice per MPC period (dt = {cell.mpc.dt} s), got {ex.rate_hz} Hz")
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
    if cell.robot.lower_deg is not None:
        lo = np.maximum(lo, np.radians(cell.robot.lower_deg))
    if cell.robot.upper_deg is not None:
        hi = np.minimum(hi, np.radians(cell.robot.upper_deg))
    return lo, hi


def load_cell(name_or_path: str | Path) -> Cell:
    """A bundled cell by name (``paper-experiment``, ``paper-simulation``) or a TOML file by path."""
    s = str(name_or_path)
    if s in BUNDLED_CELLS:
        path = Path(str(resources.files("planner.cells").joinpath(f"{s.replace('-', '_')}.toml")))
    else:
        path = Path(s)
        if not path.is_file():
            known = ", ".join(BUNDLED_CELLS)
            raise CellError(f"{s}: no such cell file, and not a bundled cell name ({known})")
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as err:
        raise CellError(f"{path}: not valid TOML: {err}") from None
    except (OSError, UnicodeDecodeError) as err:
        raise CellError(f"{path}: cannot read: {err}") from None
    return parse_cell(data, str(path))
