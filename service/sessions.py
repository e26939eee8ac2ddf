"""Servo sessions: one cell, one controller state, one lock, one recording each.

A session is created from a cell (a bundled name, or an inline object validated by the
same schema as cell files) and an optional roadmap id that must have been built for that
cell. It holds a ``ServoTask``, the ``Regions`` of its roadmap, the goal configuration
(IK of the desired camera pose, when the cell gives one and IK finds one) and an
``MpcServo``: the controller that enforces the safety invariant. The service adds no
algorithm; it validates, serializes, times, records and answers.

Concurrency: each session has a lock; the app admits at most one step per session at a
time (``service.admission``: a second step sent while one is in flight is refused at once,
``SessionBusy``), so the lock is contended only by delete and the watchdog (a step waits for
it up to ``lock_timeout_s``, then ``SessionBusy``). Refusals are domain errors
(``service.errors``); ``service.http_errors`` says how HTTP answers them. Steps of different sessions run in parallel threads.

Watchdog: a session that has not been stepped for ``watchdog_s`` (counted from its last
answered step, or from its creation) is halted: its recording is closed, its controller
released, and every later step is answered ``status="stopped", reason="halted"`` with a
detail. A halted session does not count against ``max_sessions``; it stays inspectable
until it is deleted (or forgotten after ``halted_ttl_s``). Halting is sticky: a cell
controller that lost contact must stop the robot and create a new session.

Grown regions (opt-in per session, ``grow_regions``): the manager keeps one
``planner.grown_regions.GrownRegions`` store per (cell content hash, scene certificate),
made when the first session asks for it and shared by every later one of that key (at
most ``grown_capacity`` boxes each, at most ``grown_stores`` stores, least recently used
store forgotten first). A store is in memory only: it is never written to a roadmap file
and does not survive a restart. A changed cell has another key, so its sessions never see
the boxes of the old one. The store locks itself; sessions of one cell stepping in
parallel threads add and look up boxes through it. With ``--workers N`` every worker's
manager has its own stores (``service.shards``): a session sees what earlier sessions on
its worker kept.

Validation happens before anything changes, so a rejected request (4xx) leaves the
session exactly as it was. Most of it happens before the lock is taken; the one check that
needs the session's history, that ``t`` does not go backwards (an earlier ``t`` than the
last answered step's is a stale or reordered frame: 422), is made under the lock. The same
``t`` again (a re-sent frame) is answered like any other step, from the ``q`` it carries.
"""

from __future__ import annotations

import collections
import logging
import math
import os
import shutil
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, NamedTuple

import numpy as np
import orjson

from controller.mpc import CELL_FIELDS, MpcSettings
from controller.mpc_servo import MpcServo
from controller.step import MOVING, StepResult
from controller.task import ServoTask
from planner.cell import Cell
from planner.dcc import Dcc
from planner.grown_regions import DEFAULT_CAPACITY, GrownRegions, scene_certificate
from planner.regions import Regions
from planner.roadmap import RoadmapError
from service.cells import CellRegistry
from service.errors import RoadmapMismatch, SessionBusy, not_found, too_many_sessions, validation
from service.ids import new_session_id, recording_name
from service.logs import log_event
from service.metrics import Metrics
from service.record_worker import RecorderWorker
from service.recording_files import past_recording
from service.roadmaps import RoadmapRegistry
from service.schemas import SessionCreate, StepRequest
from service.settings import Settings

log = logging.getLogger("servoplan.service")

#: ``factory(path, task, session_id)``: a recorder with ``log_step(step_index, t, q, features,
#: result, features_t)`` (``features_t`` None when the step gave none; a ``log_step`` without
#: that parameter gets rows of the first five, ``service.record_worker``), optionally
#: ``log_steps(rows)`` of such rows, ``log_event(text, level)``, ``flush()`` and ``close()``
RecorderFactory = Callable[[Path, ServoTask, str], Any]

#: a step runs on the caller's thread (``try_step``: the event loop, no thread hop) only when
#: the session's last step that ran the MPC (and its last step, if that ran none) took at most this much CPU [ms] (CPU, not wall time: on a busy
#: machine wall time says how loaded it is); the loop serves no other request meanwhile
INLINE_MAX_MS = 10.0

#: the cell ``SessionManager.warm_up`` steps (a bundled one), and how many steps
WARM_UP_CELL = "paper-experiment"
WARM_UP_STEPS = 3


def default_recorder_factory() -> RecorderFactory | None:
    """``service.recording.SessionRecorder``, or None when that module is not there."""
    try:
        from service.recording import SessionRecorder
    except ImportError as exc:
        log_event("recording.unavailable", level="warning", reason=f"{type(exc).__name__}: {exc}")
        return None
    return SessionRecorder


_NUMPY = orjson.OPT_SERIALIZE_NUMPY


def _answer_array(a: Any) -> np.ndarray:
    """An array as the answer holds it: C-contiguous float64, which orjson writes
    (``OPT_SERIALIZE_NUMPY``) as nested lists of floats, a non-finite value as null, the
    same bytes as the lists of Python floats would give."""
    return np.ascontiguousarray(a, dtype=np.float64)


def answer_json(body: dict[str, Any]) -> bytes:
    """A ``SessionManager.step_body`` as the JSON bytes of the answer."""
    return orjson.dumps(body, option=_NUMPY)


def _num(x: float) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


class StepAnswer(NamedTuple):
    """A step's answer: its JSON bytes, and what the metrics count of it (in a worker process,
    the HTTP process's: ``service.shards``)."""

    content: bytes
    status: str
    reason: str
    timings_ms: dict[str, float]


@dataclass
class Session:
    id: str
    cell: Cell
    task: ServoTask
    servo: MpcServo | None
    mpc: MpcSettings
    roadmap_id: str | None
    q0: np.ndarray
    goal_q: np.ndarray | None
    created_at: float
    last_activity: float  # time.monotonic() of the last answered step, or creation
    recorder: Any = None
    recording_path: Path | None = None
    state: str = "active"  # "active", "halted", "ended"
    halted_detail: str | None = None
    halted_at: float | None = None
    steps: int = 0
    last: dict[str, Any] | None = None
    last_key: tuple[str, str] = ("moving", "")
    last_t: float | None = None  # t of the last step answered while active
    lock: threading.Lock = field(default_factory=threading.Lock)
    unrecorded: collections.deque[tuple[Any, ...]] = field(default_factory=collections.deque)  # answered steps not yet handed to the recorder
    record_lock: threading.Lock = field(default_factory=threading.Lock)
    recording_dropped: int = 0  # steps of closed recorders that were not recorded (queue full)
    grown: GrownRegions | None = None  # the shared store of grown regions (grow_regions), None when not opted in
    # CPU time of the last answered step that ran the MPC, or a bound of it, raised by a costlier step without a
    # solve since, the last step only (``SessionManager.try_step``); inf: not known to be short.
    # Reading a CPU clock is a system call, and on a loaded machine the kernel takes it as a chance to schedule
    # another task (measured here: 0.7 ms of wall time per read, two per step): so it is read only for a step run
    # in a thread whose last CPU time is not known; any other step's bound is its wall time (CPU <= wall)
    step_cpu_ms: float = math.inf
    solve_cpu_ms: float = math.inf  # the same, of the last step that ran the MPC (inf: none yet)

    @property
    def dof(self) -> int:
        return self.task.robot.dof

    @property
    def n_points(self) -> int:
        return self.task.n_points

    def mpc_dict(self) -> dict[str, Any]:
        return {k: getattr(self.mpc, k) for k in CELL_FIELDS}


class SessionManager:
    def __init__(
        self,
        settings: Settings,
        roadmaps: RoadmapRegistry,
        metrics: Metrics,
        recorder_factory: RecorderFactory | None | str = "default",
        cells: CellRegistry | None = None,
        grown_capacity: int = DEFAULT_CAPACITY,
        grown_stores: int = 16,
    ) -> None:
        self.settings = settings
        self.grown_capacity = int(grown_capacity)
        self.grown_stores = int(grown_stores)
        self._grown: collections.OrderedDict[tuple[str, str], GrownRegions] = collections.OrderedDict()
        self.cells = cells if cells is not None else CellRegistry(settings.cells_dir)
        self.roadmaps = roadmaps
        self.metrics = metrics
        self.halted_total = 0  # sessions the watchdog halted so far (what a --workers process reports)
        self.recording_dropped_total = 0  # answered steps its recorders dropped (queue full), all sessions (likewise)
        self._dropped_lock = threading.Lock()  # steps of several sessions drop from their own threads
        self._lock = threading.Lock()
        self._sessions: dict[str, Session] = {}
        self._ended: collections.OrderedDict[str, Path | None] = collections.OrderedDict()
        self.recordings_dir = settings.recordings_dir
        self.recorder_factory: RecorderFactory | None = None
        if self.recordings_dir is not None:
            self.recordings_dir.mkdir(parents=True, exist_ok=True)
            self.recorder_factory = default_recorder_factory() if recorder_factory == "default" else recorder_factory  # type: ignore[assignment]
        self._default_recorder = recorder_factory == "default"

    # ------------------------------------------------------------------ helpers
    @property
    def recording_enabled(self) -> bool:
        return self.recordings_dir is not None and self.recorder_factory is not None

    def live_count(self) -> int:
        with self._lock:
            return sum(1 for s in self._sessions.values() if s.state == "active")

    def __len__(self) -> int:
        return self.live_count()

    def _dropped(self) -> None:
        """A step a recorder dropped (its queue was full): counted here and in the metric."""
        with self._dropped_lock:
            self.recording_dropped_total += 1
        self.metrics.recording_dropped.inc()

    def _update_gauge(self) -> None:
        self.metrics.live_sessions.set(self.live_count())

    def _lookup(self, sid: str) -> Session:
        with self._lock:
            s = self._sessions.get(sid)
            ended = sid in self._ended
        if s is None:
            if ended:
                raise not_found(f"session {sid!r} has ended (it was deleted or the service forgot it); create a new session")
            raise not_found(f"no session {sid!r}: create one with POST /v1/sessions (sessions do not survive a restart of the service)")
        return s

    def _resolve_cell(self, spec: str | dict[str, Any]) -> tuple[Cell, str]:
        return self.cells.resolve(spec)

    def _check_q(self, task: ServoTask, q: list[float], what: str) -> np.ndarray:
        robot = task.robot
        arr = np.asarray(q, dtype=float)
        if arr.shape != (robot.dof,):
            raise validation(f"{what}: expected {robot.dof} joint values (one per joint, rad), got {arr.size}")
        if not np.all(np.isfinite(arr)):  # the schema already refuses these; belt and braces
            raise validation(f"{what}: every joint value must be a finite number")
        tol = self.settings.q_tolerance
        bad = [i for i in range(robot.dof) if not (robot.lower[i] - tol <= arr[i] <= robot.upper[i] + tol)]
        if bad:
            parts = [f"joint {i + 1} = {arr[i]:.4f} rad not in [{robot.lower[i]:.4f}, {robot.upper[i]:.4f}]" for i in bad]
            raise validation(f"{what}: outside the joint limits by more than the {tol:g} rad tolerance: {'; '.join(parts)}")
        return arr

    # ---------------------------------------------------------------- warm-up
    def warm_up(self) -> float:
        """Load what the first step in this process would otherwise load, before any session
        steps: numba's compiled functions of the step (read from numba's cache and linked on
        first call: 30-100 ms, more than a 30 Hz period), the answer's serializer and, when
        the service records, the recorder's first batch (rerun, the clearance query). A
        scratch controller of the bundled ``WARM_UP_CELL`` (no roadmap) takes
        ``WARM_UP_STEPS`` steps from its q0, with the features its own image model predicts
        there, each answered into bytes as a real step, and a scratch recorder (the default
        one, ``service.recording``) writes them to a temporary file that is then deleted;
        nothing of it is kept or counted. A failure is logged and the service starts cold.
        Returns the milliseconds it took."""
        t0 = time.perf_counter()
        try:
            cell = self.cells.get(WARM_UP_CELL)
            if cell is None:
                return 0.0
            task = ServoTask.from_cell(cell)
            servo = MpcServo(task, Regions(Dcc(task.world), None), MpcSettings.from_task(task))
            q = np.asarray(cell.q0, dtype=float)
            rows = []
            for k in range(WARM_UP_STEPS):
                features = task.model.features(q)
                result = servo.step(q, features, k * task.dt)
                answer_json(self.step_body(result, k, 0.0))
                rows.append((k, k * task.dt, q, features, result))
                q = q + task.dt * np.asarray(result.qdot, dtype=float)
            if self.recording_enabled and self._default_recorder:  # an injected factory's recorders are its own (the tests count them)
                assert self.recorder_factory is not None
                with tempfile.TemporaryDirectory(prefix="servoplan-warm-up-") as tmp:  # not in the recordings directory
                    recorder = self.recorder_factory(Path(tmp) / "warm-up.rrd", task, "warm-up")
                    try:
                        recorder.log_steps(rows)
                    finally:
                        recorder.close()
        except Exception as exc:  # noqa: BLE001 - a cold first step is slow, not wrong
            log_event("service.warm_up_failed", level="warning", reason=f"{type(exc).__name__}: {exc}")
        return (time.perf_counter() - t0) * 1e3

    # ------------------------------------------------------------------ create
    def create(self, body: SessionCreate) -> Session:
        st = self.settings
        if self.live_count() >= st.max_sessions:
            raise too_many_sessions(self.settings.max_sessions)
        cell, cell_ref = self._resolve_cell(body.cell)
        loaded = None
        task = ServoTask.from_cell(cell)
        if body.roadmap is not None:
            loaded = self.roadmaps.get(body.roadmap)
            if loaded is None:
                known = ", ".join(self.roadmaps.items) or "none"
                raise validation(f"roadmap: {body.roadmap!r} is not loaded (loaded: {known}; GET /v1/roadmaps)")
            try:
                loaded.roadmap.check_cell(cell, loaded.id, task.world)
            except RoadmapError as exc:
                raise RoadmapMismatch(f"roadmap {loaded.id!r} does not match cell {cell.name!r}: {exc}") from None
        if body.execution is not None:
            cell = self._with_execution(cell, body.execution.overrides())
        task = ServoTask.from_cell(cell)
        q0 = cell.q0 if body.q0 is None else self._check_q(task, body.q0, "q0")
        overrides = body.mpc.overrides() if body.mpc is not None else {}
        mpc = MpcSettings.from_task(task, **overrides)
        if mpc.Nc > mpc.Np:
            raise validation(f"mpc: control horizon Nc={mpc.Nc} must not exceed prediction horizon Np={mpc.Np}")
        goal_q = None
        if cell.desired.camera_pose is not None:
            from planner.ik import goal_configuration

            try:
                res = goal_configuration(cell, robot=task.robot, world=task.world, prefer=q0)
                goal_q = np.asarray(res.q, dtype=float) if res.ok else None
            except ValueError as exc:
                log_event("session.no_goal", level="warning", cell=cell.name, reason=str(exc))
        dcc = Dcc(task.world)
        grown = self._grown_store(cell, dcc) if body.grow_regions else None
        regions = Regions(dcc, loaded.roadmap if loaded else None, grown=grown)
        servo = MpcServo(task, regions, mpc, goal_q=goal_q)
        if regions.roadmap is not None and goal_q is not None:
            servo.plan(q0)  # the corridor from the first step (planner.corridor)
        sid = new_session_id(st.replica)
        session = Session(sid, cell, task, servo, mpc, loaded.id if loaded else None, q0, goal_q, time.time(), time.monotonic(), grown=grown)
        if self.recording_enabled:
            assert self.recordings_dir is not None and self.recorder_factory is not None
            path = self.recordings_dir / recording_name(sid)
            session.recording_path = path
            try:
                # the recorder gets its own task (own collision world): it runs in another thread
                raw = self.recorder_factory(path, ServoTask.from_cell(cell), sid)
            except Exception as exc:  # noqa: BLE001 - recording must never stop servoing
                log_event("recording.failed", level="warning", session=sid, reason=f"{type(exc).__name__}: {exc}")
            else:
                session.recorder = RecorderWorker(raw, sid, path, on_drop=self._dropped)
                session.recorder.log_event(f"session created: cell {cell.name}, roadmap {session.roadmap_id}, goal {'found' if goal_q is not None else 'none'}")
        with self._lock:
            live = sum(1 for s in self._sessions.values() if s.state == "active")
            if live >= st.max_sessions:
                over = True
            else:
                over = False
                self._sessions[sid] = session
        if over:
            self._close_recorder(session, "not created: too many sessions")
            raise too_many_sessions(self.settings.max_sessions)
        self.metrics.sessions_created.inc()
        self._update_gauge()
        log_event(
            "session.created", session=sid, cell=cell.name, cell_source=cell_ref, roadmap=session.roadmap_id,
            goal=goal_q is not None, mpc=session.mpc_dict(), recording=str(session.recording_path) if session.recorder else None, grow_regions=body.grow_regions,
        )
        return session

    def _grown_store(self, cell: Cell, dcc: Dcc) -> GrownRegions:
        """The store of grown regions for this cell and certificate, made on first use."""
        key = (cell.content_hash(), scene_certificate(dcc))
        with self._lock:
            store = self._grown.get(key)
            if store is None:
                store = self._grown[key] = GrownRegions(key[1], dcc.robot.lower, dcc.robot.upper, self.grown_capacity)
                while len(self._grown) > self.grown_stores:
                    self._grown.popitem(last=False)
            else:
                self._grown.move_to_end(key)
        return store

    @staticmethod
    def _with_execution(cell: Cell, overrides: dict[str, Any]) -> Cell:
        """The cell with its ``[execution]`` overridden, validated like a cell file's."""
        from pydantic import ValidationError

        from planner.cell import ExecutionSpec, execution_problem, field_path

        merged = cell.execution.model_dump()
        for k, v in overrides.items():
            merged[k] = {**merged[k], **v} if k == "gains" else v
        try:
            ex = ExecutionSpec.model_validate(merged)
        except ValidationError as err:
            parts = [f"execution.{field_path(e['loc'])}: {e['msg'].removeprefix('Value error, ')}" for e in err.errors()]
            raise validation("; ".join(parts)) from None
        problem = execution_problem(ex, cell.mpc.dt, cell.velocity_limit())
        if problem:
            raise validation(problem)
        return cell.model_copy(update={"execution": ex})

    def created_body(self, s: Session) -> dict[str, Any]:
        return {
            "id": s.id,
            "cell": s.cell.name,
            "cell_hash": s.cell.content_hash(),
            "dof": s.dof,
            "n_points": s.n_points,
            "dt": s.servo.dt if s.servo is not None else s.mpc.dt,
            "roadmap": s.roadmap_id,
            "goal_q": None if s.goal_q is None else s.goal_q.tolist(),
            "recording": s.recorder is not None,
            "watchdog_s": self.settings.watchdog_s,
            "mpc": s.mpc_dict(),
            "execution": s.cell.execution.model_dump(mode="json"),
            "corridor": _corridor_summary(s.servo),
            "grown_regions": None if s.grown is None else s.grown.describe(),
        }

    # -------------------------------------------------------------------- step
    def step(self, sid: str, req: StepRequest) -> dict[str, Any]:
        """Validate, step the session's controller, answer (the answer body as Python objects;
        ``step_answer`` gives the bytes). The step's recording is queued at once
        (``service.record_worker``: O(1), the writer is not woken)."""
        return orjson.loads(self.step_answer(sid, req).content)  # type: ignore[no-any-return]

    def step_answer(self, sid: str, req: StepRequest) -> StepAnswer:
        """``step``, as the answer's JSON bytes and what the metrics count."""
        out = self._step(sid, req, wait=True)
        assert out is not None
        return out

    def try_step(self, sid: str, req: StepRequest) -> dict[str, Any] | None:
        """``try_step_answer``'s answer as Python objects."""
        out = self._step(sid, req, wait=False)
        return None if out is None else orjson.loads(out.content)

    def try_step_answer(self, sid: str, req: StepRequest) -> StepAnswer | None:
        """``step_answer`` when it is short and cannot wait, for a caller that must not block (the
        event loop); None, with nothing changed, when it should run in a thread instead: the
        session follows a roadmap (a step may plan a corridor), its last step that ran the MPC
        (or its last step, if that ran none and cost more) is not known to have taken at most
        ``INLINE_MAX_MS`` of CPU (it took more, took longer than that in wall time, or there was
        none yet), its lock is held (a delete, the
        watchdog's sweep), or the watchdog is due to halt it (closing a recording takes long).
        Errors are raised as by ``step``."""
        return self._step(sid, req, wait=False)

    def _step(self, sid: str, req: StepRequest, wait: bool) -> StepAnswer | None:
        t_in = time.perf_counter()
        s = self._lookup(sid)
        short = s.roadmap_id is None and s.step_cpu_ms <= INLINE_MAX_MS  # known to take little CPU: fit for the event loop
        if not wait and not short:
            return None
        # the CPU clock is read only when the step's CPU is not known to be short (see step_cpu_ms)
        measure_cpu = wait and not short
        cpu_in = time.thread_time() if measure_cpu else 0.0
        task = s.task
        q = self._check_q(task, req.q, "q")
        n = task.n_points
        if len(req.features) != n:
            raise validation(f"features: expected {n} entries (one [u, v] or null per target point, in the cell's order), got {len(req.features)}")
        feats = np.full((n, 2), np.nan)
        for i, f in enumerate(req.features):
            if f is not None:
                feats[i] = f
        t = float(req.t)
        t_lock = time.perf_counter()
        if not s.lock.acquire(timeout=self.settings.lock_timeout_s if wait else 0.0):
            if not wait:
                return None
            raise SessionBusy(f"session {sid!r} is still busy with an earlier step after {self.settings.lock_timeout_s:g} s; send one step at a time")
        try:
            lock_wait = (time.perf_counter() - t_lock) * 1e3
            if s.state == "ended":
                raise not_found(f"session {sid!r} has ended (deleted while this step waited)")
            if s.state == "active":
                idle = time.monotonic() - s.last_activity
                if idle > self.settings.watchdog_s:
                    if not wait:
                        return None
                    self._halt(s, idle)
            if s.state == "halted":
                result = StepResult.stop(q, "halted", s.halted_detail or "the session was halted", task.image_error(feats))
            else:
                assert s.servo is not None
                if s.last_t is not None and t < s.last_t:
                    raise validation(
                        f"t: {t:.6g} s is earlier than the last step's t ({s.last_t:.6g} s): t must not decrease within a session "
                        "(a stale or reordered measurement); send the newest measurement, or create a new session after a clock reset"
                    )
                s.last_t = t
                try:
                    result = s.servo.step(q, feats, t, req.features_t)
                except Exception as exc:  # noqa: BLE001 - answer a stop, never leave the cell guessing
                    log.exception("servo step failed in session %s", sid)
                    s.servo.reset()
                    result = StepResult.stop(q, "internal_error", f"the controller failed on this input ({type(exc).__name__}: {exc}); the session was reset", task.image_error(feats))
                s.last_activity = time.monotonic()
            index = s.steps
            s.steps += 1
            if s.recorder is not None:  # queued (a deque append, no wake-up): written in batches by the session's recorder thread
                s.unrecorded.append((index, t, q, feats, result, req.features_t))
                self._hand_to_recorder(s)
            s.last = {"step": index, "t": t, "status": result.status, "reason": result.reason, "error_px": _num(result.error_px)}
            key = (result.status, result.reason)
            if key != s.last_key and result.status not in MOVING:
                log_event("session.stopped" if result.status == "stopped" else "session.converged", session=sid, step=index, status=result.status,
                          reason=result.reason, detail=str(result.extra.get("detail", "")), error_px=_num(result.error_px))
            s.last_key = key
        finally:
            s.lock.release()
        service_ms = (time.perf_counter() - t_in) * 1e3
        if measure_cpu:
            cost = (time.thread_time() - cpu_in) * 1e3
        else:  # a thread's CPU time is at most the wall time: short in wall time is short in CPU; else unknown, measured next time
            cost = service_ms if service_ms <= INLINE_MAX_MS else math.inf
        # a step that ran no MPC solve (a stop before it, a recovery, a halted answer) says nothing of what the next
        # solve costs: the estimate is the last solve's, or this step's when it cost more; a cheap stop does not put
        # a full solve on the loop, and one costly stop does not keep the session off the loop after it
        if "solve_free_ms" in result.timings:
            s.solve_cpu_ms = s.step_cpu_ms = cost
        else:
            s.step_cpu_ms = max(s.solve_cpu_ms, cost)
        self.metrics.observe_step(result.status, result.reason, service_ms / 1e3, result.timings)
        body = self.step_body(result, index, service_ms, lock_wait)
        return StepAnswer(answer_json(body), result.status, result.reason, body["timings_ms"])

    @staticmethod
    def step_body(r: StepResult, index: int, service_ms: float, lock_wait_ms: float = 0.0) -> dict[str, Any]:
        """The answer body (``StepResponse``'s shape), its arrays as ``_answer_array``: for ``answer_json``."""
        region = None
        if r.region is not None:
            region = {"lo": _answer_array(r.region[0]), "hi": _answer_array(r.region[1]), "source": r.region_source}
        prediction = None
        if r.prediction_q is not None and r.prediction_uv is not None:
            prediction = {"q": _answer_array(r.prediction_q), "features": _answer_array(r.prediction_uv)}
        timings = {k: float(v) for k, v in r.timings.items() if math.isfinite(v)}
        timings["service_ms"] = service_ms
        timings["lock_wait_ms"] = lock_wait_ms
        return {
            "step": index,
            "status": r.status,
            "reason": r.reason,
            "detail": str(r.extra.get("detail", "")),
            "qdot": _answer_array(r.qdot),
            "q_ref": _answer_array(r.q_ref),
            "error_px": _num(r.error_px),
            "region": region,
            "prediction": prediction,
            "certified_fraction": float(r.certified_fraction) if r.status in MOVING else 0.0,
            "timings_ms": timings,
            "boxes": None if r.boxes is None else [{"lo": _answer_array(lo), "hi": _answer_array(hi)} for lo, hi in zip(*r.boxes)],
            "valid_until": None if r.valid_until is None else float(r.valid_until),
            "q_start": None if r.q_start is None else _answer_array(r.q_start),
            "corridor": None if "corridor_box" not in r.extra else {
                "box": int(r.extra["corridor_box"]), "goal": str(r.extra.get("goal", "")),
                "progress_rad": float(r.extra["corridor_progress_rad"]), "length_rad": float(r.extra["corridor_length_rad"]),
            },
        }

    # ---------------------------------------------------------------- watchdog
    def _halt(self, s: Session, idle: float) -> None:
        """Halt ``s`` (caller holds its lock)."""
        wd = self.settings.watchdog_s
        s.state = "halted"
        s.halted_at = time.monotonic()
        s.halted_detail = (
            f"no step for {idle:.1f} s (watchdog {wd:g} s): the session is halted; "
            "stop the robot and create a new session"
        )
        s.servo = None
        self.metrics.sessions_halted.inc()
        self.halted_total += 1
        self._close_recorder(s, f"halted by the watchdog after {idle:.1f} s without a step")
        log_event("session.halted", level="warning", session=s.id, idle_s=round(idle, 3), watchdog_s=wd, steps=s.steps)
        self._update_gauge()

    def sweep(self) -> None:
        """Halt idle sessions; forget halted ones nobody deleted after ``halted_ttl_s``."""
        now = time.monotonic()
        with self._lock:
            items = list(self._sessions.values())
        for s in items:
            if s.state == "active" and now - s.last_activity > self.settings.watchdog_s:
                if s.lock.acquire(blocking=False):  # busy means it is being stepped: not idle
                    try:
                        idle = time.monotonic() - s.last_activity
                        if s.state == "active" and idle > self.settings.watchdog_s:
                            self._halt(s, idle)
                    finally:
                        s.lock.release()
            elif s.state == "halted" and s.halted_at is not None and now - s.halted_at > self.settings.halted_ttl_s:
                self._end(s, "forgotten", wait=False)

    # ------------------------------------------------------------------ state
    def state(self, sid: str) -> dict[str, Any]:
        s = self._lookup(sid)
        task = s.task
        robot = task.robot
        return {
            "id": s.id,
            "state": s.state if s.state != "ended" else "halted",
            "cell": s.cell.name,
            "cell_hash": s.cell.content_hash(),
            "roadmap": s.roadmap_id,
            "dof": s.dof,
            "n_points": s.n_points,
            "dt": task.dt,
            "lower": robot.lower.tolist(),
            "upper": robot.upper.tolist(),
            "velocity_limit": robot.velocity_limit.tolist(),
            "desired_features": np.where(np.isfinite(task.desired), task.desired, None).tolist(),
            "goal_q": None if s.goal_q is None else s.goal_q.tolist(),
            "q0": s.q0.tolist(),
            "steps": s.steps,
            "created_at": s.created_at,
            "idle_s": time.monotonic() - s.last_activity,
            "last": s.last,
            "halted_detail": s.halted_detail,
            "recording": s.recording_path is not None and (s.recorder is not None or s.recording_path.is_file()),
            "recording_dropped": s.recording_dropped + (s.recorder.dropped if s.recorder is not None else 0),
            "mpc": s.mpc_dict(),
            "corridor": _corridor_state(s.servo),
        }

    # ----------------------------------------------------------------- delete
    def delete(self, sid: str) -> dict[str, Any]:
        s = self._lookup(sid)
        self._end(s, "deleted", wait=True)
        return {"id": sid, "steps": s.steps, "recording": s.recording_path is not None and s.recording_path.is_file()}

    def _end(self, s: Session, why: str, wait: bool) -> None:
        with self._lock:
            if self._sessions.pop(s.id, None) is None:
                return
            self._ended[s.id] = s.recording_path
            while len(self._ended) > self.settings.ended_kept:
                self._ended.popitem(last=False)
        got = s.lock.acquire(timeout=self.settings.lock_timeout_s) if wait else s.lock.acquire(blocking=False)
        try:
            was = s.state
            s.state = "ended"
            s.servo = None
            self._close_recorder(s, f"session {why}")
        finally:
            if got:
                s.lock.release()
        log_event(f"session.{why}", session=s.id, steps=s.steps, was=was)
        self._update_gauge()

    @staticmethod
    def _hand_to_recorder(s: Session) -> None:
        """Queue the session's answered steps for its recorder, in step order (a deferred call
        may run after a later step's, or after a snapshot or close wanted them: whoever comes
        first queues them all)."""
        with s.record_lock:
            rec = s.recorder
            while s.unrecorded:
                item = s.unrecorded.popleft()
                if rec is not None:
                    rec.log_step(*item)

    def _close_recorder(self, s: Session, text: str | None) -> None:
        self._hand_to_recorder(s)
        rec, s.recorder = s.recorder, None
        if rec is None:
            return
        if text:
            rec.log_event(text, "warn" if "halted" in text else "info")
        rec.close()
        s.recording_dropped += rec.dropped
        if rec.dropped:
            log_event("recording.dropped", level="warning", session=s.id, steps=rec.dropped)

    def close_all(self, why: str = "shutdown") -> None:
        """Graceful shutdown: end every session, closing its recording."""
        with self._lock:
            items = list(self._sessions.values())
        for s in items:
            self._end(s, why, wait=True)

    # -------------------------------------------------------------- recording
    def recording_file(self, sid: str) -> tuple[Path, bool]:
        """(file to send, whether it is a temporary snapshot to delete afterwards: a live session's
        consistent copy, without a footer yet; ``service.recording_files.verifiable_snapshot`` gives it one, in the caller's
        thread, never in a worker process that other sessions wait on)."""
        if not self.recording_enabled:
            why = "no recordings directory is configured (servoplan serve --recordings DIR)" if self.recordings_dir is None else "the recording module (service.recording) is not available"
            raise not_found(f"recording is disabled on this service: {why}")
        with self._lock:
            s = self._sessions.get(sid)
            ended_path = self._ended.get(sid)
            known = s is not None or sid in self._ended
        if not known:
            past = past_recording(self.recordings_dir, sid)
            if past is not None:
                return past, False  # a session of an earlier run of the service
            raise not_found(f"no session {sid!r} and no recording of that id")
        if s is None:
            if ended_path is not None and ended_path.is_file():
                return ended_path, False
            raise not_found(f"session {sid!r} has no recording")
        rec = s.recorder
        path = s.recording_path
        if rec is None:
            if path is not None and path.is_file():
                return path, False  # halted: the file is finished
            raise not_found(f"session {sid!r} has no recording (the recorder failed to start; see the service log)")
        self._hand_to_recorder(s)  # every step answered so far is in the snapshot
        fd, tmp = tempfile.mkstemp(prefix=f"{sid}-", suffix=".rrd")
        with rec.pause() as consistent:
            if not rec.path.is_file():
                os.close(fd)
                Path(tmp).unlink(missing_ok=True)
                raise not_found(f"session {sid!r}: the recording has no data yet")
            with open(fd, "wb") as dst, open(rec.path, "rb") as src:
                shutil.copyfileobj(src, dst)
        if not consistent:
            log_event("recording.snapshot_torn", level="warning", session=sid)
        return Path(tmp), True


def _corridor_summary(servo: Any) -> dict[str, Any] | None:
    """What the session planned at creation: the corridor's size and planning time."""
    planned = getattr(servo, "planned", None)
    if not planned:
        return None
    c = planned[0]
    return {"milestones": len(c.milestones), "boxes": int(len(c.boxes_lo)), "length_rad": c.length, "plan_ms": c.plan_ms, "direct": not c.milestones}


def _corridor_state(servo: Any) -> dict[str, Any] | None:
    """The corridor being followed (boxes, waypoints, the box in use), None when none is."""
    state = getattr(servo, "corridor_state", None)  # a servo without corridors has none
    return None if state is None else state()
