"""Request and response bodies of the HTTP API (version 1), with OpenAPI examples.

Requests are strict: unknown fields are rejected, numbers must be finite JSON numbers
(strings are not coerced), sizes and horizons are bounded. Sizes that depend on the cell
(``q`` has one value per joint, ``features`` one entry per target point) are checked by
the session, which knows the cell.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Discriminator, Field, Tag, model_validator

from controller.mpc import CELL_FIELDS
from planner.cell import MAX_DOF, MpcFovMargin, MpcMaxIter, MpcNc, MpcNp, MpcQ, MpcSolver, MpcSpec, MpcW, per_joint_or_all
from planner.strict import Finite, MeasuredPixel, StrictModel

MAX_POINTS = 64
MAX_T = 9e9  # seconds; beyond this t does not fit a recording's int64-nanosecond timeline

_EXAMPLE_Q = [1.5708, 0.3491, 1.0472, 0.0, 1.3963, -0.7854]


class MpcOverrides(StrictModel):
    """Overrides of the cell's ``[mpc]`` parameters for this session, within the same bounds
    as a cell's (``planner.cell.MpcSpec``), so one solve stays cheap."""

    Np: MpcNp | None = Field(None, description="prediction horizon (steps), 2 to 30")
    Nc: MpcNc | None = Field(None, description="control horizon (steps), 1 to 5, <= Np")
    Q: MpcQ | None = Field(None, description="image error weight, 1e-6 to 1e9")
    W: MpcW | None = Field(None, description="joint velocity weight, 1e-6 to 1e12")
    fov_margin_px: MpcFovMargin | None = Field(None, description="keep features this far inside the image [px], 0 to 200")
    solver: MpcSolver | None = Field(None, description="MPC solver: sqp (the only one served; SLSQP steps cost 0.5-2.5 s)")
    max_iter: MpcMaxIter | None = Field(None, description="solver iterations per solve, 1 to 50")

    @model_validator(mode="before")
    @classmethod
    def _cell_only(cls, data: Any) -> Any:
        fixed = [k for k in ("dt", "converged_px") if isinstance(data, dict) and k in data]
        if fixed:
            raise ValueError(
                f"{' and '.join(fixed)} {'is' if len(fixed) == 1 else 'are'} the cell's ([mpc] in its file: the control period and the "
                "convergence threshold the cell controller is built around) and cannot be overridden per session; "
                "a session may set Np, Nc, Q, W, fov_margin_px, solver and max_iter"
            )
        return data

    def overrides(self) -> dict[str, Any]:
        return {k: v for k, v in self.model_dump().items() if v is not None}


class GainsOverride(StrictModel):
    kp: Finite | None = Field(None, description="proportional gain [1/s²]")
    ki: Finite | None = Field(None, description="integral gain [1/s³]")
    kd: Finite | None = Field(None, description="derivative gain [1/s]")


class ExecutionOverrides(StrictModel):
    """Overrides of the cell's ``[execution]`` for this session: how the cell executes a
    command (latencies, inner loop, the tracking tolerance it guarantees). Ranges are the
    cell schema's; the certificate of every ``moving`` answer covers exactly this model."""

    q_latency_s: Finite | None = Field(None, description="age of the measured q at the step's t [s], 0-0.5")
    feature_latency_s: Finite | None = Field(None, description="age of the features at t [s], 0-1")
    command_latency_s: Finite | None = Field(None, description="from t until the command takes effect [s], 0-0.5")
    frame_rate_hz: Finite | None = Field(None, description="camera frame rate [Hz] (what the simulated cell uses)")
    inner_loop: Literal["ideal", "quintic-pid"] | None = None
    rate_hz: Finite | None = Field(None, description="inner loop rate [Hz]")
    gains: GainsOverride | None = None
    accel_limit_rad_s2: Annotated[list[Finite], Field(min_length=1, max_length=MAX_DOF)] | None = Field(None, description="per joint [rad/s²]")
    tracking_tolerance_rad: Annotated[
        Annotated[list[Finite], Field(min_length=1, max_length=MAX_DOF), Tag("per_joint")] | Annotated[Finite, Tag("all_joints")],
        Discriminator(per_joint_or_all),
    ] | None = Field(
        None, description="per joint or one for all [rad]: the inner loop's guaranteed deviation from the nominal motion"
    )
    q_noise_rad: Finite | None = Field(None, description="bound on the encoder error [rad]")
    velocity_margin: Finite | None = Field(None, description="share of the velocity limit kept for the PID, [0, 0.5)")

    def overrides(self) -> dict[str, Any]:
        out = {k: v for k, v in self.model_dump().items() if v is not None}
        if "gains" in out:
            out["gains"] = {k: v for k, v in out["gains"].items() if v is not None}
        return out


class SessionCreate(StrictModel):
    """Create a servo session."""

    cell: str | dict[str, Any] = Field(
        description="a served cell's name (GET /v1/cells: the bundled ones and those of serve --cells) or a whole cell object "
        "(the TOML schema as JSON; robot.urdf must name a served robot file, e.g. 'ur5.urdf')"
    )
    roadmap: str | None = Field(None, min_length=1, max_length=200, description="id of a loaded roadmap (GET /v1/roadmaps) built for this cell")
    q0: Annotated[list[Finite], Field(min_length=1, max_length=MAX_DOF)] | None = Field(
        None, description="where the robot is now [rad]; the goal configuration is chosen near it (default: the cell's start)"
    )
    mpc: MpcOverrides | None = None
    execution: ExecutionOverrides | None = None
    controller: Literal["mpc"] = Field("mpc", description="the controller: only the DCC-certified MPC is served")
    grow_regions: bool = Field(
        False, description="keep the boxes DCC certifies online in the service's store for this cell and certificate version, and look up "
        "those earlier sessions kept (opted in) beside the roadmap's; never written to a roadmap file. Default false: as without a store"
    )

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {"cell": "paper-experiment"},
                {"cell": "paper-experiment", "roadmap": "paper-experiment-2000", "q0": _EXAMPLE_Q, "mpc": {"Np": 10, "Nc": 1, "W": 10000}},
            ]
        },
    )


class SessionCreated(BaseModel):
    id: str
    cell: str
    cell_hash: str
    dof: int
    n_points: int
    dt: float = Field(description="control period the commands are computed for [s]")
    roadmap: str | None
    goal_q: list[float] | None = Field(description="goal configuration from the desired camera pose, if IK found one")
    recording: bool
    watchdog_s: float
    mpc: dict[str, Any]
    execution: dict[str, Any] | None = Field(None, description="the execution model every certificate of this session covers")
    corridor: dict[str, Any] | None = Field(None, description="with a roadmap and a goal: the corridor planned at creation (milestones, boxes, length_rad, plan_ms, direct)")
    grown_regions: dict[str, Any] | None = Field(
        None, description="with grow_regions: the shared store this session uses, at creation (boxes, capacity, added, evicted, hits, certificate)"
    )

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "id": "3f2a9c41d07b6e18",
                    "cell": "paper-experiment",
                    "cell_hash": "9b1c...",
                    "dof": 6,
                    "n_points": 10,
                    "dt": 0.1,
                    "roadmap": None,
                    "goal_q": _EXAMPLE_Q,
                    "recording": True,
                    "watchdog_s": 5.0,
                    "mpc": {k: getattr(MpcSpec(), k) for k in CELL_FIELDS},
                }
            ]
        }
    )


class StepRequest(StrictModel):
    """One servo step: the measurement."""

    q: Annotated[list[Finite], Field(min_length=1, max_length=MAX_DOF)] = Field(description="measured joints [rad], one per joint")
    features: Annotated[list[MeasuredPixel | None], Field(min_length=1, max_length=MAX_POINTS)] = Field(
        description="measured pixels, one [u, v] per target point in the cell's order; null for a point not tracked"
    )
    t: Finite = Field(
        ge=-MAX_T,
        le=MAX_T,
        description="time of the measurement [s] (any clock: session, monotonic or UNIX time; |t| <= 9e9). It must not decrease "
        "within a session (an earlier t than the last step's is a stale or reordered frame: 422); the same t again is answered "
        "like any other step",
    )
    features_t: Finite | None = Field(
        None,
        ge=-MAX_T,
        le=MAX_T,
        description="when the image of `features` was captured [s], in the clock of `t`, at most `t` (the camera's timestamp). "
        "The servo moves the features to the moment its command takes effect over this age; without it the age is the cell's "
        "`execution.feature_latency_s`, which at 30 fps is off by up to a frame period from step to step",
    )

    @model_validator(mode="after")
    def _captured_before_t(self) -> StepRequest:
        if self.features_t is not None and self.features_t > self.t:
            raise ValueError(f"features_t ({self.features_t:.6g} s) is after t ({self.t:.6g} s): an image cannot be captured after the step's time")
        return self

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "q": _EXAMPLE_Q,
                    "features": [[412.3, 300.1], [455.0, 310.2], None, [470.9, 351.0], [430.2, 360.7], [401.0, 333.3], [444.4, 320.0], [460.1, 340.2], [420.0, 345.5], [437.7, 333.9]],
                    "t": 12.3,
                }
            ]
        },
    )


class StepRegion(BaseModel):
    """The certified joint-space box of one step answer."""

    lo: list[float]
    hi: list[float]
    source: str = Field(description="the certified box around q the MPC planned in: roadmap, clearance, bisection, certified-path (a DCC box of "
                        "the certified prediction), grown (certified online earlier, grow_regions), corridor or execution")


class Box(BaseModel):
    lo: list[float]
    hi: list[float]


class Prediction(BaseModel):
    q: list[list[float]] = Field(description="(Np, dof) predicted joints, the measured q first")
    features: list[list[list[float | None]]] = Field(description="(Np, n, 2) predicted (disturbance-corrected) pixels")


class StepResponse(BaseModel):
    """The command, or a stop (qdot = 0) with a machine-readable reason."""

    step: int = Field(description="index of this step in the session, from 0")
    status: Literal["moving", "recovering", "converged", "stopped"] = Field(
        description="moving; recovering (a certified retreat: back inside the joint limits, or out of the safety margin); converged; stopped"
    )
    reason: str = Field(description="why stopped (lost_features, infeasible, not_certified, no_region, out_of_limits, halted, converged) or why shortened (shortened_to_certified); empty otherwise")
    detail: str = Field(description="a sentence for people")
    qdot: list[float] = Field(description="joint velocities [rad/s] to hold for dt")
    q_ref: list[float] = Field(description="q + dt·qdot: the reference for the joint loop [rad]")
    error_px: float | None = Field(description="mean pixel error of the tracked features")
    region: StepRegion | None = Field(description="the certified box the commanded motion stays in")
    prediction: Prediction | None
    certified_fraction: float
    timings_ms: dict[str, float]
    boxes: list[Box] | None = Field(
        None, description="moving/recovering: certified joint-space boxes whose union contains every configuration the arm occupies from the "
        "measured q until valid_until and while it brakes after it (latency, tracking tolerance and the inner loop's blend included)"
    )
    valid_until: float | None = Field(
        None, description="in the step's clock t: the command holds until then; the cell controller must stop the arm if no new answer "
        "has taken effect by valid_until"
    )
    q_start: list[float] | None = Field(None, description="the measured q extrapolated to when the command takes effect; q_ref = q_start + dt·qdot")
    corridor: dict[str, Any] | None = Field(None, description="when the step follows a roadmap corridor: the box in use, the goal kind, progress_rad and length_rad along it")

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "step": 41,
                    "status": "moving",
                    "reason": "",
                    "detail": "",
                    "qdot": [0.0021, -0.0105, 0.0087, 0.0, 0.0043, 0.0011],
                    "q_ref": _EXAMPLE_Q,
                    "error_px": 37.2,
                    "region": {"lo": [1.4, 0.2, 0.9, -0.1, 1.2, -0.9], "hi": [1.7, 0.5, 1.2, 0.1, 1.5, -0.6], "source": "certified-path"},
                    "prediction": None,
                    "certified_fraction": 1.0,
                    "timings_ms": {"solve_free_ms": 1.4, "dcc_ms": 0.3, "total_ms": 1.9, "service_ms": 2.1},
                },
                {
                    "step": 7,
                    "status": "stopped",
                    "reason": "halted",
                    "detail": "no step for 6.1 s (watchdog 5 s): the session is halted; stop the robot and create a new session",
                    "qdot": [0, 0, 0, 0, 0, 0],
                    "q_ref": _EXAMPLE_Q,
                    "error_px": None,
                    "region": None,
                    "prediction": None,
                    "certified_fraction": 0.0,
                    "timings_ms": {"service_ms": 0.05},
                },
            ]
        }
    )


class LastStep(BaseModel):
    step: int
    t: float
    status: str
    reason: str
    error_px: float | None


class SessionState(BaseModel):
    id: str
    state: Literal["active", "halted"] = Field(description="active, or halted by the watchdog (every step then answers halted)")
    cell: str
    cell_hash: str
    roadmap: str | None
    dof: int
    n_points: int
    dt: float
    lower: list[float]
    upper: list[float]
    velocity_limit: list[float]
    desired_features: list[list[float]]
    goal_q: list[float] | None
    q0: list[float]
    steps: int
    created_at: float = Field(description="UNIX time")
    idle_s: float = Field(description="seconds since the last step (or creation)")
    last: LastStep | None
    halted_detail: str | None
    recording: bool
    recording_dropped: int = Field(0, description="answered steps left out of the recording because its queue was full (never blocks a step)")
    mpc: dict[str, Any]
    corridor: dict[str, Any] | None = Field(None, description="the corridor being followed: boxes_lo/hi, box_segment, waypoints, milestones, box_in_use, progress_rad, events")


class RoadmapInfo(BaseModel):
    id: str
    cell: str | None
    cell_hash: str | None
    dof: int
    milestones: int
    edges: int
    boxes: int
    created: Any = None
    code_version: str | None = None
    certificate_version: str | None = None


class RoadmapList(BaseModel):
    roadmaps: list[RoadmapInfo]
    skipped: list[dict[str, str]] = Field(description="files in the roadmap directory that were not loaded, and why")


class CellInfo(BaseModel):
    name: str
    robot: str = Field(description="the robot's URDF file name; an inline cell may name it in robot.urdf")
    dof: int
    content_hash: str = Field(description="SHA-256 of what determines collision geometry and limits (as roadmaps record it)")
    source: str = Field(description="'bundled', or the cell file's name in the served cell directory")


class CellList(BaseModel):
    cells: list[CellInfo]
    skipped: list[dict[str, str]] = Field(description="files in the cell directory that were not served, and why")


class ErrorBody(BaseModel):
    """Every 4xx/5xx answer."""

    error: str = Field(description="machine-readable kind: unauthorized, not_found, validation, conflict, too_many_sessions, too_large, ...")
    message: str = Field(description="what is wrong and what to do")
    detail: list[dict[str, Any]] | None = None

    model_config = ConfigDict(json_schema_extra={"examples": [{"error": "validation", "message": "q: expected 6 joint values (one per joint, rad), got 5"}]})


class Health(BaseModel):
    status: Literal["ok"]
    version: str
    sessions: int
    roadmaps: int
