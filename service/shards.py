"""Sessions spread over worker processes (`servoplan serve --workers N`).

A servo step is CPU-bound Python (the MPC, DCC, the recorder), so one interpreter holds
the sessions of at most one core. With ``workers > 1`` the HTTP process keeps only the
routing: each session lives in one worker process (its own ``SessionManager``: controller,
lock, watchdog, recorder), chosen as the least loaded at creation, and every call for it
goes to that worker over a pipe. Workers answer one call at a time; calls for sessions
on different workers run in parallel. The answers are the ones a single-process service
gives (the same ``SessionManager`` computes them), so the API does not change.

Isolation, the guarantees:

- *no unbounded wait on a worker*: every call waits at most ``worker_timeout_s`` for the
  worker's pipe and as long again for its answer (a create ``CREATE_TIMEOUT_FACTOR`` times that,
  a fresh worker's first answer ``STARTUP_TIMEOUT_S``); ``/healthz`` and the session cap read
  counts the HTTP process keeps, never a pipe;
- *a dead or frozen worker is replaced*: a call that finds the worker gone (pipe closed,
  process exited) or gets no answer in time, or a watchdog sweep that finds the process
  dead or unresponsive, kills it and starts a new one in its place. Its sessions are lost:
  each answers 410 ``session_lost`` naming why (the call that found a frozen worker gets 503);
  their recordings stay downloadable by id, repaired (``service.recording_files``);
- *one session cap*: live counts per worker are kept here, updated by every answer and by
  the sweep (an upper bound: sessions are created only through here, and only the worker's
  watchdog lowers its count), and a create reserves its place under one lock, so
  ``max_sessions`` holds across workers, with the same 429 as one process;
- *metrics*: the HTTP process counts steps, latencies and stops from the answers, and the
  workers' watchdog halts from the halt totals every answer carries.
"""

from __future__ import annotations

import collections
import multiprocessing as mp
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from service.errors import DomainError, InternalError, from_wire, not_found, to_wire, too_many_sessions, unavailable, worker_lost
from service.heap import freeze_heap
from service.logs import log_event
from service.metrics import Metrics
from service.recording_files import past_recording, repair_unfinished
from service.schemas import SessionCreate, StepRequest
from service.settings import Settings

_LOST_KEPT = 10_000
CREATE_TIMEOUT_FACTOR = 4  # a create (cell, IK, collision world) may take this many worker timeouts
STARTUP_TIMEOUT_S = 120.0  # a fresh worker's first answer (imports, warm-up) may take this long


@dataclass
class _Created:
    id: str
    body: dict[str, Any]


def _halted_total(metrics: Metrics) -> int:
    return int(metrics.registry.get_sample_value("servoplan_sessions_halted_total") or 0)


def _worker_main(conn: Any, settings: Settings) -> None:
    """One worker: a SessionManager answering calls from the pipe, sweeping its watchdog.
    Every answer is (status, payload, live sessions, sessions halted so far)."""
    import signal

    from service.roadmaps import RoadmapRegistry
    from service.sessions import SessionManager

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the HTTP process shuts the workers down
    metrics = Metrics()
    manager = SessionManager(settings, RoadmapRegistry(settings.roadmaps_dir), metrics)
    _warm_up(manager)
    freeze_heap()
    last_sweep = time.monotonic()
    while True:
        if conn.poll(settings.sweep_s):
            try:
                op, args = conn.recv()
            except (EOFError, OSError):
                break
            if op == "stop":
                manager.close_all("shutdown")
                conn.send(("ok", None, 0, _halted_total(metrics)))
                break
            try:
                if op == "create":
                    s = manager.create(SessionCreate.model_validate(args[0]))
                    out: Any = manager.created_body(s)
                elif op == "step":
                    req = args[1] if isinstance(args[1], StepRequest) else StepRequest.model_validate(args[1])
                    out = manager.step(args[0], req)
                elif op == "state":
                    out = manager.state(args[0])
                elif op == "delete":
                    out = manager.delete(args[0])
                elif op == "recording":
                    path, temporary = manager.recording_file(args[0])
                    out = (str(path), temporary)
                elif op == "ping":
                    out = None
                else:
                    raise InternalError(f"unknown worker call {op!r}")
                reply: tuple[Any, ...] = ("ok", out)
            except DomainError as exc:
                reply = ("err", to_wire(exc))
            except Exception as exc:  # noqa: BLE001
                reply = ("err", to_wire(InternalError(f"{type(exc).__name__}: {exc}")))
            conn.send((*reply, manager.live_count(), _halted_total(metrics)))
        now = time.monotonic()
        if now - last_sweep >= settings.sweep_s:
            manager.sweep()
            last_sweep = now


def _warm_up(manager: Any) -> None:
    """Imports a create needs and the step's compiled functions (``SessionManager.warm_up``),
    loaded before the worker answers its first call (the bundled cells are loaded by its
    ``CellRegistry``)."""
    import planner.ik  # noqa: F401

    manager.warm_up()


class _WorkerGone(Exception):
    """The worker process died or froze; ``why`` says which."""

    def __init__(self, why: str, frozen: bool) -> None:
        super().__init__(why)
        self.why = why
        self.frozen = frozen


@dataclass
class _Worker:
    proc: Any
    conn: Any
    generation: int
    lock: threading.Lock = field(default_factory=threading.Lock)
    sessions: set[str] = field(default_factory=set)
    live: int = 0  # upper bound of its live sessions (see the module docstring)
    pending: int = 0  # creates reserved on it, not answered yet
    retired: str | None = None  # why it was replaced, once it was
    ready: bool = False  # it has answered once (a fresh process imports for seconds first)
    halted: int = 0  # its watchdog halts reported so far


class ShardedSessions:
    """The ``SessionManager`` calls the app makes, answered by worker processes."""

    def __init__(self, settings: Settings, metrics: Metrics, workers: int) -> None:
        self.settings = settings
        self.metrics = metrics
        self._ctx = mp.get_context("spawn")
        self._lock = threading.Lock()  # routes, counts, reservations, the worker list
        self._route: dict[str, int] = {}
        self._lost: collections.OrderedDict[str, str] = collections.OrderedDict()
        self._creating = 0
        self._closing = False
        self._workers = [self._start(g) for g in range(workers)]
        self.recording_enabled = settings.recordings_dir is not None

    # ---------------------------------------------------------------- processes
    def _start(self, generation: int) -> _Worker:
        parent, child = self._ctx.Pipe()
        proc = self._ctx.Process(target=_worker_main, args=(child, self.settings), daemon=True, name="servoplan-worker")
        proc.start()
        child.close()
        return _Worker(proc, parent, generation)

    def _replace(self, w: int, worker: _Worker, why: str) -> None:
        """Kill ``worker`` (slot ``w``) and start another there; its sessions are lost."""
        with self._lock:
            if self._workers[w] is not worker or self._closing:
                return  # already replaced by another caller (or shutting down)
            worker.retired = why
            lost = sorted(worker.sessions)
            for sid in lost:
                self._route.pop(sid, None)
                self._lost[sid] = why
            while len(self._lost) > _LOST_KEPT:
                self._lost.popitem(last=False)
            replacement = self._start(worker.generation + len(self._workers))
            self._workers[w] = replacement
        if worker.proc.is_alive():
            worker.proc.kill()
        worker.proc.join(5)
        worker.conn.close()
        log_event("worker.replaced", level="error", worker=w, pid=worker.proc.pid, new_pid=replacement.proc.pid, reason=why, sessions_lost=len(lost))
        if lost and self.settings.recordings_dir is not None:
            threading.Thread(target=repair_unfinished, args=(self.settings.recordings_dir, lost), daemon=True, name="recording-repair").start()

    def _exchange(self, worker: _Worker, op: str, args: tuple[Any, ...], timeout: float) -> tuple[Any, ...]:
        if not worker.ready:
            timeout = max(timeout, STARTUP_TIMEOUT_S)
        if not worker.lock.acquire(timeout=timeout):
            raise unavailable(f"the worker process holding this session did not take the call within {timeout:g} s; retry")
        try:
            try:
                worker.conn.send((op, args))
                if not worker.conn.poll(timeout):
                    alive = worker.proc.is_alive()
                    raise _WorkerGone(f"its worker process did not answer within {timeout:g} s" if alive else "its worker process died", frozen=alive)
                reply = worker.conn.recv()
            except (EOFError, OSError) as exc:
                raise _WorkerGone(f"its worker process died ({type(exc).__name__}, exit code {worker.proc.exitcode})", frozen=False) from None
        finally:
            worker.lock.release()
        status, payload, live, halted = reply
        worker.ready = True
        with self._lock:
            worker.live = int(live)
            if halted > worker.halted:
                self.metrics.sessions_halted.inc(halted - worker.halted)
                worker.halted = int(halted)
        return status, payload

    def _call(self, w: int, op: str, *args: Any, sid: str | None = None) -> Any:
        with self._lock:
            worker = self._workers[w]
        timeout = self.settings.worker_timeout_s * (CREATE_TIMEOUT_FACTOR if op == "create" else 1)
        try:
            status, payload = self._exchange(worker, op, args, timeout)
        except _WorkerGone as gone:
            self._replace(w, worker, gone.why)
            if worker.retired is not None and worker.retired != gone.why:  # replaced meanwhile (the sweep): that is why
                raise worker_lost(sid, worker.retired) if sid else unavailable(f"{worker.retired}; it was restarted, retry") from None
            if gone.frozen:
                raise unavailable(f"{'session ' + repr(sid) + ': ' if sid else ''}{gone.why}; it was restarted and its sessions are lost (they answer 410)") from None
            raise worker_lost(sid, gone.why) if sid else unavailable(f"{gone.why}; it was restarted, retry") from None
        if status == "err":
            raise from_wire(payload)
        return payload

    def _worker_of(self, sid: str) -> int:
        with self._lock:
            w = self._route.get(sid)
            lost = self._lost.get(sid)
        if w is None:
            if lost is not None:
                raise worker_lost(sid, lost)
            raise not_found(f"no session {sid!r}: create one with POST /v1/sessions (sessions do not survive a restart of the service)")
        return w

    # ------------------------------------------------------------------- calls
    def live_count(self) -> int:
        """Live sessions (an upper bound, never a pipe call: see the module docstring)."""
        with self._lock:
            return sum(wk.live for wk in self._workers) + self._creating

    def create(self, body: SessionCreate) -> _Created:
        with self._lock:
            if sum(wk.live for wk in self._workers) + self._creating >= self.settings.max_sessions:
                raise too_many_sessions(self.settings.max_sessions)
            self._creating += 1
            w = min(range(len(self._workers)), key=lambda i: (self._workers[i].live + self._workers[i].pending, len(self._workers[i].sessions)))
            reserved = self._workers[w]
            reserved.pending += 1
        try:
            out = self._call(w, "create", body.model_dump(mode="json"))
            with self._lock:
                worker = self._workers[w]
                if worker is not reserved:  # pragma: no cover - replaced between the answer and here
                    raise worker_lost(out["id"], reserved.retired or "its worker process was replaced")
                worker.sessions.add(out["id"])
                self._route[out["id"]] = w
        finally:
            with self._lock:
                self._creating -= 1
                reserved.pending -= 1
        self.metrics.sessions_created.inc()
        return _Created(out["id"], out)

    def created_body(self, s: _Created) -> dict[str, Any]:
        return s.body

    def step(self, sid: str, req: StepRequest) -> dict[str, Any]:
        t0 = time.perf_counter()
        out = self._call(self._worker_of(sid), "step", sid, req, sid=sid)
        self.metrics.observe_step(out.get("status", ""), out.get("reason", ""), time.perf_counter() - t0, out.get("timings_ms") or {})
        return out

    def state(self, sid: str) -> dict[str, Any]:
        return self._call(self._worker_of(sid), "state", sid, sid=sid)

    def delete(self, sid: str) -> dict[str, Any]:
        w = self._worker_of(sid)
        out = self._call(w, "delete", sid, sid=sid)
        with self._lock:
            self._route.pop(sid, None)
            self._workers[w].sessions.discard(sid)
        return out

    def recording_file(self, sid: str) -> tuple[Path, bool]:
        with self._lock:
            routed = sid in self._route
        if not routed:
            past = past_recording(self.settings.recordings_dir, sid)
            if past is not None:
                return past, False  # a lost session's, or one of an earlier run
        path, temporary = self._call(self._worker_of(sid), "recording", sid, sid=sid)
        return Path(path), bool(temporary)

    def wait_ready(self) -> None:
        """Block until every worker answers (its imports done), each within ``worker_timeout_s``;
        a worker that does not is replaced once. Called at start-up, before the first request."""
        for w in range(len(self._workers)):
            for _ in range(2):
                with self._lock:
                    worker = self._workers[w]
                try:
                    self._exchange(worker, "ping", (), self.settings.worker_timeout_s)
                    break
                except _WorkerGone as gone:
                    self._replace(w, worker, f"{gone.why} at start-up")

    def sweep(self) -> None:
        """Each worker sweeps its own sessions; here: replace dead or unresponsive workers,
        refresh the live counts (a worker busy answering a call is left alone)."""
        for w in range(len(self._workers)):
            with self._lock:
                worker = self._workers[w]
                if self._closing:
                    return
            if not worker.proc.is_alive():
                self._replace(w, worker, f"its worker process died (exit code {worker.proc.exitcode})")
                continue
            if worker.lock.locked() or not worker.ready:
                continue  # answering a call, or still starting (the caller's timeout covers it)
            try:
                self._exchange(worker, "ping", (), self.settings.worker_timeout_s)
            except _WorkerGone as gone:
                self._replace(w, worker, gone.why)
            except DomainError:
                pass

    def close_all(self, why: str = "shutdown") -> None:
        with self._lock:
            self._closing = True
            workers = list(self._workers)
        for worker in workers:
            try:
                self._exchange(worker, "stop", (), self.settings.worker_timeout_s)
            except (_WorkerGone, DomainError, EOFError, OSError, BrokenPipeError):
                pass
        for worker in workers:
            worker.proc.join(timeout=10)
            if worker.proc.is_alive():
                worker.proc.kill()
                worker.proc.join(5)
