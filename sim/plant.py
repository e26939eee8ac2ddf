"""The simulated cell: the real robot, the real camera and the real target, with ground truth.

The plant is what a controller is tested against, so it uses the *actual* camera
(``cell.actual_camera``: intrinsics and its own mounting cTe) and the *actual* target pose
(``cell.target.actual``), each falling back to the nominal one when the cell gives none,
and either can be overridden (the campaign randomizes them). The controller's model
(``controller.task.ServoTask``) never sees them.

One control period, as a cell controller lives it::

    q, features, t = plant.measure()          # joints now, camera frame (maybe delayed)
    result = controller.step(q, features, t)
    plant.apply(result.qdot, dt)              # execute for dt seconds, record ground truth

Measurement
    ``features`` is (n, 2) in the cell's point order: the true projection through the
    actual camera plus Gaussian pixel noise (``noise_px``, per coordinate), with NaN rows
    for points that are not visible (outside the actual image bounds, or Z <= 0) or that
    dropped out (``dropout``: probability per point per frame). A frame is captured at
    reset and at the end of every ``apply``; with ``delay_steps = k`` ``measure`` returns
    the frame captured k periods ago (the oldest one until k periods have passed). Joints
    are measured without noise or delay; ``t`` is the plant's current time.

Latency and the camera clock (the realistic plant, ``Plant.from_cell(..., execution=cell.execution)``)
    ``q_latency``: ``measure`` at t returns q(t − q_latency) (from the 1 kHz history) plus
    encoder error, uniform in ±``q_noise``. ``frame_rate``: the camera captures at
    k / frame_rate; ``feature_latency``: at t the newest frame is the one captured at or
    before t − feature_latency (one frame of tracker delay at 30 fps: exactly 1/30 s old at
    t = 0.1·n); each frame's noise and dropout are drawn once. ``command_latency``: a
    command given by ``apply`` at t takes effect at t + command_latency; until then the
    previous reference continues. ``apply(q̇, dt, q_ref)`` takes the answer's q_ref; a
    stop (q̇ = 0 and no q_ref) brakes: ṙ = v_0·(1 − s(σ)), the min-jerk ramp of
    ``controller.execution`` with peak deceleration (1 − velocity_margin)·a_max; a stop
    while the arm already brakes or holds continues that brake.
    ``friction`` (rad/s², realistic default ``REALISTIC_FRICTION``): an unmodelled
    Coulomb-like deceleration f·tanh(q̇ / 0.01) on every joint that the PID's feed-forward
    does not know, and ``coupling`` (realistic default ``REALISTIC_COUPLING``): each joint's
    acceleration is disturbed by that share of the mean acceleration of the others
    (unmodelled inertial coupling); ``vibration`` = (A, f) (realistic default
    ``REALISTIC_VIBRATION``): a disturbance acceleration A·sin(2πft + jπ/3) on joint j
    (gear ripple, a flexible link). They make the tracking error real: friction and
    coupling mostly show as lag along the motion, the vibration moves joints off it, so a
    too-small tracking tolerance is caught by the containment test.

Execution (``tracking``)
    ``"ideal"``: q += dt·q̇ exactly, joint velocity = q̇ during the step.

    ``"pid"``: the paper's inner loop. The joint reference over the period is a quintic
    polynomial from the robot's state at the start of the period (measured position and
    velocity, zero acceleration) to q_ref = q_measured + dt·q̇ with velocity q̇ and zero
    acceleration: C¹ with the actual motion, so the tracking error starts at zero. Each
    joint is a double integrator q̈ = a with |a| <= a_max (A465: 12.566 rad/s² for joints
    1-3, 24.958 for 4-6), driven at 1 kHz (semi-implicit Euler) by PID with reference
    feed-forward: a = clip(r̈ + Kp·(r − q) + Ki·∫(r − q) + Kd·(ṙ − q̇), ±a_max), Kp = ω²,
    Kd = 2ω, Ki = ω³/10 (ω = 50 rad/s: closed-loop poles near −45 and −27 ± 8j rad/s;
    the integral restarts each period, since the reference does, and is frozen while the
    acceleration saturates). Why not start from the previous reference: when the robot
    lags (dt = 10 ms against the A465's accelerations), q_ref = q_measured + dt·q̇ lies
    *behind* the old reference, the quintic runs backwards and the robot never gets above
    ~20 % of the commanded speed. What the physics implies either way: reaching q_ref on
    time after a velocity change Δ needs more than the new velocity for part of the
    period (about +0.44·|Δ| from rest at dt = 0.1 s; unreachable accelerations show up as
    lag instead). The velocity-violation count of a pid run therefore includes these
    inner-loop transients; ``max_velocity_ratio`` in the summary says by how much.

Ground truth (recorded along the executed motion, never seen by the controller)
    At every inner sample (pid: every 1 ms; ideal: enough linear substeps that no robot
    point moves more than ``max_point_step`` = 2 mm between samples, by the DCC motion
    bound Σ_j R[j, k]·|Δq_j|, and at least ``min_substeps``): the smallest robot-obstacle
    clearance (``CollisionWorld.distance``; a sample is skipped only when the motion
    bound from the last evaluated sample proves it can neither be in collision nor lower
    the reported minimum by more than ``clearance_resolution`` = 1 mm), and per step, once
    per kind, violations of: joint limits (q outside [lower, upper] by more than 1e-9),
    velocity limits (|q̇| > limit·(1 + 1e-6)), field of view (a target point projected
    outside the actual image bounds or behind the camera; dropout is not a violation)
    and collision (clearance <= 0). The inner loop's tracking error |r(t) − q(t)| is kept
    per joint (``max_tracking_error``; the summary's ``max_tracking_error_rad`` and, against
    the cell's ``tracking_tolerance_rad``, ``max_tracking_ratio``).
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from controller.camera import Camera
from controller.execution import brake_accel, brake_fraction, brake_time
from controller.image_model import ImageModel
from planner.cell import CameraSpec, Cell, ExecutionSpec, Pose, default_accel_limits
from planner.collision import CollisionWorld
from planner.dcc import Dcc
from planner.transforms import Array, inv_transform

TRACKING_MODES = ("ideal", "pid")
PLANTS = ("realistic", "ideal")
REALISTIC_FRICTION = 1.0  # rad/s²
REALISTIC_COUPLING = 0.2
REALISTIC_VIBRATION = (1.0, 5.0)  # rad/s², Hz  # the cell's [execution] (latency, encoder error, 30 fps, quintic-PID), or q += dt·q̇
VIOLATION_KINDS = ("joint", "velocity", "fov", "collision")
JOINT_TOL = 1e-9  # rad
VELOCITY_RTOL = 1e-6


@dataclass
class StepTruth:
    """Ground truth of one executed step."""

    min_clearance: float
    violations: dict[str, bool]
    max_velocity_ratio: float
    samples: int
    distance_queries: int


@dataclass
class _Frame:
    features: Array  # (n, 2), NaN where not visible or dropped
    t: float


class Plant:
    """Simulated robot + actual camera + actual target; see the module docstring."""

    def __init__(
        self,
        world: CollisionWorld,
        camera: Camera,
        eTc: ArrayLike,
        bTo: ArrayLike,
        points_o: ArrayLike,
        desired: ArrayLike,
        q0: ArrayLike,
        dt: float,
        *,
        converged_px: float = 2.0,
        noise_px: float = 0.0,
        delay_steps: int = 0,
        dropout: float = 0.0,
        tracking: str = "ideal",
        seed: int = 0,
        accel_limit: ArrayLike | None = None,
        pid_rate_hz: float = 1000.0,
        pid_omega: float = 50.0,
        max_point_step: float = 0.002,
        min_substeps: int = 1,
        clearance_resolution: float = 1e-3,
        q_latency: float = 0.0,
        feature_latency: float = 0.0,
        command_latency: float = 0.0,
        frame_rate: float | None = None,
        q_noise: float = 0.0,
        pid_gains: tuple[float, float, float] | None = None,
        velocity_margin: float = 0.0,
        tracking_tolerance: ArrayLike | None = None,
        friction: float = 0.0,
        coupling: float = 0.0,
        vibration: tuple[float, float] = (0.0, 0.0),
    ) -> None:
        if tracking not in TRACKING_MODES:
            raise ValueError(f"tracking must be one of {TRACKING_MODES}, got {tracking!r}")
        if not (noise_px >= 0 and math.isfinite(noise_px)):
            raise ValueError(f"noise_px must be finite and >= 0, got {noise_px}")
        if not 0.0 <= dropout <= 1.0:
            raise ValueError(f"dropout must be a probability in [0, 1], got {dropout}")
        if delay_steps < 0 or int(delay_steps) != delay_steps:
            raise ValueError(f"delay_steps must be a non-negative integer, got {delay_steps}")
        if not dt > 0:
            raise ValueError(f"dt must be > 0, got {dt}")
        for name, val in (("q_latency", q_latency), ("feature_latency", feature_latency), ("command_latency", command_latency), ("q_noise", q_noise)):
            if not (math.isfinite(val) and val >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {val}")
        if frame_rate is not None and not (math.isfinite(frame_rate) and frame_rate > 0):
            raise ValueError(f"frame_rate must be finite and > 0, got {frame_rate}")
        if frame_rate is not None and delay_steps:
            raise ValueError("give either frame_rate (with feature_latency) or delay_steps, not both")
        self.q_latency = float(q_latency)
        self.feature_latency = float(feature_latency)
        self.command_latency = float(command_latency)
        self.frame_rate = None if frame_rate is None else float(frame_rate)
        self.q_noise = float(q_noise)
        self.velocity_margin = float(velocity_margin)
        self.tracking_tolerance = None if tracking_tolerance is None else np.asarray(tracking_tolerance, dtype=float)
        if not (math.isfinite(friction) and friction >= 0):
            raise ValueError(f"friction must be finite and >= 0, got {friction}")
        self.friction = float(friction)
        if not (math.isfinite(coupling) and abs(coupling) < 1.0):
            raise ValueError(f"coupling must be finite with |coupling| < 1, got {coupling}")
        self.coupling = float(coupling)
        if not all(math.isfinite(x) and x >= 0 for x in vibration):
            raise ValueError(f"vibration must be (amplitude rad/s², frequency Hz), finite and >= 0, got {vibration}")
        self.vibration = (float(vibration[0]), float(vibration[1]))
        self.world = world
        self.robot = world.robot
        self.camera = camera
        self.model = ImageModel(self.robot, camera, eTc, bTo, points_o)
        self.desired = np.asarray(desired, dtype=float).reshape(self.model.n, 2)
        self.dt = float(dt)
        self.converged_px = float(converged_px)
        self.noise_px = float(noise_px)
        self.delay_steps = int(delay_steps)
        self.dropout = float(dropout)
        self.tracking = tracking
        self.seed = seed
        dof = self.robot.dof
        self.accel_limit = default_accel_limits(dof) if accel_limit is None else np.broadcast_to(np.asarray(accel_limit, dtype=float), (dof,)).copy()
        self.pid_rate_hz = float(pid_rate_hz)
        w = float(pid_omega)
        self.kp, self.kd, self.ki = w * w, 2.0 * w, w**3 / 10.0
        if pid_gains is not None:
            self.kp, self.ki, self.kd = (float(g) for g in pid_gains)
        self.max_point_step = float(max_point_step)
        self.min_substeps = max(1, int(min_substeps))
        self.clearance_resolution = float(clearance_resolution)
        self._dcc = Dcc(world)
        self._R = self._dcc.R  # (dof, bodies) motion bounds
        self._has_obstacles = bool(world.obstacles) or bool(world.self_collision)
        self.q0 = np.asarray(q0, dtype=float).copy()
        if self.q0.shape != (dof,):
            raise ValueError(f"q0 must have {dof} joints, got shape {self.q0.shape}")
        self.reset()

    # ---------------------------------------------------------------- construction
    @classmethod
    def from_cell(
        cls,
        cell: Cell,
        *,
        noise_px: float = 0.0,
        delay_steps: int = 0,
        dropout: float = 0.0,
        tracking: str = "ideal",
        seed: int = 0,
        target_pose: Pose | ArrayLike | None = None,
        camera_spec: CameraSpec | None = None,
        world: CollisionWorld | None = None,
        q0: ArrayLike | None = None,
        execution: ExecutionSpec | None = None,
        **kw: Any,
    ) -> Plant:
        """With ``execution`` (the realistic plant: pass ``cell.execution``) the timing, encoder
        error, camera clock and inner loop come from it (``tracking`` is then its inner loop).

        The cell's real robot, camera (``actual_camera`` or ``camera``) and target
        (``target.actual`` or ``target.estimate``); ``target_pose`` (a Pose or a (4, 4)
        bTo) and ``camera_spec`` override them. The desired image is the controller's
        (``ServoTask.from_cell(cell).desired``): what the user asked for."""
        from controller.task import ServoTask

        world = world or CollisionWorld.from_cell(cell)
        spec = camera_spec or cell.actual_camera or cell.camera
        camera = Camera.from_config(spec)
        eTc = inv_transform(spec.mount.matrix())
        if target_pose is None:
            target_pose = cell.target.actual or cell.target.estimate
        bTo = target_pose.matrix() if isinstance(target_pose, Pose) else np.asarray(target_pose, dtype=float)
        desired = ServoTask.from_cell(cell, world=world).desired
        if execution is not None:
            ex = execution
            tracking = "pid" if ex.inner_loop == "quintic-pid" else "ideal"
            kw = {
                "q_latency": ex.q_latency_s, "feature_latency": ex.feature_latency_s, "command_latency": ex.command_latency_s,
                "frame_rate": ex.frame_rate_hz, "q_noise": ex.q_noise_rad, "pid_rate_hz": ex.rate_hz,
                "pid_gains": (ex.gains.kp, ex.gains.ki, ex.gains.kd), "accel_limit": ex.accel(world.robot.dof),
                "velocity_margin": ex.velocity_margin, "tracking_tolerance": ex.tolerance(world.robot.dof), **kw,
            }
        return cls(
            world,
            camera,
            eTc,
            bTo,
            np.asarray(cell.target.points, dtype=float),
            desired,
            cell.q0 if q0 is None else q0,
            cell.mpc.dt,
            converged_px=cell.mpc.converged_px,
            noise_px=noise_px,
            delay_steps=delay_steps,
            dropout=dropout,
            tracking=tracking,
            seed=seed,
            **kw,
        )

    def reset(self, q0: ArrayLike | None = None, seed: int | None = None) -> None:
        """Back to q0 at rest, t = 0, empty ground truth, fresh random stream."""
        if q0 is not None:
            self.q0 = np.asarray(q0, dtype=float).copy()
        if seed is not None:
            self.seed = seed
        self.rng = np.random.default_rng(self.seed)
        self.q = self.q0.copy()
        self.qdot = np.zeros(self.robot.dof)
        self.t = 0.0
        self.steps = 0
        self.violations = dict.fromkeys(VIOLATION_KINDS, 0)
        self.path_length_rad = 0.0
        self.max_velocity_ratio = 0.0
        self.max_tracking_error = np.zeros(self.robot.dof)  # per joint, max |r(t) − q(t)| of the inner loop
        self.distance_queries = 0
        self.samples = 0
        self.last_truth: StepTruth | None = None
        self.last_path: tuple[Array, Array, Array] | None = None  # (times, Q, Q̇) of the last step's samples
        self._pid_integral = np.zeros(self.robot.dof)  # the inner loop's PID integral, carried across steps
        self._ref: tuple = ("hold", 0.0, self.q.copy())  # the inner loop's reference segment
        self._pending: tuple | None = None  # (t_effect, qdot, q_ref, stop) not yet in force
        self._hist_t: collections.deque[float] = collections.deque([0.0], maxlen=4096)
        self._hist_q: collections.deque[Array] = collections.deque([self.q.copy()], maxlen=4096)
        self._frame_cache: dict[int, _Frame] = {}
        self._anchor: tuple[Array, Array] | None = None  # (q, body distances) of the last evaluated sample
        self.min_clearance = math.inf
        if self._has_obstacles:
            self.min_clearance = self._clearances(self.q[None])[0]
        self._frames: collections.deque[_Frame] = collections.deque(maxlen=self.delay_steps + 1)
        self._capture()

    # ---------------------------------------------------------------- camera
    def true_features(self, q: ArrayLike | None = None) -> Array:
        """Noise-free projection (n, 2) of the actual target through the actual camera (no masking)."""
        return self.model.features(self.q if q is None else q)

    def visible(self, q: ArrayLike | None = None) -> Array:
        """(n,) bool: inside the actual image bounds and in front of the camera."""
        Pc = self.model.points_in_camera(self.q if q is None else q)
        return self.camera.in_image(self.camera.project(Pc), 0.0, Z=Pc[:, 2])

    def true_error_px(self, q: ArrayLike | None = None) -> float:
        """Mean pixel distance of the true (noise-free) features to the desired ones, over
        the points in front of the camera (nan if none)."""
        q = self.q if q is None else q
        Pc = self.model.points_in_camera(q)
        front = Pc[:, 2] > 0
        if not front.any():
            return float("nan")
        uv = self.camera.project(Pc[front])
        return float(np.linalg.norm(uv - self.desired[front], axis=1).mean())

    def _observe(self, q: Array) -> Array:
        """The features the camera reports at q: (n, 2) projected pixels, NaN for a point
        outside the image or behind the camera, then dropped (``dropout``) and noised
        (``noise_px``), in that order of random draws."""
        Pc = self.model.points_in_camera(q)
        uv = self.camera.project(Pc)
        ok = self.camera.in_image(uv, 0.0, Z=Pc[:, 2])
        n = len(uv)
        if self.dropout > 0:
            ok &= self.rng.random(n) >= self.dropout
        if self.noise_px > 0:
            uv = uv + self.rng.normal(0.0, self.noise_px, size=(n, 2))
        uv[~ok] = np.nan
        return uv

    def _capture(self) -> None:
        self._frames.append(_Frame(self._observe(self.q), self.t))

    def q_at(self, t: float) -> Array:
        """The true q at time t (the newest 1 kHz sample at or before t; t0 for earlier times)."""
        for ts, q in zip(reversed(self._hist_t), reversed(self._hist_q)):
            if ts <= t + 1e-9:
                return q.copy()
        return self._hist_q[0].copy()

    def _clock_frame(self) -> _Frame:
        k = max(0, int(math.floor((self.t - self.feature_latency) * self.frame_rate + 1e-6)))  # type: ignore[operator]
        frame = self._frame_cache.get(k)
        if frame is None:
            c = k / self.frame_rate  # type: ignore[operator]
            frame = _Frame(self._observe(self.q_at(c)), c)
            self._frame_cache = {kk: f for kk, f in self._frame_cache.items() if kk > k - 8}
            self._frame_cache[k] = frame
        return frame

    def _current_frame(self) -> _Frame:
        """The frame ``measure`` returns now: by the camera clock, or ``delay_steps`` periods old."""
        if self.frame_rate is not None:
            return self._clock_frame()
        return self._frames[0] if len(self._frames) <= self.delay_steps else self._frames[-1 - self.delay_steps]

    def measure(self) -> tuple[Array, Array, float]:
        """(q (dof,), features (n, 2) with NaN rows for untracked points, t): see the module docstring."""
        frame = self._current_frame()
        q = self.q_at(self.t - self.q_latency) if self.q_latency > 0 else self.q.copy()
        if self.q_noise > 0:
            q = q + self.rng.uniform(-self.q_noise, self.q_noise, q.shape)
        return q, frame.features.copy(), self.t

    @property
    def frame_time(self) -> float:
        """Capture time of the frame ``measure`` returns now."""
        return self._current_frame().t

    # ---------------------------------------------------------------- execution
    def apply(self, qdot: ArrayLike, dt: float | None = None, q_ref: ArrayLike | None = None) -> StepTruth:
        """Execute the command for dt seconds (default the cell's), record ground truth.

        ``q_ref``: the answer's reference (pid: reached after dt from when the command takes
        effect); None: the arm's q when it takes effect + dt·q̇, and with q̇ = 0 a brake."""
        qdot = np.asarray(qdot, dtype=float)
        dof = self.robot.dof
        if qdot.shape != (dof,):
            raise ValueError(f"qdot must have {dof} entries, got shape {qdot.shape}")
        if not np.all(np.isfinite(qdot)):
            raise ValueError(f"qdot must be finite, got {qdot}")
        dt = self.dt if dt is None else float(dt)
        if not dt > 0:
            raise ValueError(f"dt must be > 0, got {dt}")
        ref = None if q_ref is None else np.asarray(q_ref, dtype=float)
        if ref is not None and (ref.shape != (dof,) or not np.all(np.isfinite(ref))):
            raise ValueError(f"q_ref must be {dof} finite values, got {ref}")
        if self.tracking == "ideal" and self.command_latency == 0.0 and self.frame_rate is None and self.q_latency == 0.0:
            Q, V = self._ideal(qdot, dt)
        else:
            stop = ref is None and not np.any(qdot)
            self._pending = (self.t + self.command_latency, qdot.copy(), ref, stop, dt)
            Q, V = self._run(dt)
        truth = self._record(Q, V)
        times = self.t + dt * np.arange(1, len(Q) + 1) / len(Q)
        self.last_path = (times, Q, V)
        self._hist_t.extend(times.tolist())
        self._hist_q.extend(Q.copy())
        self.q = Q[-1].copy()
        self.qdot = V[-1].copy()
        self.t += dt
        self.steps += 1
        if self.frame_rate is None:
            self._capture()
        self.last_truth = truth
        return truth

    def _ideal(self, qdot: Array, dt: float) -> tuple[Array, Array]:
        dq = dt * qdot
        ell = float(self._dcc.motion(dq).max()) if self._has_obstacles else 0.0
        n = max(self.min_substeps, int(math.ceil(ell / self.max_point_step)))
        s = np.arange(1, n + 1)[:, None] / n
        Q = self.q + s * dq
        Q[-1] = self.q + dq  # exact
        return Q, np.broadcast_to(qdot, Q.shape).copy()

    def _install(self, q: Array, v: Array, t: float) -> bool:
        """Make the pending command the inner loop's reference, from the state (q, v) at t;
        False when it leaves the reference as it is: a stop while the arm already brakes
        or holds continues that brake (restarting it would begin a new ramp at zero
        deceleration every period and let the arm glide on)."""
        assert self._pending is not None
        _, qdot, ref, stop, T = self._pending
        self._pending = None
        if stop and self._ref[0] in ("brake", "hold"):
            return False
        if stop:
            b = brake_accel(self.accel_limit, self.velocity_margin)
            Tb = brake_time(v, b)
            self._ref = ("brake", t, q.copy(), v.copy(), Tb) if Tb > 0 else ("hold", t, q.copy())
        elif self.tracking == "ideal":
            self._ref = ("line", t, q.copy(), qdot)
        else:
            r1 = q + T * qdot if ref is None else ref
            self._ref = ("quintic", t, _quintic(q, v, r1, qdot, T), T, r1, qdot)
        return True

    def _reference(self, t: float) -> tuple[Array, Array, Array]:
        kind = self._ref[0]
        z = np.zeros(self.robot.dof)
        if kind == "quintic":
            _, t0, c, T, r1, v1 = self._ref
            tau = t - t0
            if tau <= T:
                return _quintic_eval(c, tau)
            return r1 + (tau - T) * v1, v1, z
        if kind == "line":
            _, t0, q0, v0 = self._ref
            return q0 + (t - t0) * v0, v0, z
        if kind == "brake":
            _, t0, q0, v0, Tb = self._ref
            sig = (t - t0) / Tb
            p, vs = brake_fraction(sig)
            s1 = 30.0 * sig**2 - 60.0 * sig**3 + 30.0 * sig**4 if sig < 1.0 else 0.0
            return q0 + v0 * Tb * p, v0 * vs, -v0 * s1 / Tb
        return self._ref[2], z, z

    def _run(self, dt: float) -> tuple[Array, Array]:
        """The inner loop for dt at ``pid_rate_hz`` (pid: PID on the reference; ideal: q = reference)."""
        n = max(1, int(round(dt * self.pid_rate_hz)))
        h = dt / n
        q, v = self.q.copy(), self.qdot.copy()
        integ = self._pid_integral
        amax = self.accel_limit
        kp, kd, ki = self.kp, self.kd, self.ki
        Q = np.empty((n, q.size))
        V = np.empty((n, q.size))
        E = np.zeros((n, q.size))  # the inner loop's error r − q at each tick
        for i in range(n):
            tau = self.t + i * h
            if self._pending is not None and tau >= self._pending[0] - 1e-9 and self._install(q, v, tau):
                integ = np.zeros_like(q)  # the reference is re-anchored; old error means nothing
            if self.tracking == "ideal":
                r, rd, _ = self._reference(tau + h)
                q, v = r.copy(), rd.copy()
            else:
                r, rd, rdd = self._reference(tau)
                e = E[i] = r - q
                u = rdd + kp * e + kd * (rd - v) + ki * integ
                a = np.minimum(np.maximum(u, -amax), amax)
                integ = np.where(np.abs(u) < amax, integ + h * e, integ)  # anti-windup
                if self.coupling:
                    a = a + self.coupling * (a.sum() - a) / max(a.size - 1, 1)
                if self.friction:
                    a = a - self.friction * np.tanh(v / 1e-2)
                if self.vibration[0]:
                    a = a + self.vibration[0] * np.sin(2 * np.pi * self.vibration[1] * tau + np.arange(a.size) * np.pi / 3)
                v = v + h * a
                q = q + h * v
            Q[i], V[i] = q, v
        self._pid_integral = integ
        self.max_tracking_error = np.maximum(self.max_tracking_error, np.abs(E).max(axis=0))
        return Q, V

    # ---------------------------------------------------------------- ground truth
    def _clearances(self, Q: Array) -> Array:
        """Distances at the samples Q (M, dof); samples the motion bound proves harmless
        (no collision, cannot lower the minimum by more than the resolution) are +inf."""
        out = np.full(len(Q), np.inf)
        skip_ok = not self.world.self_collision
        res = self.clearance_resolution
        for i, q in enumerate(Q):
            if skip_ok and self._anchor is not None:
                qa, da = self._anchor
                lower = float(np.min(da - np.abs(q - qa) @ self._R))
                if lower > 0.0 and lower >= self.min_clearance - res:
                    continue
            d = self.world.body_distances(q)
            self.distance_queries += 1
            self._anchor = (q.copy(), d)
            out[i] = float(d.min())
            self.min_clearance = min(self.min_clearance, out[i])
        return out

    def _record(self, Q: Array, V: Array) -> StepTruth:
        rob = self.robot
        q0 = self.distance_queries
        joint = bool(np.any(Q < rob.lower - JOINT_TOL) or np.any(Q > rob.upper + JOINT_TOL))
        ratio = float(np.max(np.abs(V) / rob.velocity_limit))
        velocity = ratio > 1.0 + VELOCITY_RTOL
        Pc = self.model.points_in_camera_batch(Q)
        uv = self.camera.project(Pc)
        fov = not bool(np.all(self.camera.in_image(uv, 0.0, Z=Pc[..., 2])))
        step_min = math.inf
        if self._has_obstacles:
            step_min = float(self._clearances(Q).min())
        collision = step_min <= 0.0
        flags = {"joint": joint, "velocity": velocity, "fov": fov, "collision": collision}
        for k, hit in flags.items():
            self.violations[k] += int(hit)
        self.max_velocity_ratio = max(self.max_velocity_ratio, ratio)
        self.path_length_rad += float(np.linalg.norm(np.diff(np.vstack([self.q, Q]), axis=0), axis=1).sum())
        self.samples += len(Q)
        return StepTruth(step_min, flags, ratio, len(Q), self.distance_queries - q0)

    def summary(self, converged: bool) -> dict[str, Any]:
        """The ground truth of the run so far, with the keys of ``servoplan sim --json``.

        ``min_clearance_m`` is +inf when the cell has no obstacles (JSON writers turn it
        into null); ``final_error_px`` is the true, noise-free error."""
        return {
            "converged": bool(converged),
            "steps": int(self.steps),
            "final_error_px": self.true_error_px(),
            "min_clearance_m": float(self.min_clearance),
            "violations": {k: int(v) for k, v in self.violations.items()},
            "time_s": float(self.t),
            "path_length_rad": float(self.path_length_rad),
            "max_velocity_ratio": float(self.max_velocity_ratio),
            "max_tracking_error_rad": float(self.max_tracking_error.max()),
            "max_tracking_ratio": self.tracking_ratio(),
            "tracking": self.tracking,
            "plant": self.describe(),
        }

    def tracking_ratio(self) -> float | None:
        """max over joints of (worst |r(t) − q(t)| of the inner loop) / (the cell's
        ``tracking_tolerance_rad``): at most 1 when the inner loop kept its promise; None
        without a PID loop or a tolerance to compare with."""
        if self.tracking != "pid" or self.tracking_tolerance is None:
            return None
        tol = np.broadcast_to(self.tracking_tolerance, self.max_tracking_error.shape)
        with np.errstate(divide="ignore", invalid="ignore"):
            r = np.where(tol > 0, self.max_tracking_error / tol, np.where(self.max_tracking_error > 0, np.inf, 0.0))
        return float(r.max())

    def describe(self) -> dict[str, Any]:
        """The plant's execution parameters (the JSON's ``plant``)."""
        return {
            "kind": "ideal" if self.tracking == "ideal" and not (self.q_latency or self.command_latency or self.frame_rate) else "realistic",
            "tracking": self.tracking, "q_latency_s": self.q_latency, "feature_latency_s": self.feature_latency,
            "command_latency_s": self.command_latency, "frame_rate_hz": self.frame_rate, "q_noise_rad": self.q_noise, "friction_rad_s2": self.friction, "coupling": self.coupling, "vibration": list(self.vibration),
            "rate_hz": self.pid_rate_hz if self.tracking == "pid" else None, "noise_px": self.noise_px, "dropout": self.dropout,
            "delay_steps": self.delay_steps,
        }


def _quintic(p0: Array, v0: Array, p1: Array, v1: Array, T: float) -> Array:
    """Coefficients (6, dof) of p(t) = Σ c_i tⁱ with p, ṗ given at 0 and T and p̈ = 0 at both."""
    d = p1 - p0
    c3 = (20 * d - (8 * v1 + 12 * v0) * T) / (2 * T**3)
    c4 = (30 * (-d) + (14 * v1 + 16 * v0) * T) / (2 * T**4)
    c5 = (12 * d - 6 * (v1 + v0) * T) / (2 * T**5)
    z = np.zeros_like(p0)
    return np.stack([p0, v0, z, c3, c4, c5])


def _quintic_eval(c: Array, t: float) -> tuple[Array, Array, Array]:
    p = c[0] + t * (c[1] + t * (c[2] + t * (c[3] + t * (c[4] + t * c[5]))))
    v = c[1] + t * (2 * c[2] + t * (3 * c[3] + t * (4 * c[4] + t * 5 * c[5])))
    a = 2 * c[2] + t * (6 * c[3] + t * (12 * c[4] + t * 20 * c[5]))
    return p, v, a


def controller_cell(cell: Cell, plant: str) -> Cell:
    """The cell as the controller should see it for ``plant``: the realistic plant executes
    the cell's ``[execution]``; with ``"ideal"`` the controller is told so (no latency, exact
    execution), which reproduces the segment-certified controller of before."""
    if plant not in PLANTS:
        raise ValueError(f"plant must be one of {', '.join(PLANTS)}, got {plant!r}")
    return cell if plant == "realistic" else cell.model_copy(update={"execution": ExecutionSpec.ideal()})


def make_plant(cell: Cell, plant: str = "realistic", **kw: Any) -> Plant:
    """``"realistic"``: ``Plant.from_cell(cell, execution=cell.execution)`` (latency, encoder
    error, 30 fps camera with one frame of delay, quintic-PID at 1 kHz); ``"ideal"``: q += dt·q̇."""
    if plant not in PLANTS:
        raise ValueError(f"plant must be one of {', '.join(PLANTS)}, got {plant!r}")
    if plant == "ideal":
        return Plant.from_cell(cell, **kw)
    kw.setdefault("friction", REALISTIC_FRICTION)
    kw.setdefault("coupling", REALISTIC_COUPLING)
    kw.setdefault("vibration", REALISTIC_VIBRATION)
    return Plant.from_cell(cell, execution=cell.execution, **kw)
