"""Sessions spread over worker processes (`servoplan serve --workers N`).

A servo step is CPU-bound Python (the MPC, DCC, the recorder), so one interpreter holds
the sessions of at most one core. With ``workers > 1`` the HTTP process keeps only the
routing: each session lives in one worker process (its own ``SessionManager``: controller,
lock, watchdog, recorder), chosen as the least loaded at creation, and every call for it
goes to that worker over a pipe. Workers answer one call at a time; calls for sessions
on different workers run in parallel. The answers are the ones a single-process service
gives (the same ``SessionManager`` computes them), so the API does not change.

The HTTP process counts the steps, latencies and stops for ``/metrics`` from the answers.
"""

from __future__ import annotations

import multiprocessing as mp
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from service.errors import ApiError, not_found
from service.metrics import Metrics
from service.schemas import SessionCreate, StepRequest
from service.settings import Settings


@dataclass
class _Created:
    id: str
    body: dict[str, Any]


def _worker_main(conn: Any, settings: Settings) -> None:
    """One worker: a SessionManager answering calls from the pipe, sweeping its watchdog."""
    import signal

    from service.roadmaps import RoadmapRegistry
    from service.sessions import SessionManager

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the HTTP process shuts the workers down
    manager = SessionManager(settings, RoadmapRegistry(settings.roadmaps_dir), Metrics())
    last_sweep = time.monotonic()
    while True:
        if conn.poll(settings.sweep_s):
            try:
                op, args = conn.recv()
            except EOFError:
                break
            if op == "stop":
                manager.close_all("shutdown")
                conn.send(("ok", None))
                break
            later: list[Callable[[], None]] = []
            try:
                if op == "create":
                    s = manager.create(SessionCreate.model_validate(args[0]))
                    out: Any = manager.created_body(s)
                elif op == "step":
                    req = args[1] if isinstance(args[1], StepRequest) else StepRequest.model_validate(args[1])
                    out = manager.step(args[0], req, defer=later)
                elif op == "state":
                    out = manager.state(args[0])
                elif op == "delete":
                    out = manager.delete(args[0])
                elif op == "recording":
                    path, temporary = manager.recording_file(args[0])
                    out = (str(path), temporary)
                elif op == "live":
                    out = manager.live_count()
                else:
                    raise ApiError(500, "internal_error", f"unknown worker call {op!r}")
                conn.send(("ok", out))
            except ApiError as exc:
                conn.send(("err", (exc.status, exc.code, exc.message, exc.detail, exc.headers)))
            except Exception as exc:  # noqa: BLE001
                conn.send(("err", (500, "internal_error", f"{type(exc).__name__}: {exc}", None, None)))
            for fn in later:
                fn()
        now = time.monotonic()
        if now - last_sweep >= settings.sweep_s:
            manager.sweep()
            last_sweep = now


class ShardedSessions:
    """The ``SessionManager`` calls the app makes, answered by worker processes."""

    def __init__(self, settings: Settings, metrics: Metrics, workers: int) -> None:
        self.settings = settings
        self.metrics = metrics
        ctx = mp.get_context("spawn")
        self._conns = []
        self._procs = []
        for _ in range(workers):
            parent, child = ctx.Pipe()
            proc = ctx.Process(target=_worker_main, args=(child, settings), daemon=True, name="servoplan-worker")
            proc.start()
            self._conns.append(parent)
            self._procs.append(proc)
        self._locks = [threading.Lock() for _ in range(workers)]
        self._route: dict[str, int] = {}
        self._load = [0] * workers
        self._lock = threading.Lock()
        self.recording_enabled = settings.recordings_dir is not None

    def _call(self, w: int, op: str, *args: Any) -> Any:
        with self._locks[w]:
            self._conns[w].send((op, args))
            status, payload = self._conns[w].recv()
        if status == "err":
            code, name, message, detail, headers = payload
            raise ApiError(code, name, message, detail, headers)
        return payload

    def _worker_of(self, sid: str) -> int:
        with self._lock:
            w = self._route.get(sid)
        if w is None:
            raise not_found(f"no session {sid!r}: create one with POST /v1/sessions (sessions do not survive a restart of the service)")
        return w

    def live_count(self) -> int:
        return sum(int(self._call(w, "live")) for w in range(len(self._conns)))

    def create(self, body: SessionCreate) -> _Created:
        if self.live_count() >= self.settings.max_sessions:
            raise ApiError(429, "too_many_sessions", f"{self.settings.max_sessions} sessions are live (the limit); delete one or wait", headers={"Retry-After": "5"})
        with self._lock:
            w = min(range(len(self._load)), key=lambda i: self._load[i])
            self._load[w] += 1
        try:
            out = self._call(w, "create", body.model_dump(mode="json"))
        except Exception:
            with self._lock:
                self._load[w] -= 1
            raise
        with self._lock:
            self._route[out["id"]] = w
        self.metrics.sessions_created.inc()
        return _Created(out["id"], out)

    def created_body(self, s: _Created) -> dict[str, Any]:
        return s.body

    def step(self, sid: str, req: StepRequest, defer: list[Callable[[], None]] | None = None) -> dict[str, Any]:
        t0 = time.perf_counter()
        out = self._call(self._worker_of(sid), "step", sid, req)
        self.metrics.observe_step(out.get("status", ""), out.get("reason", ""), time.perf_counter() - t0, out.get("timings_ms") or {})
        return out

    def state(self, sid: str) -> dict[str, Any]:
        return self._call(self._worker_of(sid), "state", sid)

    def delete(self, sid: str) -> dict[str, Any]:
        w = self._worker_of(sid)
        out = self._call(w, "delete", sid)
        with self._lock:
            self._load[w] = max(0, self._load[w] - 1)
        return out

    def recording_file(self, sid: str) -> tuple[Path, bool]:
        path, temporary = self._call(self._worker_of(sid), "recording", sid)
        return Path(path), bool(temporary)

    def sweep(self) -> None:
        """Each worker sweeps its own sessions."""

    def close_all(self, why: str = "shutdown") -> None:
        for w, conn in enumerate(self._conns):
            try:
                with self._locks[w]:
                    conn.send(("stop", ()))
                    conn.recv()
            except (EOFError, OSError, BrokenPipeError):
                pass
        for p in self._procs:
            p.join(timeout=10)
            if p.is_alive():
                p.terminate()
