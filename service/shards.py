"""Sessions spread over worker processes (`servoplan serve --workers N`).

A servo step is CPU-bound Python (the MPC, DCC, the recorder), so one interpreter holds
the sessions of at most one core. With ``workers > 1`` the HTTP process keeps only the
routing: each session lives in one worker process (its own ``SessionManager``: controller,
lock, watchdog, recorder), chosen as the least loaded at creation, and every call for it
goes to that worker over a socket pair. The answers are the ones a single-process service
gives (the same ``SessionManager`` computes them), so the API does not change.

The link, on the HTTP side, is an asyncio protocol on the event loop: a call is written to
the worker's socket (never blocking the loop) and awaited as a future, which the link's
``data_received`` resolves when the answer arrives. No thread carries a step: the REST
route, its fast lane and the stream await ``step_json`` on the loop, and several calls are
in flight per worker, queued in its socket, so a worker goes from one answer to the next
call without waiting for the HTTP process. A worker answers its calls one at a time, in the
order sent; a step's answer comes back as the JSON bytes of its body, encoded in the worker.
The routes that run in threads (create, state, delete, recording) call the same coroutines
through the loop (``asyncio.run_coroutine_threadsafe``).

Isolation, the guarantees:

- *no unbounded wait on a worker*: the call a worker is on (the oldest unanswered one)
  must be answered within ``worker_timeout_s`` of the answer before it (a create
  ``CREATE_TIMEOUT_FACTOR`` times that, a fresh worker's first answer ``STARTUP_TIMEOUT_S``),
  or the worker is frozen; a call the worker reaches more than ``worker_timeout_s`` after it
  was sent is not executed but refused (503, retry): the worker checks that before it runs
  the call, so a step refused that way is never carried out. A step whose caller is
  cancelled while it is out (uvicorn's cancel at the end of a graceful shutdown) still
  waits for the answer, once, so the session's one step in flight stays one. ``/healthz`` and the session cap read counts the HTTP process
  keeps, never a worker;
- *a dead or frozen worker is replaced*: a worker whose socket closes (the process exited),
  that leaves its current call unanswered too long, or that the watchdog sweep finds dead or
  unresponsive is killed and a new one started in its place. Its sessions are lost: each
  answers 410 ``session_lost`` naming why (the call the worker froze on gets 503, and may
  have run: its session is lost with the rest); their recordings stay downloadable by id,
  repaired (``service.recording_files``). A slot whose replacement cannot be started is
  retried by the sweeps; a worker that does not start twice at start-up stops the service
  from starting. A worker says when it has started (an unasked "ready" message), so a
  worker a client's call kills later is replaced at once; a slot whose replacements keep
  dying before they are ready (a worker that crashes while it
  starts) is restarted after a growing pause, ``respawn_delay``, so a crash loop does not
  take the core the other workers' sessions need;
- *one session cap*: live counts per worker are kept here, updated by every answer and by
  the sweep (an upper bound: sessions are created only through here, and only the worker's
  watchdog lowers its count), and a create reserves its place on the loop, where every count
  changes, so ``max_sessions`` holds across workers, with the same 429 as one process;
- *metrics*: the HTTP process counts steps, latencies and stops from the answers, and the
  workers' watchdog halts and dropped recording steps from the totals every answer carries.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import itertools
import logging
import multiprocessing as mp
import os
import pickle
import select
import socket
import struct
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any


from service.errors import DomainError, InternalError, from_wire, not_found, to_wire, too_many_sessions, unavailable, worker_lost
from service.heap import freeze_heap
from service.logs import EVENTS, configure, log_event
from service.metrics import Metrics
from service.recording_files import past_recording, repair_unfinished
from service.schemas import SessionCreate, StepRequest
from service.settings import Settings

_LOST_KEPT = 10_000
CREATE_TIMEOUT_FACTOR = 4  # a create (cell, IK, collision world) may take this many worker timeouts
STARTUP_TIMEOUT_S = 120.0  # a fresh worker's first answer (imports, warm-up) may take this long
STOP_GRACE_S = 10.0  # at shutdown a worker may take this much more than worker_timeout_s to close its sessions
RESPAWN_MAX_S = 60.0  # the longest pause before a crash-looping slot's next worker
READY_ID = -1  # the id of the message a worker sends unasked once it has started (no call has it)


def respawn_delay(failures: int) -> float:
    """The pause [s] before slot's next worker after ``failures`` workers in a row died (or
    could not be started) before their first answer: none for the first (a worker that ran
    and died is replaced at once, and so is a replacement that dies once), then 1, 2, 4, …
    s up to ``RESPAWN_MAX_S``: a starting worker spends seconds of CPU importing before it
    can fail again."""
    return 0.0 if failures <= 1 else min(RESPAWN_MAX_S, 2.0 ** (failures - 2))


_HEADER = struct.Struct("!i")  # multiprocessing.Connection's framing: a signed 4-byte length, then the pickle
_LONG = struct.Struct("!Q")  # after a header of -1: the 8-byte length of a message of 2 GiB or more


@dataclass
class _Created:
    id: str
    body: dict[str, Any]


def _worker_main(conn: Any, settings: Settings, log_level: int = logging.INFO) -> None:
    """One worker: a SessionManager answering calls from its socket in order, sweeping its
    watchdog between them. A call is (id, op, args, take_by); its answer is (id, status,
    payload, live sessions, sessions halted so far, steps its recorders dropped so far). Once
    started it sends, unasked, (``READY_ID``, "ready", None, 0, 0, 0). A call read after ``take_by`` (``time.monotonic``,
    one clock for every process of the machine) is answered ``expired`` without running it.
    Its events are logged as the HTTP process's are (JSON lines on stderr, at ``log_level``),
    but for what its cells and roadmaps directories hold: the HTTP process reads the same and
    logs each file it skips once."""
    import signal

    from service.roadmaps import RoadmapRegistry
    from service.sessions import SessionManager

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the HTTP process shuts the workers down
    metrics = Metrics()
    EVENTS.disabled = True
    try:
        manager = SessionManager(settings, RoadmapRegistry(settings.roadmaps_dir), metrics)
    finally:
        EVENTS.disabled = False
    configure(logging.getLevelName(log_level))
    _warm_up(manager)
    freeze_heap()
    last_sweep = time.monotonic()

    def answer(cid: int, status: str, payload: Any) -> None:
        conn.send((cid, status, payload, manager.live_count(), manager.halted_total, manager.recording_dropped_total))

    answer(READY_ID, "ready", None)

    while True:
        if conn.poll(settings.sweep_s):
            try:
                cid, op, args, take_by = conn.recv()
            except (EOFError, OSError):
                break
            if op == "stop":
                manager.close_all(*args)
                answer(cid, "ok", None)
                break
            if time.monotonic() > take_by:
                answer(cid, "expired", None)
                continue
            try:
                answer(cid, "ok", _answer(manager, op, args))
            except DomainError as exc:
                answer(cid, "err", to_wire(exc))
            except Exception as exc:  # noqa: BLE001
                answer(cid, "err", to_wire(InternalError(f"{type(exc).__name__}: {exc}")))
        now = time.monotonic()
        if now - last_sweep >= settings.sweep_s:
            manager.sweep()
            last_sweep = now


def _answer(manager: Any, op: str, args: tuple[Any, ...]) -> Any:
    """One call's payload. A step's: its body as JSON bytes, and what the HTTP process's
    metrics count (status, reason, timings)."""
    if op == "step":
        return tuple(manager.step_answer(args[0], args[1]))  # a StepRequest, validated by the HTTP process
    if op == "create":
        return manager.created_body(manager.create(SessionCreate.model_validate(args[0])))
    if op == "state":
        return manager.state(args[0])
    if op == "delete":
        return manager.delete(args[0])
    if op == "recording":
        path, temporary = manager.recording_file(args[0])
        return str(path), temporary
    if op == "ping":
        return None
    raise InternalError(f"unknown worker call {op!r}")


def _warm_up(manager: Any) -> None:
    """Imports a create needs and the step's compiled functions (``SessionManager.warm_up``),
    loaded before the worker answers its first call (the bundled cells are loaded by its
    ``CellRegistry``)."""
    import planner.ik  # noqa: F401

    log_event("worker.warmed_up", pid=os.getpid(), warm_up_ms=round(manager.warm_up(), 1))


class _WorkerGone(Exception):
    """The worker process died or froze; ``why`` says which, ``frozen``: it froze on this call."""

    def __init__(self, why: str, frozen: bool) -> None:
        super().__init__(why)
        self.why = why
        self.frozen = frozen


@dataclass(eq=False)
class _Call:
    timeout: float  # how long the worker may be on it
    future: asyncio.Future[tuple[str, Any]]


class _Link(asyncio.Protocol):
    """The HTTP process's end of one worker's socket: ``multiprocessing.Connection`` frames
    in, each message to ``on_answer``; ``on_lost`` when the socket closes."""

    def __init__(self, on_answer: Any, on_lost: Any) -> None:
        self._buf = bytearray()
        self._on_answer = on_answer
        self._on_lost = on_lost
        self.transport: asyncio.Transport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]

    def data_received(self, data: bytes) -> None:
        buf = self._buf
        buf += data
        while len(buf) >= _HEADER.size:
            n, start = _HEADER.unpack_from(buf)[0], _HEADER.size
            if n == -1:
                if len(buf) < _HEADER.size + _LONG.size:
                    return
                n, start = _LONG.unpack_from(buf, _HEADER.size)[0], _HEADER.size + _LONG.size
            if len(buf) < start + n:
                return
            with memoryview(buf) as view:
                message = pickle.loads(view[start:start + n])
            del buf[:start + n]
            self._on_answer(message)

    def connection_lost(self, exc: Exception | None) -> None:
        self._on_lost()

    def usable(self) -> bool:
        return self.transport is not None and not self.transport.is_closing()

    @staticmethod
    def frame(message: tuple[Any, ...]) -> bytes:
        data = pickle.dumps(message, pickle.HIGHEST_PROTOCOL)
        return _HEADER.pack(len(data)) + data


@dataclass(eq=False)
class _Worker:
    proc: Any
    sock: socket.socket
    generation: int
    link: _Link | None = None
    linking: asyncio.Task[Any] | None = None  # until the link is made
    calls: collections.OrderedDict[int, _Call] = field(default_factory=collections.OrderedDict)  # unanswered, in the order sent
    overdue: asyncio.TimerHandle | None = None  # fires when the call the worker is on has taken too long
    sessions: set[str] = field(default_factory=set)
    live: int = 0  # upper bound of its live sessions (see the module docstring)
    pending: int = 0  # creates reserved on it, not answered yet
    retired: str | None = None  # why it was replaced, once it was
    ready: bool = False  # it has sent its first message, the unasked "ready" (a fresh process imports for seconds first)
    halted: int = 0  # its watchdog halts reported so far
    dropped: int = 0  # steps its recorders dropped (queue full), reported so far
    seen_dead: bool = False  # a sweep found the process gone before its socket said so
    failures: int = 0  # workers of this slot in a row, this one included once retired, that ended before their first answer
    not_before: float = 0.0  # time.monotonic() before which the slot gets no new worker (``respawn_delay``)


def _readable(sock: socket.socket) -> bool:
    """Whether ``sock`` has bytes to read now (``poll``: any descriptor number); False when
    that cannot be told."""
    try:
        poller = select.poll()
        poller.register(sock.fileno(), select.POLLIN)
        return bool(poller.poll(0))
    except (OSError, ValueError):
        return False


def _died(worker: _Worker) -> str:
    code = worker.proc.exitcode
    return f"its worker process died (exit code {code})" if code is not None else "its worker process died (its connection closed)"


class ShardedSessions:
    """The ``SessionManager`` calls the app makes, answered by worker processes. ``start``
    (awaited in the app's lifespan) links the workers to the running event loop; from then
    on every count and route changes on that loop only."""

    def __init__(self, settings: Settings, metrics: Metrics, workers: int) -> None:
        self.settings = settings
        self.metrics = metrics
        self._ctx = mp.get_context("spawn")
        self._loop: asyncio.AbstractEventLoop | None = None
        self._ids = itertools.count()
        self._route: dict[str, int] = {}
        self._lost: collections.OrderedDict[str, str] = collections.OrderedDict()
        self._creating = 0
        self._closing = False
        self._tasks: set[asyncio.Task[Any]] = set()
        self._workers = [self._spawn(g) for g in range(workers)]
        self.recording_enabled = settings.recordings_dir is not None

    # ---------------------------------------------------------------- processes
    def _spawn(self, generation: int) -> _Worker:
        parent, child = self._ctx.Pipe(duplex=True)  # a socket pair (POSIX)
        proc = self._ctx.Process(target=_worker_main, args=(child, self.settings, EVENTS.getEffectiveLevel()), daemon=True, name="servoplan-worker")
        try:
            proc.start()
        finally:
            child.close()
        try:
            sock = socket.socket(fileno=os.dup(parent.fileno()))
        except OSError:
            proc.kill()
            raise
        finally:
            parent.close()
        return _Worker(proc, sock, generation)

    def _background(self, coro: Any) -> asyncio.Task[Any]:
        assert self._loop is not None
        task = self._loop.create_task(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)
        return task

    async def _attach(self, worker: _Worker) -> None:
        assert self._loop is not None
        try:
            _, link = await self._loop.create_unix_connection(lambda: _Link(lambda m: self._answered(worker, m), lambda: self._closed(worker)), sock=worker.sock)
        except Exception as exc:  # noqa: BLE001 - the slot is retried by the sweep, not left half-linked
            self._retire(worker, f"its worker process could not be linked ({type(exc).__name__}: {exc})", relink=False)
            return
        worker.link = link

    @staticmethod
    def _pause(worker: _Worker, failures: int) -> float:
        """Count ``failures`` early deaths in a row for ``worker``'s slot and hold its next
        start back by ``respawn_delay`` of them; the pause [s]."""
        worker.failures = failures
        pause = respawn_delay(failures)
        worker.not_before = time.monotonic() + pause
        return pause

    def _relink(self, w: int, worker: _Worker) -> None:
        """Start a worker in slot ``w`` in place of the retired ``worker``, unless the slot's
        pause (``respawn_delay``) has not passed (logged when it cannot be started: the
        sweep tries again, after the next pause)."""
        if time.monotonic() < worker.not_before:
            return
        try:
            replacement = self._spawn(worker.generation + len(self._workers))
        except OSError as exc:
            self._pause(worker, worker.failures + 1)
            log_event("worker.start_failed", level="error", worker=w, reason=f"{type(exc).__name__}: {exc}")
            return
        replacement.failures = worker.failures
        self._workers[w] = replacement
        replacement.linking = self._background(self._attach(replacement))
        log_event("worker.replaced", level="error", worker=w, pid=worker.proc.pid, new_pid=replacement.proc.pid, reason=worker.retired)

    async def start(self) -> None:
        """Link every worker to the running loop, then wait until each answers (its imports
        done, within ``STARTUP_TIMEOUT_S``); a worker that does not is replaced once, and
        when its replacement does not answer either the service does not start. Awaited at
        start-up, before the first request."""
        self._loop = asyncio.get_running_loop()
        for worker in self._workers:
            worker.linking = self._background(self._attach(worker))
        for w in range(len(self._workers)):
            why = ""
            for _ in range(2):
                try:
                    await self._exchange(self._workers[w], "ping", (), self.settings.worker_timeout_s)
                    break
                except _WorkerGone as gone:
                    why = gone.why  # replaced (by the timer or the closed socket): try the new one once
            else:
                await self.close_all()
                raise RuntimeError(f"worker process {w} did not start twice; last: {why}")

    def _answered(self, worker: _Worker, message: tuple[Any, ...]) -> None:
        cid, status, payload, live, halted, dropped = message
        call = worker.calls.pop(cid, None)
        worker.ready = True
        worker.live = int(live)
        if halted > worker.halted:
            self.metrics.sessions_halted.inc(halted - worker.halted)
            worker.halted = int(halted)
        if dropped > worker.dropped:
            self.metrics.recording_dropped.inc(dropped - worker.dropped)
            worker.dropped = int(dropped)
        self._watch(worker)
        if call is not None and not call.future.done():
            call.future.set_result((status, payload))

    def _watch(self, worker: _Worker, delay: float | None = None) -> None:
        """Arm the timer of the call the worker is on now: the oldest unanswered one."""
        if worker.overdue is not None:
            worker.overdue.cancel()
            worker.overdue = None
        if worker.calls and worker.retired is None:
            assert self._loop is not None
            cid, call = next(iter(worker.calls.items()))
            worker.overdue = self._loop.call_later(call.timeout if delay is None else delay, self._frozen, worker, cid)

    def _frozen(self, worker: _Worker, cid: int) -> None:
        call = worker.calls.get(cid)
        if call is None or worker.retired is not None:
            return
        if _readable(worker.sock):  # its answer is here, not read yet (a busy loop): read it first
            self._watch(worker, delay=0.01)
            return
        self._retire(worker, f"its worker process did not answer within {call.timeout:g} s", frozen_on=cid)

    def _closed(self, worker: _Worker) -> None:
        """The worker's socket closed: the process exited (its end closes when it does).
        Every answer it sent before has been read by now."""
        if worker.retired is not None:
            return
        if self._closing and not worker.calls:
            worker.retired = "the service shut down"  # its answer to stop came first
            return
        if not self._closing:
            worker.proc.join(0.05)  # exited: reaped at once (the exit code for the message)
        self._retire(worker, _died(worker))

    def _retire(self, worker: _Worker, why: str, frozen_on: int | None = None, relink: bool = True) -> None:
        """Kill ``worker`` and start another in its slot (``relink``; else the next sweep
        does); its sessions are lost, its calls fail (the one it froze on as frozen). On the
        loop; when closing, no replacement."""
        if worker.retired is not None:
            return
        worker.retired = why
        pause = self._pause(worker, 0 if worker.ready else worker.failures + 1)
        if worker.overdue is not None:
            worker.overdue.cancel()
        lost = sorted(worker.sessions)
        worker.sessions.clear()
        worker.live = 0  # its sessions no longer count against the cap
        for sid in lost:
            self._route.pop(sid, None)
            self._lost[sid] = why
        while len(self._lost) > _LOST_KEPT:
            self._lost.popitem(last=False)
        for cid, call in worker.calls.items():
            if not call.future.done():
                call.future.set_exception(_WorkerGone(why, frozen=cid == frozen_on))
        worker.calls.clear()
        if worker.proc.is_alive():
            worker.proc.kill()
        if worker.link is not None and worker.link.transport is not None:
            worker.link.transport.abort()
        self._background(asyncio.to_thread(worker.proc.join, 5))
        if lost and self.settings.recordings_dir is not None:
            threading.Thread(target=repair_unfinished, args=(self.settings.recordings_dir, lost), daemon=True, name="recording-repair").start()
        slot = next((w for w, current in enumerate(self._workers) if current is worker), None)
        log_event("worker.retired", level="error", worker=slot, pid=worker.proc.pid, reason=why, sessions_lost=len(lost), respawn_in_s=pause)
        if slot is not None and relink and not self._closing:
            self._relink(slot, worker)

    # ------------------------------------------------------------------- calls
    async def _exchange(self, worker: _Worker, op: str, args: tuple[Any, ...], timeout: float) -> tuple[str, Any]:
        """Send one call and await its answer (status, payload); ``_WorkerGone`` when the worker
        is or gets retired before it answers. A caller cancelled meanwhile still waits for
        the answer (bounded by the worker's timer) before it gives up: until then the call
        may be running, and the session's admission (``StepAdmission``) must stay held (a
        step; other calls give up at once)."""
        if worker.retired is None and worker.link is None and worker.linking is not None:
            await asyncio.shield(worker.linking)
        if worker.retired is None and (worker.link is None or not worker.link.usable()):
            self._retire(worker, _died(worker))
        if self._closing and op != "stop":
            raise unavailable("the service is shutting down")
        if worker.retired is not None:
            raise _WorkerGone(worker.retired, frozen=False)
        assert self._loop is not None and worker.link is not None and worker.link.transport is not None
        queue_s = self._queue_s(worker)
        if not worker.ready:
            timeout = max(timeout, STARTUP_TIMEOUT_S)
        cid = next(self._ids)
        frame = _Link.frame((cid, op, args, time.monotonic() + queue_s))
        future: asyncio.Future[tuple[str, Any]] = self._loop.create_future()
        worker.calls[cid] = _Call(timeout, future)
        worker.link.transport.write(frame)
        if len(worker.calls) == 1:
            self._watch(worker)
        if op != "step":
            return await future
        try:
            return await asyncio.shield(future)
        except asyncio.CancelledError:
            with contextlib.suppress(Exception):
                await asyncio.shield(future)
            raise

    def _queue_s(self, worker: _Worker) -> float:
        """How long after it is sent a call may wait in the worker's queue before the worker
        refuses it: ``worker_timeout_s``, or the start-up allowance before its first answer."""
        return self.settings.worker_timeout_s if worker.ready else max(self.settings.worker_timeout_s, STARTUP_TIMEOUT_S)

    async def _call(self, w: int, op: str, *args: Any, sid: str | None = None) -> Any:
        worker = self._workers[w]
        timeout = self.settings.worker_timeout_s * (CREATE_TIMEOUT_FACTOR if op == "create" else 1)
        queue_s = self._queue_s(worker)
        try:
            status, payload = await self._exchange(worker, op, args, timeout)
        except _WorkerGone as gone:
            if gone.frozen:
                raise unavailable(f"{'session ' + repr(sid) + ': ' if sid else ''}{gone.why}; it was restarted and its sessions are lost (they answer 410)") from None
            raise worker_lost(sid, gone.why) if sid else unavailable(f"{gone.why}; it was restarted, retry") from None
        if status == "expired":
            whose = "holding this session" if sid else "chosen for this call"
            raise unavailable(f"the worker process {whose} did not take the call within {queue_s:g} s (it was busy); the call was not run, retry")
        if status == "err":
            raise from_wire(payload)
        return payload

    def _blocking(self, coro: Any) -> Any:
        """Run a call's coroutine on the service's loop from a route's thread, and wait for it."""
        loop = self._loop
        try:
            on_loop = asyncio.get_running_loop() is loop
        except RuntimeError:
            on_loop = False
        if loop is None or on_loop:
            coro.close()
            raise InternalError("a worker call was made outside a thread of the running service")
        return asyncio.run_coroutine_threadsafe(coro, loop).result()

    def _worker_of(self, sid: str) -> int:
        w = self._route.get(sid)
        if w is None:
            lost = self._lost.get(sid)
            if lost is not None:
                raise worker_lost(sid, lost)
            raise not_found(f"no session {sid!r}: create one with POST /v1/sessions (sessions do not survive a restart of the service)")
        return w

    def live_count(self) -> int:
        """Live sessions (an upper bound, never a worker call: see the module docstring)."""
        return sum(wk.live for wk in self._workers) + self._creating

    async def _create(self, body: SessionCreate) -> _Created:
        if self.live_count() >= self.settings.max_sessions:
            raise too_many_sessions(self.settings.max_sessions)
        usable = [i for i, wk in enumerate(self._workers) if wk.retired is None]
        if not usable:
            raise unavailable("no worker process is running (a replacement could not be started yet); retry")
        self._creating += 1
        w = min(usable, key=lambda i: (self._workers[i].live + self._workers[i].pending, len(self._workers[i].sessions)))
        reserved = self._workers[w]
        reserved.pending += 1
        try:
            out = await self._call(w, "create", body.model_dump(mode="json"))
            if self._workers[w] is not reserved:  # pragma: no cover - replaced between the answer and here
                raise worker_lost(out["id"], reserved.retired or "its worker process was replaced")
            reserved.sessions.add(out["id"])
            self._route[out["id"]] = w
        finally:
            self._creating -= 1
            reserved.pending -= 1
        self.metrics.sessions_created.inc()
        return _Created(out["id"], out)

    def create(self, body: SessionCreate) -> _Created:
        return self._blocking(self._create(body))

    def created_body(self, s: _Created) -> dict[str, Any]:
        return s.body

    async def step_json(self, sid: str, req: StepRequest) -> bytes:
        """One step, awaited on the loop: the JSON bytes of its answer, encoded by the worker."""
        t0 = time.perf_counter()
        body, status, reason, timings = await self._call(self._worker_of(sid), "step", sid, req, sid=sid)
        self.metrics.observe_step(status, reason, time.perf_counter() - t0, timings)
        return body

    async def _state(self, sid: str) -> dict[str, Any]:
        return await self._call(self._worker_of(sid), "state", sid, sid=sid)

    def state(self, sid: str) -> dict[str, Any]:
        return self._blocking(self._state(sid))

    async def _delete(self, sid: str) -> dict[str, Any]:
        w = self._worker_of(sid)
        out = await self._call(w, "delete", sid, sid=sid)
        self._route.pop(sid, None)
        self._workers[w].sessions.discard(sid)
        return out

    def delete(self, sid: str) -> dict[str, Any]:
        return self._blocking(self._delete(sid))

    async def _recording_file(self, sid: str) -> tuple[Path, bool]:
        if sid not in self._route:
            past = past_recording(self.settings.recordings_dir, sid)
            if past is not None:
                return past, False  # a lost session's, or one of an earlier run
        path, temporary = await self._call(self._worker_of(sid), "recording", sid, sid=sid)
        return Path(path), bool(temporary)

    def recording_file(self, sid: str) -> tuple[Path, bool]:
        return self._blocking(self._recording_file(sid))

    async def sweep(self) -> None:
        """Each worker sweeps its own sessions; here: start a worker in a slot whose
        replacement could not be started, retire a dead process (its socket normally says so
        first, after its last answers are read; a process found dead by two sweeps in a row is
        retired here), ping idle workers (a frozen one is retired by the ping's timer), which
        also refreshes the live counts."""
        for w in range(len(self._workers)):
            if self._closing:
                return
            worker = self._workers[w]
            if worker.retired is not None:
                self._relink(w, worker)
                continue
            if not worker.proc.is_alive():
                if worker.seen_dead or worker.link is None:
                    self._retire(worker, _died(worker))
                worker.seen_dead = True
                continue
            if worker.calls or not worker.ready or worker.link is None:
                continue
            try:
                await self._exchange(worker, "ping", (), self.settings.worker_timeout_s)
            except _WorkerGone:
                pass  # retired by its timer: replaced already

    async def close_all(self, why: str = "shutdown") -> None:
        """Stop every worker (each closes its sessions and recordings first, for ``why``), all
        at once; a worker gets ``worker_timeout_s`` plus ``STOP_GRACE_S`` for that, then it is killed."""
        self._closing = True
        workers = list(self._workers)

        async def stop(worker: _Worker) -> None:
            with contextlib.suppress(_WorkerGone):
                await self._exchange(worker, "stop", (why,), self.settings.worker_timeout_s + STOP_GRACE_S)
            await asyncio.to_thread(worker.proc.join, 10)
            if worker.proc.is_alive():
                worker.proc.kill()
                await asyncio.to_thread(worker.proc.join, 5)
            if worker.link is not None and worker.link.transport is not None:
                worker.link.transport.close()

        await asyncio.gather(*(stop(worker) for worker in workers), return_exceptions=True)
