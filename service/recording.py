"""Session recordings with rerun: one ``.rrd`` file per session, replayable in the viewer.

Each session writes through its own ``rr.RecordingStream`` (never the global one) into
``<recordings>/<session-id>.rrd``. Steps come in batches (``SessionRecorder.log_steps``,
fed by ``service.record_worker``, which flushes after every batch: a killed service loses
at most the last half second); ``log_steps`` flushes on its own at least every
``flush_every_s`` for callers that log step by step. Timelines: ``step`` (sequence) and
``t`` (session time).

Entities:

- ``image/*``: the camera image plane with its bounds, the desired features, the tracked
  features, the lost ones (at their last known place), the MPC's predicted paths;
- ``world/*``: obstacles, the robot's collision shapes posed, the camera frustum, the
  target (estimate), the predicted tool path; a roadmap session's corridor
  (``world/corridor/path``, ``world/corridor/waypoints``: its waypoints as tool positions,
  logged at the step that first follows it: joint-space boxes have no picture in 3-D);
- ``series/*``: joints (``series/joints/q``, one line per joint) and velocities against
  their limits, the current box as per-joint intervals (``box_lo``, ``box_hi``), pixel
  error, MPC cost, solve time, clearance, iterations; the corridor box in use, the progress
  along the corridor and its length (``series/corridor/*``, at the steps following one);
- ``log``: status changes and stop reasons; the corridor's planning events and each new
  corridor's joint-space waypoints.

A blueprint lays these out so the replay opens ready to read.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from controller.step import StepResult
from controller.task import ServoTask
from planner.transforms import Array

APP_ID = "servoplan"
#: (step index, t, q, features, result) or, with the image's capture time, (..., features_t)
StepRow = tuple[int, float, Array, Array, StepResult] | tuple[int, float, Array, Array, StepResult, float | None]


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


def _stacked(strips: list[Array]) -> Array | list[Array]:
    """Strips of one length as one (n, length, dim) array: rerun converts that in one call,
    a list strip by strip (a quarter of a batch's CPU went there); strips of several
    lengths stay a list."""
    if strips and all(a.shape == strips[0].shape for a in strips):
        return np.stack(strips)
    return strips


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
        rec.log("series/corridor/box", rr.SeriesPoints(names=["corridor box in use"], marker_sizes=2.0), static=True)
        rec.log("series/corridor/progress_rad", rr.SeriesLines(names=["progress along the corridor [rad]"]), static=True)
        rec.log("series/corridor/length_rad", rr.SeriesLines(names=["corridor length [rad]"], widths=0.5), static=True)
        cam = task.camera
        rec.log("world/camera/image", rr.Pinhole(image_from_camera=cam.matrix, width=cam.width, height=cam.height, image_plane_distance=0.05), static=True)
        rec.log("log", rr.TextLog(f"session {self.session_id}: cell {cell.name}, {task.robot.dof} joints, {task.n_points} points", level="INFO"), static=False)

    # -------------------------------------------------------------------- steps
    def log_step(self, step_index: int, t: float, q: Array, features: Array, result: StepResult, features_t: float | None = None) -> None:
        """One step: ``log_steps`` of a batch of one."""
        self.log_steps([(step_index, t, q, features, result, features_t)])

    def log_steps(self, steps: Sequence[StepRow]) -> None:
        """A batch of consecutive steps ``(step_index, t, q, features, result[, features_t])``, in step order,
        written column-wise: one ``rr.send_columns`` per entity for the whole batch (rerun's
        cost is per call, not per row: a batch of 50 steps costs about what one step did).

        Every step gets the same rows on timelines ``step`` and ``t`` as with one ``rr.log``
        per entity and step: features, lost features (at their last known place),
        predictions, robot, camera, joints, velocities, box, servo series, the image's capture
        time ``inputs/features_t`` on the steps that gave one (the input the servo extrapolated
        the features from, so the recording holds every input of a step; outside the plotted
        views: it is an absolute time), status changes,
        the corridor (box in use, progress, new corridors, planning events); joint and
        velocity limits every 25th step. The stream's time is left at the last step
        (``log_event`` after a batch is stamped with it)."""
        if self.closed or not steps:
            return
        rec, task = self.rec, self.task
        robot, world = task.robot, task.world
        n_pts = task.n_points
        idx = np.array([int(s[0]) for s in steps], dtype=np.int64)
        ts = np.array([float(s[1]) for s in steps])
        Q = np.array([np.asarray(s[2], dtype=float) for s in steps])
        results = [s[4] for s in steps]
        N = len(steps)
        ns = np.round(ts * 1e9).astype("timedelta64[ns]")  # as ``set_time(duration=seconds)`` rounds
        every = [rr.TimeColumn("step", sequence=idx), rr.TimeColumn("t", duration=ns)]

        def at(mask: list[bool]) -> list[rr.TimeColumn]:
            sel = np.flatnonzero(mask)
            return [rr.TimeColumn("step", sequence=idx[sel]), rr.TimeColumn("t", duration=ns[sel])]

        def send(path: str, times: list[rr.TimeColumn], *columns: Any) -> None:
            rr.send_columns(path, indexes=times, columns=[c for group in columns for c in group], recording=rec)

        # image plane: tracked features, lost ones at their last known place, predicted paths
        feat_pos, feat_n, lost_pos, lost_n, strips, strips_n, has_pred = [], [], [], [], [], [], []
        for s, r in zip(steps, results):
            f = np.asarray(s[3], dtype=float)
            ok = np.all(np.isfinite(f), axis=1)
            self._last_seen[ok] = f[ok]
            lost = ~ok & np.all(np.isfinite(self._last_seen), axis=1)
            feat_pos.append(f[ok])
            feat_n.append(int(ok.sum()))
            lost_pos.append(self._last_seen[lost])
            lost_n.append(int(lost.sum()))
            has_pred.append(r.prediction_uv is not None)
            if r.prediction_uv is not None:
                got = [r.prediction_uv[:, j, :] for j in range(n_pts) if ok[j]]
                strips += got
                strips_n.append(len(got))
        send("image/features", every, rr.Points2D.columns(positions=np.concatenate(feat_pos).reshape(-1, 2)).partition(feat_n),
             rr.Points2D.columns(colors=[[30, 110, 230]] * N, radii=[3.0] * N))
        n_lost = sum(lost_n)
        send("image/lost", every, rr.Points2D.columns(positions=np.concatenate(lost_pos).reshape(-1, 2), labels=["lost"] * n_lost).partition(lost_n),
             rr.Points2D.columns(colors=[[250, 160, 0]] * N, radii=[5.0] * N))
        if any(has_pred):
            k = len(strips_n)
            send("image/prediction", at(has_pred), rr.LineStrips2D.columns(strips=_stacked(strips)).partition(strips_n),
                 rr.LineStrips2D.columns(colors=[[120, 120, 255]] * k, radii=[1.0] * k))

        # the cell: the robot's capsules posed, the camera, the predicted tool path
        caps = [(i, bs.shape) for i, bs in enumerate(world.shapes) if bs.shape.kind == "capsule"]
        if caps:
            ci = [i for i, _ in caps]
            poses = world.shape_poses(Q)[:, ci]  # (N, n_caps, 4, 4)
            half = np.array([c.size[1] / 2 for _, c in caps])
            starts = poses[..., :3, 3] - poses[..., :3, 2] * half[None, :, None]
            nc = len(caps)
            send("world/robot", every,
                 rr.Capsules3D.columns(lengths=np.tile([c.size[1] for _, c in caps], N), radii=np.tile([c.size[0] for _, c in caps], N),
                                       translations=starts.reshape(-1, 3), quaternions=_quat_xyzw(poses[..., :3, :3]).reshape(-1, 4)).partition([nc] * N),
                 rr.Capsules3D.columns(colors=[[200, 200, 210]] * N))
        Tc = np.array([task.model.camera_pose(q) for q in Q])
        send("world/camera", every, rr.Transform3D.columns(translation=Tc[:, :3, 3], quaternion=_quat_xyzw(Tc[:, :3, :3])))
        with_q = [r.prediction_q is not None for r in results]
        if any(with_q):
            tools = [robot.fk(r.prediction_q)[:, :3, 3] for r in results if r.prediction_q is not None]
            k = len(tools)
            send("world/prediction", at(with_q), rr.LineStrips3D.columns(strips=_stacked(tools)), rr.LineStrips3D.columns(colors=[[120, 120, 255]] * k, radii=[0.002] * k))

        # series
        dof = robot.dof
        send("series/joints/q", every, rr.Scalars.columns(scalars=Q.reshape(-1)).partition([dof] * N))
        send("series/velocity/qd", every, rr.Scalars.columns(scalars=np.concatenate([np.asarray(r.qdot, dtype=float) for r in results])).partition([dof] * N))
        boxed = [r.region is not None for r in results]
        if any(boxed):
            k = sum(boxed)
            for side, path in ((0, "series/joints/box_lo"), (1, "series/joints/box_hi")):
                send(path, at(boxed), rr.Scalars.columns(scalars=np.concatenate([np.asarray(r.region[side], dtype=float) for r in results if r.region is not None])).partition([dof] * k))
        limits = [int(i) % 25 == 0 for i in idx]
        if self._limits_pending:
            limits[0] = True
            self._limits_pending = False
        if any(limits):
            k = sum(limits)
            send("series/joints/limits", at(limits), rr.Scalars.columns(scalars=np.tile(np.concatenate([robot.lower, robot.upper]), k)).partition([2 * dof] * k))
            send("series/velocity/limits", at(limits), rr.Scalars.columns(scalars=np.tile(np.concatenate([-robot.velocity_limit, robot.velocity_limit]), k)).partition([2 * dof] * k))

        def finite(x: float) -> float:
            return float(x) if np.isfinite(x) else float("nan")

        series = {
            "error_px": [finite(r.error_px) for r in results],
            "cost": [finite(r.cost) for r in results],
            "solve_ms": [float(r.timings.get("total_ms", np.nan)) for r in results],
            "iterations": [float(r.iterations) for r in results],
            "clearance_m": [float(np.min(world.body_distances(q))) for q in Q],
        }
        for name, values in series.items():
            send(f"series/servo/{name}", every, rr.Scalars.columns(scalars=values))
        captured = [s[5] if len(s) > 5 else None for s in steps]
        if any(c is not None for c in captured):
            send("inputs/features_t", at([c is not None for c in captured]), rr.Scalars.columns(scalars=[float(c) for c in captured if c is not None]))

        # the corridor (roadmap sessions): the box in use and the progress at each step following
        # it; a newly planned one's waypoints as tool positions in 3-D and joint values in the log
        on = ["corridor_box" in (r.extra or {}) for r in results]
        if any(on):
            mine = [r.extra for r in results if "corridor_box" in (r.extra or {})]
            for key, name in (("corridor_box", "box"), ("corridor_progress_rad", "progress_rad"), ("corridor_length_rad", "length_rad")):
                send(f"series/corridor/{name}", at(on), rr.Scalars.columns(scalars=[float(e[key]) for e in mine]))
        planned = [r.extra is not None and "corridor_new" in r.extra for r in results]
        for k in np.flatnonzero(planned):
            W = np.asarray(results[k].extra["corridor_new"], dtype=float)
            tool = robot.fk(W)[:, :3, 3]
            rec.set_time("step", sequence=int(idx[k]))
            rec.set_time("t", duration=float(ts[k]))
            rec.log("world/corridor/path", rr.LineStrips3D([tool], colors=[[230, 150, 30]], radii=0.003))
            rec.log("world/corridor/waypoints", rr.Points3D(tool, colors=[[230, 150, 30]], radii=0.008, labels=[f"w{j}" for j in range(len(W))]))
            rows = "; ".join(f"w{j} " + " ".join(f"{x:.4f}" for x in w) for j, w in enumerate(W))
            rec.log("log", rr.TextLog(f"step {int(idx[k])}: corridor of {len(W)} waypoints (joint space, rad): {rows}", level="INFO"))
        event_rows = [(i, e) for i, r in zip(idx, results) for e in (r.extra or {}).get("corridor_events", [])]
        if event_rows:
            ev = [int(i) for i, _ in event_rows]
            evt = [ts[int(np.flatnonzero(idx == i)[0])] for i in ev]
            send("log", [rr.TimeColumn("step", sequence=ev), rr.TimeColumn("t", duration=np.round(np.array(evt) * 1e9).astype("timedelta64[ns]"))],
                 rr.TextLog.columns(text=[f"step {i}: corridor {e}" for i, e in event_rows], level=["INFO"] * len(event_rows)))

        changed, texts, levels = [], [], []
        for i, r in zip(idx, results):
            status = f"{r.status}:{r.reason}"
            changed.append(status != self._last_status)
            if changed[-1]:
                detail = r.extra.get("detail", "") if r.extra else ""
                texts.append(f"step {int(i)}: {r.status} {r.reason} {detail}".strip())
                levels.append("WARN" if r.status == "stopped" else "INFO")
                self._last_status = status
        if texts:
            send("log", at(changed), rr.TextLog.columns(text=texts, level=levels))
        rec.set_time("step", sequence=int(idx[-1]))
        rec.set_time("t", duration=float(ts[-1]))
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
            self._last_flush = time.monotonic()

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
