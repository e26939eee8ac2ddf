"""The FastAPI application: ``create_app(settings)``.

Routes (DESIGN.md): ``GET /healthz``, ``GET /metrics``, ``GET /v1/roadmaps``,
``POST /v1/sessions`` (201), ``POST /v1/sessions/{id}/step``, ``GET``/``DELETE
/v1/sessions/{id}``, ``GET /v1/sessions/{id}/recording``. Every error is JSON
``{"error": kind, "message": text[, "detail": [...]]}``.

The step and create endpoints are plain ``def``: FastAPI runs them in its thread pool, so
a CPU-bound solve never blocks the event loop or other sessions' requests.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import time
from collections.abc import AsyncIterator
from importlib import metadata
from typing import Any

from fastapi import APIRouter, Depends, FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse, Response
from starlette.background import BackgroundTask
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.auth import TokenGate, require_token
from service.errors import ApiError
from service.live import live_router
from service.logs import log_event
from service.metrics import Metrics
from service.roadmaps import RoadmapRegistry
from service.schemas import ErrorBody, Health, RoadmapList, SessionCreate, SessionCreated, SessionState, StepRequest, StepResponse
from service.sessions import RecorderFactory, SessionManager
from service.settings import Settings


def _version() -> str:
    try:
        return metadata.version("servoplan")
    except metadata.PackageNotFoundError:  # pragma: no cover
        return "0+unknown"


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
        whole = b"".join(chunks)
        sent = False

        async def replay() -> Message:
            nonlocal sent
            if not sent:
                sent = True
                return {"type": "http.request", "body": whole, "more_body": False}
            return await receive()

        await self.app(scope, replay, send)

    async def _too_large(self, send: Send) -> None:
        await self._reject(send, 413, "too_large", f"request body larger than the service's limit of {self.limit} bytes")

    async def _reject(self, send: Send, status: int, code: str, message: str) -> None:
        if self.on_reject is not None:
            self.on_reject(status)
        body = json.dumps({"error": code, "message": message}).encode()
        await send({"type": "http.response.start", "status": status, "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()), (b"connection", b"close")]})
        await send({"type": "http.response.body", "body": body})


def _run_all(calls: list[Any]) -> None:
    for call in calls:
        call()


def _loc(loc: Any) -> str:
    parts = [str(x) for x in loc]
    if parts and parts[0] in ("body", "path", "query", "header"):
        parts = parts[1:]
    return ".".join(parts) or "(body)"


def _validation_message(errors: list[dict[str, Any]]) -> str:
    lines = []
    for e in errors[:10]:
        kind = e.get("type", "")
        msg = str(e.get("msg", "")).removeprefix("Value error, ")
        if kind == "json_invalid":
            ctx = e.get("ctx", {}) or {}
            return f"the request body is not valid JSON ({ctx.get('error', msg)}); send Content-Type: application/json"
        if kind == "extra_forbidden":
            msg = "unknown field (misspelt?)"
        elif kind == "finite_number":
            msg = "must be a finite number (JSON has no NaN or infinity; send null for an untracked feature)"
        elif kind == "missing":
            msg = "required field missing"
        lines.append(f"{_loc(e.get('loc', ()))}: {msg}")
    if len(errors) > 10:
        lines.append(f"... and {len(errors) - 10} more")
    return "; ".join(lines)


_ERRORS = {
    401: {"model": ErrorBody, "description": "missing or wrong bearer token"},
    404: {"model": ErrorBody, "description": "unknown session"},
    409: {"model": ErrorBody, "description": "conflict"},
    413: {"model": ErrorBody, "description": "body too large"},
    422: {"model": ErrorBody, "description": "invalid input; the message says which field and why"},
}


def create_app(settings: Settings | None = None, recorder_factory: RecorderFactory | None | str = "default") -> FastAPI:
    settings = settings or Settings.from_env()
    metrics = Metrics()
    roadmaps = RoadmapRegistry(settings.roadmaps_dir)
    metrics.roadmaps.set(len(roadmaps))
    if settings.workers > 1:
        from service.shards import ShardedSessions

        manager: Any = ShardedSessions(settings, metrics, settings.workers)
    else:
        manager = SessionManager(settings, roadmaps, metrics, recorder_factory)

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        log_event("service.started", version=_version(), roadmaps=len(roadmaps), skipped=len(roadmaps.skipped), auth=bool(settings.token),
                  recordings=str(settings.recordings_dir) if manager.recording_enabled else None, max_sessions=settings.max_sessions, watchdog_s=settings.watchdog_s)

        async def watchdog() -> None:
            while True:
                await asyncio.sleep(settings.sweep_s)
                try:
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
            await asyncio.to_thread(manager.close_all, "shutdown")
            log_event("service.stopped")

    app = FastAPI(
        title="servoplan",
        version=_version(),
        description="Constraint-aware visual servoing: every answered command is DCC-certified collision-free, within joint and "
        "velocity limits and keeps the tracked features in view, or it is a stop (qdot = 0) with a machine-readable reason. "
        "When the service has a token, every /v1 route needs `Authorization: Bearer <token>`. Steps of different sessions run in "
        f"parallel; two steps of one session sent at once are serialized (the second waits for the first, 409 after {settings.lock_timeout_s:g} s). "
        f"A session not stepped for {settings.watchdog_s:g} s is halted: every later step answers status stopped, reason halted.",
        lifespan=lifespan,
    )
    app.state.settings = settings
    app.state.metrics = metrics
    app.state.roadmaps = roadmaps
    app.state.sessions = manager
    app.add_middleware(BodyLimit, limit=settings.body_limit, on_reject=lambda status: metrics.rejected.labels(str(status)).inc())
    # added last, so outermost: an unauthenticated /v1 request is refused before its body is read
    app.add_middleware(TokenGate, token=settings.token, on_reject=lambda status: metrics.rejected.labels(str(status)).inc())

    @app.exception_handler(ApiError)
    async def _api_error(request: Request, exc: ApiError) -> JSONResponse:
        metrics.rejected.labels(str(exc.status)).inc()
        return JSONResponse(exc.body(), status_code=exc.status, headers=exc.headers)

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        metrics.rejected.labels("422").inc()
        errors = list(exc.errors())
        detail = [{"loc": _loc(e.get("loc", ())), "msg": str(e.get("msg", "")), "type": e.get("type", "")} for e in errors[:50]]
        return JSONResponse({"error": "validation", "message": _validation_message(errors), "detail": detail}, status_code=422)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        if exc.status_code == 400 and exc.detail == "There was an error parsing the body":
            # FastAPI's answer to a body it cannot even decode (not UTF-8): the same 422 as malformed JSON
            cause = exc.__cause__
            why = f"{type(cause).__name__}: {cause}" if cause is not None else "unreadable"
            metrics.rejected.labels("422").inc()
            return JSONResponse({"error": "validation", "message": f"the request body is not valid JSON ({why}); send UTF-8 JSON with Content-Type: application/json"}, status_code=422)
        metrics.rejected.labels(str(exc.status_code)).inc()
        code = {404: "not_found", 405: "method_not_allowed"}.get(exc.status_code, "http_error")
        message = f"no route {request.method} {request.url.path}; see /docs" if exc.status_code in (404, 405) else str(exc.detail)
        return JSONResponse({"error": code, "message": message}, status_code=exc.status_code, headers=getattr(exc, "headers", None))

    # ------------------------------------------------------------------ open
    @app.get("/healthz", response_model=Health, tags=["operations"])
    def healthz() -> dict[str, Any]:
        """Liveness."""
        return {"status": "ok", "version": _version(), "sessions": manager.live_count(), "roadmaps": len(roadmaps)}

    @app.get("/metrics", tags=["operations"], response_class=Response)
    def prometheus() -> Response:
        """Prometheus text exposition."""
        metrics.live_sessions.set(manager.live_count())
        return Response(metrics.render(), media_type=metrics.content_type)

    # -------------------------------------------------------------------- v1
    v1 = APIRouter(prefix="/v1", dependencies=[Depends(require_token)], responses={401: _ERRORS[401]})

    @v1.get("/roadmaps", response_model=RoadmapList, tags=["roadmaps"])
    def list_roadmaps() -> dict[str, Any]:
        """The roadmaps loaded at start-up (and the files skipped, with why)."""
        return roadmaps.listing()

    @v1.post("/sessions", status_code=201, response_model=SessionCreated, tags=["sessions"], responses={k: _ERRORS[k] for k in (409, 413, 422)} | {429: {"model": ErrorBody, "description": "too many live sessions"}})
    def create_session(body: SessionCreate) -> JSONResponse:
        """Create a servo session from a cell (bundled name or inline object) and an optional roadmap id."""
        s = manager.create(body)
        return JSONResponse(manager.created_body(s), status_code=201, headers={"Location": f"/v1/sessions/{s.id}"})

    @v1.post("/sessions/{session_id}/step", response_model=StepResponse, tags=["sessions"], responses={k: _ERRORS[k] for k in (404, 409, 413, 422)})
    def step(session_id: str, body: StepRequest) -> Response:
        """One servo step: the certified command, or a stop with a reason."""
        later: list[Any] = []
        out = manager.step(session_id, body, defer=later)
        return Response(json.dumps(out, allow_nan=False), media_type="application/json", background=BackgroundTask(_run_all, later) if later else None)

    @v1.get("/sessions/{session_id}", response_model=SessionState, tags=["sessions"], responses={404: _ERRORS[404]})
    def get_session(session_id: str) -> dict[str, Any]:
        """Session state."""
        return manager.state(session_id)

    @v1.delete("/sessions/{session_id}", tags=["sessions"], responses={404: _ERRORS[404]})
    def delete_session(session_id: str) -> dict[str, Any]:
        """End the session and close its recording (the recording stays downloadable)."""
        return manager.delete(session_id)

    @v1.get("/sessions/{session_id}/recording", tags=["sessions"], response_class=FileResponse, responses={404: _ERRORS[404], 200: {"content": {"application/octet-stream": {}}, "description": "the .rrd file"}})
    def recording(session_id: str) -> FileResponse:
        """The session's rerun recording (.rrd): the finished file, or a consistent snapshot of a live one."""
        path, temporary = manager.recording_file(session_id)
        cleanup = BackgroundTask(path.unlink, missing_ok=True) if temporary else None
        return FileResponse(path, media_type="application/octet-stream", filename=f"{session_id}.rrd", background=cleanup)

    app.include_router(v1)
    app.include_router(live_router(manager, settings))
    app.state.started = time.time()
    return app
