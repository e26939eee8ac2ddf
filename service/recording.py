"""Session recordings with rerun: one ``.rrd`` file per session, replayable in the viewer.

Each session writes through its own ``rr.RecordingStream`` (never the global one) into
``<recordings>/<session-id>.rrd``, flushed at least once a second so a killed service
loses at most the last second. Timelines: ``step`` (sequence) and ``t`` (session time).

Entities:

- ``image/*``: the camera image plane with its bounds, the desired features, the tracked
  features, the lost ones (at their last known place), the MPC's predicted paths;
- ``world/*``: obstacles, the robot's collision shapes posed, the camera frustum, the
  target (estimate), the predicted tool path;
- ``series/*``: joints (``series/joints/q``, one line per joint) and velocities against
  their limits, the current box as per-joint intervals (``box_lo``, ``box_hi``), pixel
  error, MPC cost, solve time, clearance, iterations;
- ``log``: status changes and stop reasons.

A blueprint lays these out so the replay opens ready to read.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from controller.step import StepResult
from controller.task import ServoTask
from planner.transforms import Array

APP_ID = "servoplan"


def _quat_xyzw(R: Array) -> Array:
    """Unit quaternions (x, y, z, w) of rotation matrices (..., 3, 3), vectorised."""
    R = np.asarray(R, dtype=float)
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    w = np.sqrt(np.maximum(0.0, 1.0 + m00 + m11 + m22)) / 2.0
    x = np.sqrt(np.maximum(0.0, 1.0 + m00 - m11 - m22)) / 2.0
    y = np.sqrt(np.maximum(0.0, 1.0 - m00 + m11 - m22)) / 2.0
    z = np.sqrt(np.maximum(0.0, 1.0 - m00 - m11 + m22)) / 2.0
    x = np.copysign(x, R[..., 2, 1] - R[..., 1, 2])
    y = np.copysign(y, R[..., 0, 2] - R[..., 2, 0])
    z = np.copysign(z, R[..., 1, 0] - R[..., 0, 1])
    q = np.stack([x, y, z, w], axis=-1)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def log_obstacles(rec: rr.RecordingStream, obstacles: list, path: str = "world/obstacles") -> None:
    """A cell's obstacles as static 3-D shapes (boxes, spheres, cylinders, capsules)."""
    colour = [150, 120, 90]
    by_kind: dict[str, list] = {}
    for o in obstacles:
        by_kind.setdefault(o.shape, []).append(o)
    for kind, obs in by_kind.items():
        mats = np.array([o.pose.matrix() for o in obs])
        quats = _quat_xyzw(mats[:, :3, :3])
        labels = [o.name for o in obs]
        if kind == "box":
            arch = rr.Boxes3D(centers=mats[:, :3, 3], half_sizes=[np.asarray(o.size) / 2 for o in obs], quaternions=quats, labels=labels, colors=colour)
        elif kind == "sphere":
            arch = rr.Ellipsoids3D(centers=mats[:, :3, 3], half_sizes=[[o.size[0]] * 3 for o in obs], labels=labels, colors=colour)
        elif kind == "cylinder":
            arch = rr.Cylinders3D(lengths=[o.size[1] for o in obs], radii=[o.size[0] for o in obs], centers=mats[:, :3, 3], quaternions=quats, labels=labels, colors=colour)
        else:
            starts = mats[:, :3, 3] - mats[:, :3, 2] * np.array([o.size[1] / 2 for o in obs])[:, None]
            arch = rr.Capsules3D(lengths=[o.size[1] for o in obs], radii=[o.size[0] for o in obs], translations=starts, quaternions=quats, labels=labels, colors=colour)
        rec.log(f"{path}/{kind}", arch, static=True)


def blueprint(dof: int) -> rrb.Blueprint:
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial2DView(origin="image", name="camera image"),
                rrb.TextLogView(origin="log", name="events"),
                row_shares=[3, 1],
            ),
            rrb.Spatial3DView(origin="world", name="cell"),
            rrb.Vertical(
                rrb.TimeSeriesView(origin="series/joints", name="joints, limits and box [rad]"),
                rrb.TimeSeriesView(origin="series/velocity", name="joint velocities and limits [rad/s]"),
                rrb.TimeSeriesView(origin="series/servo", name="error px, cost, solve ms, clearance, iterations"),
            ),
            column_shares=[3, 3, 2],
        ),
        collapse_panels=True,
    )


def release_streams() -> None:
    """Drop the native side of every rerun stream no Python object holds any more."""
    from rerun import bindings

    bindings.flush_and_cleanup_orphaned_recordings()


def save_with_blueprint(rec: rr.RecordingStream, path: Path, bp: rrb.Blueprint) -> None:
    """``rec.save(path, default_blueprint=bp)`` without leaking the blueprint stream.

    rerun's ``save`` builds the blueprint in a stream of its own whose memory sink refers
    back to that stream, so the stream is never orphaned and its two threads live as long
    as the process. The same steps here, with the blueprint stream disconnected once its
    messages are in the file (rerun-sdk 0.41, pinned; on an API change this falls back to
    the plain ``save``, and the thread-bound test says so)."""
    from rerun import bindings
    from rerun.recording_stream import RecordingStream

    try:
        native = bindings.new_blueprint(application_id=APP_ID, make_default=False, make_thread_default=False, default_enabled=True)
        stream = RecordingStream._from_native(native)
        stream.set_time("blueprint", sequence=0)
        bp.to_blueprint()._log_to_stream(stream)
        memory = stream.memory_recording()
    except (AttributeError, TypeError):  # pragma: no cover - another rerun version
        rec.save(str(path), default_blueprint=bp)
        return
    try:
        bindings.save(path=str(path), default_blueprint=memory.storage, recording=rec.to_native(), write_footer=True)
    finally:
        stream.disconnect()
        del memory, stream, native


class SessionRecorder:
    def __init__(self, path: Path, task: ServoTask, session_id: str, flush_every_s: float = 0.5) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.task = task
        self.session_id = session_id
        self.flush_every_s = flush_every_s
        self._last_flush = time.monotonic()
        self._last_status = ""
        self._last_seen: Array = np.full((task.n_points, 2), np.nan)
        self._limits_pending = True
        self.rec = rr.RecordingStream(APP_ID, recording_id=session_id)
        save_with_blueprint(self.rec, self.path, blueprint(task.robot.dof))
        self._log_static()
        self.rec.flush()
        self.closed = False

    # ------------------------------------------------------------------ static
    def _log_static(self) -> None:
        rec, task = self.rec, self.task
        cell = task.cell
        umin, umax, vmin, vmax = task.camera.bounds
        rec.log("image/bounds", rr.Boxes2D(mins=[umin, vmin], sizes=[umax - umin, vmax - vmin], colors=[128, 128, 128]), static=True)
        rec.log("image/desired", rr.Points2D(task.desired, colors=[220, 40, 40], radii=4.0, labels=[f"p*{j + 1}" for j in range(task.n_points)]), static=True)
        log_obstacles(rec, cell.obstacles)
        rec.log("world/target", rr.Points3D(task.model.points_b, colors=[40, 180, 40], radii=0.004), static=True)
        dof = task.robot.dof
        joints = [f"q{j + 1}" for j in range(dof)]
        rec.log("series/joints/q", rr.SeriesLines(names=joints), static=True)
        rec.log("series/velocity/qd", rr.SeriesLines(names=[f"q̇{j + 1}" for j in range(dof)]), static=True)
        rec.log("series/joints/box_lo", rr.SeriesLines(names=[f"box lo {n}" for n in joints], widths=0.5), static=True)
        rec.log("series/joints/box_hi", rr.SeriesLines(names=[f"box hi {n}" for n in joints], widths=0.5), static=True)
        rec.log("series/joints/limits", rr.SeriesPoints(names=[f"lower {n}" for n in joints] + [f"upper {n}" for n in joints], marker_sizes=1.0), static=True)
        rec.log("series/velocity/limits", rr.SeriesPoints(names=[f"-max {n}" for n in joints] + [f"+max {n}" for n in joints], marker_sizes=1.0), static=True)
        cam = task.camera
        rec.log("world/camera/image", rr.Pinhole(image_from_camera=cam.matrix, width=cam.width, height=cam.height, image_plane_distance=0.05), static=True)
        rec.log("log", rr.TextLog(f"session {self.session_id}: cell {cell.name}, {task.robot.dof} joints, {task.n_points} points", level="INFO"), static=False)

    # -------------------------------------------------------------------- steps
    def log_step(self, step_index: int, t: float, q: Array, features: Array, result: StepResult) -> None:
        if self.closed:
            return
        rec, task = self.rec, self.task
        robot = task.robot
        rec.set_time("step", sequence=int(step_index))
        rec.set_time("t", duration=float(t))
        features = np.asarray(features, dtype=float)
        ok = np.all(np.isfinite(features), axis=1)
        self._last_seen[ok] = features[ok]
        rec.log("image/features", rr.Points2D(features[ok], colors=[30, 110, 230], radii=3.0))
        lost = ~ok & np.all(np.isfinite(self._last_seen), axis=1)
        rec.log("image/lost", rr.Points2D(self._last_seen[lost], colors=[250, 160, 0], radii=5.0, labels=["lost"] * int(lost.sum())))
        if result.prediction_uv is not None:
            strips = [result.prediction_uv[:, j, :] for j in range(task.n_points) if ok[j]]
            rec.log("image/prediction", rr.LineStrips2D(strips, colors=[120, 120, 255], radii=1.0))

        world = task.world
        poses = world.shape_poses(q)
        shapes = world.shapes
        caps = [(i, bs.shape) for i, bs in enumerate(shapes) if bs.shape.kind == "capsule"]
        if caps:
            starts = [poses[i][:3, 3] - poses[i][:3, 2] * s.size[1] / 2 for i, s in caps]
            rec.log(
                "world/robot",
                rr.Capsules3D(
                    lengths=[s.size[1] for _, s in caps],
                    radii=[s.size[0] for _, s in caps],
                    translations=starts,
                    quaternions=_quat_xyzw(poses[[i for i, _ in caps], :3, :3]),
                    colors=[200, 200, 210],
                ),
            )
        Tc = task.model.camera_pose(q)
        rec.log("world/camera", rr.Transform3D(translation=Tc[:3, 3], quaternion=rr.Quaternion(xyzw=_quat_xyzw(Tc[:3, :3]))))
        if result.prediction_q is not None:
            tool = robot.fk(result.prediction_q)[:, :3, 3]
            rec.log("world/prediction", rr.LineStrips3D([tool], colors=[120, 120, 255], radii=0.002))

        rec.log("series/joints/q", rr.Scalars(q))
        rec.log("series/velocity/qd", rr.Scalars(result.qdot))
        if result.region is not None:
            rec.log("series/joints/box_lo", rr.Scalars(result.region[0]))
            rec.log("series/joints/box_hi", rr.Scalars(result.region[1]))
        if step_index % 25 == 0 or self._limits_pending:
            rec.log("series/joints/limits", rr.Scalars(np.concatenate([robot.lower, robot.upper])))
            rec.log("series/velocity/limits", rr.Scalars(np.concatenate([-robot.velocity_limit, robot.velocity_limit])))
            self._limits_pending = False
        rec.log("series/servo/error_px", rr.Scalars(result.error_px if np.isfinite(result.error_px) else np.nan))
        rec.log("series/servo/cost", rr.Scalars(result.cost if np.isfinite(result.cost) else np.nan))
        rec.log("series/servo/solve_ms", rr.Scalars(float(result.timings.get("total_ms", np.nan))))
        rec.log("series/servo/iterations", rr.Scalars(float(result.iterations)))
        rec.log("series/servo/clearance_m", rr.Scalars(float(np.min(world.body_distances(q)))))

        status = f"{result.status}:{result.reason}"
        if status != self._last_status:
            level = "WARN" if result.status == "stopped" else "INFO"
            detail = result.extra.get("detail", "") if result.extra else ""
            rec.log("log", rr.TextLog(f"step {step_index}: {result.status} {result.reason} {detail}".strip(), level=level))
            self._last_status = status
        now = time.monotonic()
        if now - self._last_flush >= self.flush_every_s:
            rec.flush()
            self._last_flush = now

    def log_event(self, text: str, level: str = "info") -> None:
        if not self.closed:
            self.rec.log("log", rr.TextLog(text, level=level.upper()))

    def flush(self) -> None:
        if not self.closed:
            self.rec.flush()

    def close(self) -> None:
        """Finish the file (footer) and release the stream's native threads and buffers.

        rerun keeps every Python-created ``RecordingStream`` alive on its side (its batcher
        and writer threads keep running after ``disconnect()``) until it is dropped there:
        ``flush_and_cleanup_orphaned_recordings`` drops every stream no Python object refers
        to any more, this one and the blueprint stream ``save()`` made. Without it each
        recorded session left 4 OS threads and ~2 MB behind for the life of the process."""
        if self.closed:
            return
        self.closed = True
        rec, self.rec = self.rec, None
        rec.flush()
        rec.disconnect()
        del rec
        release_streams()


def snapshot(path: Path, out: Path) -> Path:
    """A consistent, verifiable copy of a recording that is still being written or whose
    writer died (no footer yet): rerun's own ``rrd optimize`` re-encodes what is there."""
    import subprocess
    import sys

    exe = Path(sys.executable).parent / "rerun"
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out, "wb") as fh:
        r = subprocess.run([str(exe) if exe.exists() else "rerun", "rrd", "optimize", str(path)], stdout=fh, stderr=subprocess.PIPE, text=False, timeout=300)
    if r.returncode != 0:
        raise RuntimeError(f"{path}: rerun could not read the recording: {r.stderr.decode(errors='replace').strip().splitlines()[-1:]}")
    return out
