"""The FastAPI application: ``create_app(settings)``.

Routes (``service.routes``; docs/architecture.md): ``GET``/``HEAD /healthz``, ``GET /metrics``, ``GET /v1/roadmaps``,
``GET /v1/cells``,
``POST /v1/sessions`` (201), ``POST /v1/sessions/{id}/step``, ``GET``/``DELETE
/v1/sessions/{id}``, ``GET /v1/sessions/{id}/recording``, ``WS /v1/sessions/{id}/stream``
(``service.stream``). ``create_app`` builds what the
routes are given (``app.state``: settings, metrics, roadmaps, the session manager, the step
admission, the thread pools), the middlewares and the lifespan. Every error is JSON
``{"error": kind, "message": text[, "detail": [...]]}`` (``service.http_errors``).

The step and create endpoints run their CPU-bound work in threads (``service.admission``:
one step per session in flight, separate pools for steps and creates), except a step that
is known to be short (``SessionManager.try_step``: about a millisecond, no roadmap), which
runs on the event loop without the thread hop; the plainly valid REST steps are answered
by ``service.step_lane.StepLane`` before FastAPI's routing.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import time
from collections.abc import AsyncIterator
from typing import Any

from fastapi import APIRouter, FastAPI
from starlette.types import ASGIApp, Receive, Scope, Send

from planner.version import version
from service import http_errors
from service.admission import Pools, StepAdmission
from service.asgi import replay_body
from service.auth import TokenGate
from service.cells import CellRegistry
from service.heap import freeze_heap, thaw_heap
from service.live import live_router
from service.logs import log_event
from service.metrics import Metrics
from service.recording_files import repair_unfinished
from service.roadmaps import RoadmapRegistry
from service.routes import cells as cells_routes
from service.routes import health
from service.routes import roadmaps as roadmaps_routes
from service.routes import sessions as sessions_routes
from service.schemas import ErrorBody
from service.sessions import RecorderFactory, SessionManager
from service.settings import Settings, SettingsError, check_bind
from service.step_lane import StepLane
from service.stream import router as stream_router


class BodyLimit:
    """ASGI middleware: bodies larger than ``limit`` bytes get 413 before the app sees them."""

    def __init__(self, app: ASGIApp, limit: int, on_reject: Any = None) -> None:
        self.app = app
        self.limit = limit
        self.on_reject = on_reject

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["method"] in ("GET", "HEAD", "DELETE", "OPTIONS"):
            await self.app(scope, receive, send)
            return
        declared = None
        framed = False  # a Transfer-Encoding: some HTTP parsers let it win over Content-Length
        for name, value in scope.get("headers", []):
            if name == b"content-length":
                try:
                    declared = int(value)
                except ValueError:
                    await self._reject(send, 400, "bad_request", "Content-Length is not a number")
                    return
                if declared > self.limit:
                    await self._too_large(send)
                    return
            elif name == b"transfer-encoding":
                framed = True
        if declared is not None and not framed:
            # the HTTP parser hands the app exactly the declared bytes (more is the next request on the connection)
            await self.app(scope, receive, send)
            return
        chunks: list[bytes] = []
        size = 0
        more = True
        while more:
            msg = await receive()
            if msg["type"] == "http.disconnect":
                return
            body = msg.get("body", b"")
            size += len(body)
            if size > self.limit:
                await self._too_large(send)
                return
            chunks.append(body)
            more = msg.get("more_body", False)
        await self.app(scope, replay_body(b"".join(chunks), receive), send)

    async def _too_large(self, send: Send) -> None:
        await self._reject(send, 413, "too_large", f"request body larger than the service's limit of {self.limit} bytes")

    async def _reject(self, send: Send, status: int, code: str, message: str) -> None:
        if self.on_reject is not None:
            self.on_reject(status)
        body = json.dumps({"error": code, "message": message}).encode()
        await send({"type": "http.response.start", "status": status, "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()), (b"connection", b"close")]})
        await send({"type": "http.response.body", "body": body})


def create_app(settings: Settings | None = None, recorder_factory: RecorderFactory | None | str = "default") -> FastAPI:
    settings = settings or Settings.from_env()
    metrics = Metrics()
    roadmaps = RoadmapRegistry(settings.roadmaps_dir)
    metrics.roadmaps.set(len(roadmaps))
    cells = CellRegistry(settings.cells_dir)
    repair_unfinished(settings.recordings_dir)  # before any session of this run writes there
    sharded = settings.workers > 1  # the manager's start, sweep and close are coroutines on the loop (service.shards)
    if sharded:
        from service.shards import ShardedSessions

        manager: Any = ShardedSessions(settings, metrics, settings.workers)
    else:
        manager = SessionManager(settings, roadmaps, metrics, recorder_factory, cells=cells)

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        try:
            check_bind(settings.host, settings.token)
        except SettingsError as exc:
            log_event("service.refused", level="error", reason=str(exc))
            raise
        app.state.pools = Pools(settings.max_sessions)
        warm_up_ms = None
        if sharded:
            await manager.start()  # linked to this loop; each worker warmed itself up
        else:
            warm_up_ms = round(await asyncio.to_thread(manager.warm_up), 1)  # the first session's first step is not 30-100 ms late
        frozen = freeze_heap()
        log_event("service.started", version=version(), warm_up_ms=warm_up_ms, gc_frozen=frozen, roadmaps=len(roadmaps), skipped=len(roadmaps.skipped), cells=len(cells), cells_skipped=len(cells.skipped), auth=bool(settings.token),
                  recordings=str(settings.recordings_dir) if manager.recording_enabled else None, max_sessions=settings.max_sessions, watchdog_s=settings.watchdog_s)

        async def watchdog() -> None:
            while True:
                await asyncio.sleep(settings.sweep_s)
                try:
                    if sharded:
                        await manager.sweep()
                    else:
                        await asyncio.to_thread(manager.sweep)
                except Exception as exc:  # noqa: BLE001  # pragma: no cover
                    log_event("watchdog.error", level="error", reason=f"{type(exc).__name__}: {exc}")

        task = asyncio.create_task(watchdog())
        try:
            yield
        finally:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
            if sharded:
                await manager.close_all("shutdown")
            else:
                await asyncio.to_thread(manager.close_all, "shutdown")
            thaw_heap()
            log_event("service.stopped")

    app = FastAPI(
        title="servoplan",
        version=version(),
        description="Constraint-aware visual servoing: every answered command is DCC-certified collision-free, within joint and "
        "velocity limits and keeps the tracked features in view, or it is a stop (qdot = 0) with a machine-readable reason. "
        "When the service has a token, every /v1 route needs `Authorization: Bearer <token>`. Steps of different sessions run in "
        "parallel; a session has at most one step in flight: a second step sent before the first is answered gets 409 at once. "
        f"A session not stepped for {settings.watchdog_s:g} s is halted: every later step answers status stopped, reason halted.",
        lifespan=lifespan,
    )
    app.state.settings = settings
    app.state.metrics = metrics
    app.state.roadmaps = roadmaps
    app.state.cells = cells
    app.state.sessions = manager
    app.state.admission = StepAdmission()
    # innermost: the plainly valid REST steps, answered without FastAPI's per-request work (service.step_lane)
    app.add_middleware(StepLane, state=app.state, on_reject=lambda status: metrics.rejected.labels(str(status)).inc())
    app.add_middleware(BodyLimit, limit=settings.body_limit, on_reject=lambda status: metrics.rejected.labels(str(status)).inc())
    # added last, so outermost: an unauthenticated /v1 request is refused before its body is read
    app.add_middleware(TokenGate, token=settings.token, on_reject=lambda status: metrics.rejected.labels(str(status)).inc())

    http_errors.install(app, on_reject=lambda status: metrics.rejected.labels(str(status)).inc())
    app.include_router(health.router)
    # the token of every /v1 request is checked once, by TokenGate
    v1 = APIRouter(prefix="/v1", responses={401: {"model": ErrorBody, "description": "missing or wrong bearer token"}})
    v1.include_router(roadmaps_routes.router)
    v1.include_router(cells_routes.router)
    v1.include_router(sessions_routes.router)
    app.include_router(v1)
    app.include_router(stream_router)
    app.include_router(live_router(manager, settings))
    app.state.started = time.time()
    return app
