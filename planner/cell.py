"""The cell: one robot cell as plain, validated data.

A cell names the robot (URDF), the camera and its mounting, the obstacles, the target
(model, estimated pose, actual pose for simulation), the desired image or desired camera
pose, the start configuration, limits, MPC parameters and the safety margin. It lives in
the bottom layer because every layer reads it; the camera *model* that uses its
intrinsics is in ``controller``.

Cells are TOML files. Bundled ones are found by name (``load_cell("paper-experiment")``),
any other by path. The same schema validates a ``POST /v1/sessions`` body.

Every value is checked here, whichever way the cell arrives (TOML file, CLI, inline JSON
over REST), and a refusal names the source, the field and the problem:

- Types are strict: a number must be a number (``Np = "10"`` is refused; an integer is
  accepted where a float is expected), a string a string. Every float is finite.
- Positions (``xyz`` of every pose) lie within ``MAX_REACH_M`` = 20 m of the frame's origin
  (|xyz| <= 20 m); rotation angles within ``MAX_ANGLE_DEG`` = ±3600 deg.
- Obstacle sizes (box sides, radii, lengths) lie in [``MIN_SIZE_M``, ``MAX_SIZE_M``] =
  [1 mm, 10 m]: beyond that FCL crashes or spins (issue 10); a 100 m sphere is a units typo.
- Camera: f in [0.1 mm, 1 m], ku, kv in [1e3, 1e8] px/m, width, height in [1, 20000] px,
  skew in [45, 135] deg, principal point and image bounds within ±1e5 px.
- MPC (``MpcSpec``, the one set of bounds also used for per-session overrides): Np in
  [2, 30], Nc in [1, 5] and <= Np, dt in [0.01, 1] s, Q in [1e-6, 1e9], W in [1e-6, 1e12],
  fov_margin_px in [0, 200], converged_px in (0, 100], solver sqp, max_iter in [1, 50]:
  one step stays cheap (SLSQP, the baseline, is for in-process benchmarks only:
  ``controller.mpc.MpcSettings(solver="slsqp")`` measured 0.5-2.5 s per servo step).
- Joint angles (start, tighter limits) within ±3600 deg and within the URDF limits; at
  most ``MAX_DOF`` = 32 joints, 1000 obstacles, 64 target points.
- ``robot.urdf`` of a cell read from a file is resolved against that file's directory (or
  is absolute), else it must name a bundled robot (``bundled_robots()``); an inline cell
  can only name a bundled robot, and no other file is ever opened for it.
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
from pydantic import Discriminator, Field, PrivateAttr, Tag, ValidationError, field_validator, model_validator

from planner.extents import MAX_REACH_M, MAX_SIZE_M, MIN_SIZE_M
from planner.strict import Finite, Pixel, PixelCoord, StrictModel
from planner.transforms import MAX_ANGLE_DEG, Array, make_transform, parse_rotation

MAX_DOF = 32

Metres = Annotated[float, Field(ge=-MAX_REACH_M, le=MAX_REACH_M)]
Vec3 = Annotated[list[Metres], Field(min_length=3, max_length=3)]
Degrees = Annotated[float, Field(ge=-MAX_ANGLE_DEG, le=MAX_ANGLE_DEG)]
Joints = Annotated[list[Degrees], Field(min_length=1, max_length=MAX_DOF)]
Size = Annotated[float, Field(ge=MIN_SIZE_M, le=MAX_SIZE_M)]
Name = Annotated[str, Field(min_length=1, max_length=200)]

# The MPC bounds, one set for the cell's [mpc] and for per-session overrides (service.schemas).
MpcNp = Annotated[int, Field(ge=2, le=30)]
MpcNc = Annotated[int, Field(ge=1, le=5)]
MpcDt = Annotated[float, Field(ge=0.01, le=1.0)]
MpcQ = Annotated[float, Field(ge=1e-6, le=1e9)]
MpcW = Annotated[float, Field(ge=1e-6, le=1e12)]
MpcFovMargin = Annotated[float, Field(ge=0.0, le=200.0)]
MpcSolver = Literal["sqp"]  # scipy's SLSQP (the baseline, in process only) costs 0.5-2.5 s per servo step
MpcMaxIter = Annotated[int, Field(ge=1, le=50)]

BUNDLED_CELLS = ("paper-experiment", "paper-simulation", "ur5-shelf", "a465-post", "a465-bin")


class CellError(ValueError):
    """A cell that cannot be used: names the file (or source), the field and the problem."""


class Pose(StrictModel):
    """A frame: its origin ``xyz`` [m], |xyz| <= 20 m, and orientation ``rot`` ("Rz(90) Ry(-12.5)",
    degrees, left to right, each |angle| <= 3600)."""

    xyz: Vec3 = [0.0, 0.0, 0.0]
    rot: str = Field("", max_length=500)

    @field_validator("xyz")
    @classmethod
    def _within_reach(cls, v: list[float]) -> list[float]:
        if math.hypot(*v) > MAX_REACH_M:
            raise ValueError(f"position {v} is {math.hypot(*v):.1f} m from the origin; at most {MAX_REACH_M:g} m")
        return v

    @field_validator("rot")
    @classmethod
    def _rot_parses(cls, v: str) -> str:
        parse_rotation(v)
        return v

    def matrix(self) -> Array:
        return make_transform(parse_rotation(self.rot), self.xyz)


class RobotSpec(StrictModel):
    urdf: Name = Field(
        description="URDF file: a path relative to the cell file, or a bundled robot's file name (the only choice for an inline cell)"
    )
    base_link: Name | None = None
    tip_link: Name | None = None
    velocity_scale: float = Field(1.0, gt=0.0, le=1.0, description="fraction of the URDF velocity limits to use")
    lower_deg: Joints | None = Field(None, description="tighter lower joint limits [deg; mm for prismatic joints]")
    upper_deg: Joints | None = Field(None, description="tighter upper joint limits [deg; mm for prismatic joints]")
    held: dict[Name, Finite] = Field(
        default_factory=dict,
        max_length=MAX_DOF * 4,
        description="joints off the base->tip chain held at these values [rad, m]; unlisted ones at 0 clipped into their limits",
    )
    package_path: list[Name] = Field(
        default_factory=list,
        max_length=32,
        description="directories searched for package:// meshes, relative to the cell file (before ROS_PACKAGE_PATH); ignored for inline cells",
    )


class CameraSpec(StrictModel):
    f: float = Field(ge=1e-4, le=1.0, description="focal length [m], 0.1 mm to 1 m")
    ku: float = Field(ge=1e3, le=1e8, description="pixels per metre along u (1e3 to 1e8)")
    kv: float = Field(ge=1e3, le=1e8, description="pixels per metre along v (1e3 to 1e8)")
    u0: PixelCoord
    v0: PixelCoord
    width: int = Field(ge=1, le=20000, description="image width [px]")
    height: int = Field(ge=1, le=20000, description="image height [px]")
    skew_deg: float = Field(90.0, ge=45.0, le=135.0, description="skew angle beta between the pixel axes [deg], 45 to 135")
    umin: PixelCoord | None = None
    umax: PixelCoord | None = None
    vmin: PixelCoord | None = None
    vmax: PixelCoord | None = None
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


class Obstacle(StrictModel):
    """A primitive in the robot's base frame; every size in [1 mm, 10 m], its pose within 20 m of the base."""

    name: Name
    shape: Literal["box", "cylinder", "sphere", "capsule"]
    size: list[Finite] = Field(
        max_length=3, description="box [lx, ly, lz]; cylinder/capsule [radius, length]; sphere [radius] (m, each 1 mm to 10 m)"
    )
    pose: Pose = Pose()

    @model_validator(mode="after")
    def _size(self) -> Obstacle:
        need = {"box": 3, "cylinder": 2, "capsule": 2, "sphere": 1}[self.shape]
        if len(self.size) != need:
            raise ValueError(f"obstacle {self.name!r}: a {self.shape} takes {need} size value(s), got {len(self.size)}")
        if not all(s > 0 for s in self.size):
            raise ValueError(f"obstacle {self.name!r}: sizes must be positive, got {self.size}")
        if not all(MIN_SIZE_M <= s <= MAX_SIZE_M for s in self.size):
            raise ValueError(f"obstacle {self.name!r}: sizes must lie in [{MIN_SIZE_M:g}, {MAX_SIZE_M:g}] m, got {self.size}")
        return self


class TargetSpec(StrictModel):
    points: list[Vec3] = Field(min_length=4, max_length=64, description="feature points in the object frame [m], 4 to 64")
    estimate: Pose = Field(description="bTo as the controller believes it")
    actual: Pose | None = Field(None, description="bTo as it really is (simulation truth); defaults to the estimate")

    @field_validator("points")
    @classmethod
    def _not_degenerate(cls, pts: list[list[float]]) -> list[list[float]]:
        P = np.asarray(pts)
        if np.linalg.matrix_rank(P - P.mean(axis=0), tol=1e-6) < 2:
            raise ValueError("target points are collinear or coincide; at least 3 non-collinear points are needed")
        return pts


class DesiredSpec(StrictModel):
    camera_pose: Pose | None = Field(None, description="oTc: desired camera frame in the object frame")
    features: list[Pixel] | None = Field(None, description="desired pixels, one [u, v] per target point")

    @model_validator(mode="after")
    def _one_of(self) -> DesiredSpec:
        if (self.camera_pose is None) == (self.features is None):
            raise ValueError("give exactly one of desired.camera_pose or desired.features")
        return self


class StartSpec(StrictModel):
    q_deg: Joints = Field(description="start configuration [deg; mm for prismatic joints]")


TUNING_FIELDS = ("Np", "Nc", "Q", "W", "fov_margin_px", "max_iter")  # what a named tuning may change: the solver's cost and horizon, never dt or the convergence test


class MpcTuning(StrictModel):
    """A named alternative to the cell's ``[mpc]`` weights and horizon (``[mpc.tunings.NAME]``):
    each field given replaces the cell's, within the same bounds; ``dt`` and ``converged_px``
    are not tunable, so the simulated time and the convergence test stay the cell's and two
    tunings' times to converge compare."""

    description: str = Field("", max_length=2000, description="why this tuning exists (shown nowhere, for the reader of the cell)")
    Np: MpcNp | None = Field(None, description="prediction horizon (steps), 2 to 30")
    Nc: MpcNc | None = Field(None, description="control horizon (steps), 1 to 5, <= Np")
    Q: MpcQ | None = Field(None, description="image error weight, 1e-6 to 1e9")
    W: MpcW | None = Field(None, description="joint velocity weight, 1e-6 to 1e12")
    fov_margin_px: MpcFovMargin | None = Field(None, description="keep features this far inside the image [px], 0 to 200")
    max_iter: MpcMaxIter | None = Field(None, description="solver iterations per solve, 1 to 50")

    def overrides(self) -> dict[str, Any]:
        """The fields this tuning sets (``TUNING_FIELDS`` given), as per-session MPC overrides."""
        return {k: getattr(self, k) for k in TUNING_FIELDS if getattr(self, k) is not None}


class MpcSpec(StrictModel):
    """MPC parameters. These bounds are the only ones: per-session overrides reuse them
    (``MpcNp`` ... ``MpcMaxIter``), so no way in can make one step cost more than
    Np = 30, Nc = 5, max_iter = 50 allow. ``tunings`` names alternatives to the weights and
    horizon (``MpcTuning``); the fields above are the default, what runs unless a tuning
    is asked for (``tuned``)."""

    Np: MpcNp = Field(10, description="prediction horizon (steps), 2 to 30")
    Nc: MpcNc = Field(1, description="control horizon (steps), 1 to 5, <= Np")
    dt: MpcDt = Field(0.1, description="MPC time step [s], 0.01 to 1")
    Q: MpcQ = Field(1.0, description="image error weight (times identity), 1e-6 to 1e9")
    W: MpcW = Field(10000.0, description="joint velocity weight (times identity), 1e-6 to 1e12")
    fov_margin_px: MpcFovMargin = Field(10.0, description="keep features this far inside the image bounds [px], 0 to 200")
    converged_px: float = Field(2.0, gt=0.0, le=100.0, description="mean pixel error that counts as converged [px], up to 100")
    solver: MpcSolver = Field("sqp", description="sqp (Gauss-Newton SQP with DAQP), the only served solver")
    max_iter: MpcMaxIter = Field(12, description="solver iterations per solve, 1 to 50")
    tunings: dict[Name, MpcTuning] = Field(default_factory=dict, max_length=16, description="named alternatives to the weights and horizon ([mpc.tunings.NAME])")

    @model_validator(mode="after")
    def _horizons(self) -> MpcSpec:
        if self.Nc > self.Np:
            raise ValueError(f"control horizon Nc={self.Nc} must not exceed prediction horizon Np={self.Np}")
        if "default" in self.tunings:
            raise ValueError("tunings.default: the name 'default' means the [mpc] values themselves; name the tuning otherwise")
        for name, t in self.tunings.items():
            np_, nc = t.Np if t.Np is not None else self.Np, t.Nc if t.Nc is not None else self.Nc
            if nc > np_:
                raise ValueError(f"tunings.{name}: control horizon Nc={nc} must not exceed prediction horizon Np={np_}")
        return self

    def tuned(self, name: str | None) -> MpcSpec:
        """These parameters with tuning ``name``'s fields in place (``None`` or ``"default"``:
        unchanged). Raises ``ValueError`` naming the cell's tunings for an unknown name."""
        if name is None or name == "default":
            return self
        if name not in self.tunings:
            known = ", ".join(["default", *self.tunings])
            raise ValueError(f"unknown MPC tuning {name!r}; this cell has: {known}")
        return self.model_copy(update=self.tunings[name].overrides())


class CollisionSpec(StrictModel):
    """The safety margins and which pairs are checked.

    ``margin`` (δ) covers what the cell does not know exactly: obstacle poses, the robot's
    calibration in the cell. ``self_margin`` (δ_s, default δ) is the margin of the robot's
    own pairs (self-collision), whose geometry comes from its URDF alone: every self pair is
    kept farther apart than δ_s, every robot-obstacle and robot-base pair farther than δ
    (the base column is part of the robot: its pairs use δ_s too).
    """

    margin: float = Field(0.01, ge=0.0, le=0.2, description="safety margin delta [m], 0 to 0.2")
    self_margin: float | None = Field(
        None, ge=0.0, le=0.2, allow_inf_nan=False,
        description="safety margin of the robot's own pairs (self-collision) [m], 0 to 0.2; default: margin",
    )
    self_collision: bool = False
    ignore_pairs: list[Annotated[list[Name], Field(min_length=2, max_length=2)]] = Field(
        default_factory=list, max_length=1000, description="link pairs never checked against each other (self-collision)"
    )

    @property
    def self_delta(self) -> float:
        """δ_s: ``self_margin``, or ``margin`` when it is not given."""
        return self.margin if self.self_margin is None else float(self.self_margin)


class RoadmapSpec(StrictModel):
    """How ``build_roadmap`` draws this cell's milestones (planning only; every edge is DCC-certified either way)."""

    view_share: float = Field(0.0, ge=0.0, le=0.95, description="share of milestones drawn in the view set (the estimated target in the image) near the start and goal, 0 to 0.95")
    view_pad_deg: float = Field(35.0, ge=0.0, le=360.0, description="the view-set draws lie in the joint box of the start and the goal padded by this [deg]")
    view_margin_px: float = Field(30.0, ge=0.0, le=200.0, description="image margin [px] of the view-set draws")


A465_ACCEL_LIMITS = (12.566, 12.566, 12.566, 24.958, 24.958, 24.958)  # rad/s², the arm's manual


def default_accel_limits(dof: int) -> Array:
    """The A465's acceleration limits [rad/s²]; joints past the sixth get the wrist value."""
    a = np.full(dof, A465_ACCEL_LIMITS[-1])
    a[: min(dof, 6)] = A465_ACCEL_LIMITS[: min(dof, 6)]
    return a


TrackingTolerance = Annotated[float, Field(ge=0.0, le=0.5, allow_inf_nan=False)]  # [rad]


def per_joint_or_all(value: Any) -> str:
    """Which form a per-joint-or-one value takes, so a refusal names that form's problem only
    (pydantic would report both branches of the union: "should be a valid list" for a number)."""
    return "per_joint" if isinstance(value, (list, tuple)) else "all_joints"


#: the branch names of ``per_joint_or_all``'s unions: they appear in pydantic's error locations but are not fields
UNION_TAGS = frozenset({"per_joint", "all_joints"})


def field_path(loc: Sequence[Any]) -> str:
    """A pydantic error location as the dotted field path a person reads (union branch names left out)."""
    return ".".join(str(x) for x in loc if x not in UNION_TAGS)


TrackingTolerances = Annotated[
    Annotated[list[TrackingTolerance], Tag("per_joint")] | Annotated[TrackingTolerance, Tag("all_joints")],
    Discriminator(per_joint_or_all),
]


class QuinticPidGains(StrictModel):
    """The inner loop's PID on each joint (a = r̈ + Kp·e + Ki·∫e + Kd·ė, reference feed-forward)."""

    kp: float = Field(2500.0, gt=0.0, le=1e8, allow_inf_nan=False, description="proportional gain [1/s²] (ω², ω = 50 rad/s)")
    ki: float = Field(12500.0, ge=0.0, le=1e10, allow_inf_nan=False, description="integral gain [1/s³] (ω³/10)")
    kd: float = Field(100.0, ge=0.0, le=1e5, allow_inf_nan=False, description="derivative gain [1/s] (2ω)")


class ExecutionSpec(StrictModel):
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
    tracking_tolerance_rad: TrackingTolerances = Field(
        0.001, description="largest deviation of the executed q from the nominal motion, per joint or one for all [rad]"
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
        return default_accel_limits(dof)

    def tolerance(self, dof: int) -> Array:
        t = self.tracking_tolerance_rad
        return np.full(dof, float(t)) if isinstance(t, (int, float)) else np.asarray(t, dtype=float)


class Cell(StrictModel):
    name: str = Field(min_length=1, max_length=100)
    description: str = Field("", max_length=10000)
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
    roadmap: RoadmapSpec = RoadmapSpec()
    source: str | None = Field(None, exclude=True, description="where the cell was read from")
    _joint_scale: Any = PrivateAttr(None)  # per joint: file units (deg, mm) -> rad, m; set once the robot is read
    _mesh_files: Any = PrivateAttr(())  # the robot's collision mesh files, hashed with its URDF
    _velocity_limit: Any = PrivateAttr(None)  # the robot's velocity limits, velocity_scale applied; set once the robot is read
    _robot_file: Any = PrivateAttr(None)  # (URDF path, package path) of a robot served by name (parse_cell robots=)
    _base_dir: Path | None = PrivateAttr(None)  # the cell file's directory; None for an inline cell

    @model_validator(mode="after")
    def _features_match(self) -> Cell:
        if self.desired.features is not None and len(self.desired.features) != len(self.target.points):
            raise ValueError(
                f"desired.features has {len(self.desired.features)} points but target.points has {len(self.target.points)}"
            )
        names = [o.name for o in self.obstacles]
        if len(set(names)) != len(names):
            dup = sorted({n for n in names if names.count(n) > 1})
            raise ValueError(f"obstacles: names must be unique, {dup} repeat")
        return self

    def urdf_path(self) -> Path:
        """The robot's URDF. A robot served by name (``parse_cell(robots=...)``): its file. A
        cell read from a file: the path relative to that file's directory (or absolute) if it
        names a file there, else a bundled robot of that name. An inline cell: a bundled or
        served robot only (``CellError`` otherwise), so a client can never make the service
        open a file of its choosing."""
        if self._robot_file is not None:
            return self._robot_file[0]
        name = self.robot.urdf
        bundled = bundled_robots()
        if self._base_dir is not None:
            local = self._base_dir / name
            if name not in bundled or local.is_file():
                return local
        if name not in bundled:
            raise CellError(
                f"{self.source or '<inline cell>'}: robot.urdf: {name!r} is not a bundled or served robot file ({', '.join(bundled)}); "
                "a cell not read from a file can only name one of those"
            )
        return Path(str(resources.files("planner.robots").joinpath(name)))

    def package_path(self) -> list[Path]:
        """``robot.package_path`` resolved against the cell file's directory."""
        own = [] if self._base_dir is None else [p if (p := Path(d)).is_absolute() else self._base_dir / p for d in self.robot.package_path]
        return own + (list(self._robot_file[1]) if self._robot_file is not None else [])

    def held_values(self) -> dict[str, float]:
        return dict(self.robot.held)

    def velocity_limit(self) -> Array:
        """The robot's joint velocity limits with ``robot.velocity_scale`` applied (read with the robot when the cell is checked)."""
        if self._velocity_limit is None:
            from planner.robot import Robot

            self._velocity_limit = Robot.from_cell(self).velocity_limit
        return np.asarray(self._velocity_limit, dtype=float)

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
            "collision": self._collision_dump(),
        })

    def robot_hash(self) -> str:
        """SHA-256 of the robot alone: its URDF file and the cell's robot settings (limits, velocity scale)."""
        return self._hash(self._robot_dump())

    def _collision_dump(self) -> dict[str, Any]:
        """collision settings for hashing; ``self_margin`` only when set, so the hashes of
        cells without it (and their roadmaps) stay what they were."""
        d = self.collision.model_dump(mode="json")
        if d["self_margin"] is None:
            del d["self_margin"]
        return d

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
        try:
            files = (self.urdf_path(), *self._mesh_files)
        except CellError:
            files = ()
        for path in files:
            try:
                h.update(Path(path).read_bytes())
            except OSError:
                pass
        return h.hexdigest()

    def with_tuning(self, name: str | None) -> Cell:
        """This cell with its ``[mpc]`` replaced by ``mpc.tuned(name)`` (``ValueError`` for an unknown name)."""
        mpc = self.mpc.tuned(name)
        return self if mpc is self.mpc else self.model_copy(update={"mpc": mpc})

    @property
    def q0(self) -> Array:
        return np.asarray(self.start.q_deg, dtype=float) * self.joint_scale


def _format_validation(err: ValidationError) -> str:
    lines = []
    for e in err.errors():
        loc = field_path(e["loc"]) or "(top level)"
        msg = e["msg"].removeprefix("Value error, ")
        if e["type"] == "extra_forbidden":
            msg = "unknown field (misspelt?)"
        lines.append(f"  {loc}: {msg}")
    return "\n".join(lines)


def bundled_robots() -> tuple[str, ...]:
    """File names of the bundled robots (``planner/robots/*.urdf``)."""
    root = resources.files("planner.robots")
    return tuple(sorted(p.name for p in root.iterdir() if p.name.endswith(".urdf")))


def parse_cell(
    data: dict[str, Any],
    source: str = "<inline cell>",
    base_dir: str | Path | None = None,
    robots: Mapping[str, tuple[Path, Sequence[Path]]] | None = None,
) -> Cell:
    """Validate a cell given as a mapping; errors name ``source``, the field and the problem.

    ``base_dir`` is the directory of the cell file the data came from: ``robot.urdf`` may
    then name a file there. Without it (an inline cell) only bundled robots (or those in
    ``robots``) are allowed, checked by name before any file is opened, and no error shows
    a server path. ``robots`` maps robot file names to (URDF path, package path) of robots
    served beside the bundled ones: a cell whose ``robot.urdf`` is such a name uses that file."""
    if not isinstance(data, dict):
        raise CellError(f"{source}: a cell must be a table/object, got {type(data).__name__}")
    try:
        cell = Cell.model_validate({**data, "source": source})
    except ValidationError as err:
        raise CellError(f"{source}: invalid cell\n{_format_validation(err)}") from None
    except ValueError as err:  # e.g. rotation strings, raised outside pydantic's wrapping
        raise CellError(f"{source}: invalid cell: {err}") from None
    cell._base_dir = None if base_dir is None else Path(base_dir)
    if robots and cell.robot.urdf in robots:
        urdf, pkg = robots[cell.robot.urdf]
        cell._robot_file = (Path(urdf), tuple(Path(p) for p in pkg))
    _check_robot(cell, source)
    return cell


MAX_STOP_S = 10.0  # the longest a joint may take to stop from its velocity limit at its acceleration limit


def execution_problem(ex: ExecutionSpec, dt: float, velocity_limit: Array, joint_names: Sequence[str] | None = None) -> str:
    """What makes ``ex`` unusable with a robot of these velocity limits (one per joint) and
    MPC period ``dt``, as "field: reason", or "" when nothing does: per-joint lists of the
    wrong length, an inner loop slower than twice per period, or an acceleration limit so
    low that a joint would take more than ``MAX_STOP_S`` to stop from its velocity limit
    (no arm is that slow: it is a unit mistake, and the stop the certificate plans would
    span more periods than the servo can hold)."""
    dof = len(velocity_limit)
    for field_name, vals in (("execution.accel_limit_rad_s2", ex.accel_limit_rad_s2), ("execution.tracking_tolerance_rad", ex.tracking_tolerance_rad)):
        if isinstance(vals, list) and len(vals) != dof:
            return f"{field_name}: the robot has {dof} joints, got {len(vals)} values"
    if ex.inner_loop == "quintic-pid" and dt * ex.rate_hz < 2.0 - 1e-9:
        return f"execution.rate_hz: the inner loop must run at least twice per MPC period (dt = {dt} s), got {ex.rate_hz} Hz"
    accel = ex.accel(dof)
    stop = np.asarray(velocity_limit, dtype=float) / accel
    if np.any(stop > MAX_STOP_S):
        j = int(np.argmax(stop))
        name = f"joint {j + 1}" + (f" ({joint_names[j]})" if joint_names is not None else "")
        need = velocity_limit[j] / MAX_STOP_S
        k = 2 - math.floor(math.log10(need))  # three significant figures, rounded up
        return (f"execution.accel_limit_rad_s2: {name} would take {stop[j]:.3g} s to stop from its velocity limit "
                f"{velocity_limit[j]:.4g} rad/s (m/s) at {accel[j]:.4g} rad/s² (m/s²); at most {MAX_STOP_S:g} s: "
                f"give it at least {math.ceil(need * 10**k) / 10**k:g}")
    return ""


def _check_robot(cell: Cell, source: str) -> None:
    from planner.robot import Robot, joint_limits  # deferred: a cell is data, reading its URDF is the robot's
    from planner.urdf import UrdfError

    path = cell.urdf_path()
    inline = cell._base_dir is None
    if not path.is_file():
        where = "" if inline else f" (looked at {path})"
        raise CellError(f"{source}: robot.urdf: file {cell.robot.urdf!r} not found{where}")
    try:
        robot = Robot.from_urdf(path, cell.robot.base_link, cell.robot.tip_link, cell.held_values(), cell.package_path())
    except UrdfError as err:
        msg = str(err).replace(str(path), cell.robot.urdf) if inline else str(err)
        raise CellError(f"{source}: robot.urdf: {msg}") from None
    from planner.shapes import robot_shapes_problem

    problem = robot_shapes_problem(robot.shapes)
    if problem:
        raise CellError(f"{source}: robot.urdf: {cell.robot.urdf}: {problem}")
    cell._joint_scale = np.where(robot.joint_prismatic, 1e-3, math.pi / 180.0)
    cell._mesh_files = tuple(sorted({str(bs.shape.mesh_path) for bs in robot.shapes if bs.shape.mesh_path is not None}))
    for field_name, vals in (("start.q_deg", cell.start.q_deg), ("robot.lower_deg", cell.robot.lower_deg), ("robot.upper_deg", cell.robot.upper_deg)):
        if vals is not None and len(vals) != robot.dof:
            raise CellError(f"{source}: {field_name}: the robot has {robot.dof} joints, got {len(vals)} values")
    cell._velocity_limit = robot.velocity_limit * cell.robot.velocity_scale
    problem = execution_problem(cell.execution, cell.mpc.dt, cell._velocity_limit, robot.joint_names)
    if problem:
        raise CellError(f"{source}: {problem}")
    lo, hi = joint_limits(cell, robot)
    if not np.all(lo < hi):
        raise CellError(f"{source}: robot.lower_deg/upper_deg: every lower limit must be below its upper limit")
    q0 = cell.q0
    if np.any(q0 < lo - 1e-9) or np.any(q0 > hi + 1e-9):
        bad = [i + 1 for i in range(robot.dof) if not lo[i] - 1e-9 <= q0[i] <= hi[i] + 1e-9]
        raise CellError(f"{source}: start.q_deg: joint(s) {bad} outside the joint limits")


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
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError, RecursionError):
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
        if path.is_dir():
            raise CellError(f"{s}: is a directory, not a cell file (a cell is one .toml file)")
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
    except RecursionError:
        raise CellError(f"{path}: not a cell: its TOML is nested too deep to read") from None
    except (OSError, UnicodeDecodeError) as err:
        raise CellError(f"{path}: cannot read: {err}") from None
    return parse_cell(data, str(path), base_dir=path.parent)
