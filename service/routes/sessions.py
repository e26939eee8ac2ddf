"""``/v1/sessions``: create, step, state, delete, recording.

The CPU-bound calls run in threads of their own pools (``service.admission``): a create in
the create pool, a step in the step pool after its session's admission (a second step of a
session while one is in flight: 409 at once, no thread taken). State, delete and recording
are plain ``def`` routes (FastAPI's default pool).
"""

from __future__ import annotations

import functools
from typing import Annotated, Any

import anyio.to_thread
import pydantic_core
from fastapi import APIRouter, Depends, Request
from fastapi.responses import FileResponse, JSONResponse
from starlette.background import BackgroundTask

from service.admission import Pools, StepAdmission
from service.routes import deps
from service.schemas import ErrorBody, SessionCreate, SessionCreated, SessionState, StepRequest, StepResponse

router = APIRouter(prefix="/sessions", tags=["sessions"])

_ERRORS: dict[int, dict[str, Any]] = {
    404: {"model": ErrorBody, "description": "unknown session (or a recording that does not exist)"},
    409: {"model": ErrorBody, "description": "conflict: the session is busy with another step, or the roadmap is for another cell"},
    410: {"model": ErrorBody, "description": "the session was lost with its worker process (--workers N)"},
    413: {"model": ErrorBody, "description": "body too large"},
    422: {"model": ErrorBody, "description": "invalid input; the message says which field and why"},
    429: {"model": ErrorBody, "description": "too many live sessions (Retry-After)"},
    503: {"model": ErrorBody, "description": "a worker process is not answering (Retry-After)"},
}

Sessions = Annotated[deps.Sessions, Depends(deps.sessions)]


def _errors(*codes: int) -> dict[int | str, dict[str, Any]]:
    return {c: _ERRORS[c] for c in codes}


class StepJSONResponse(JSONResponse):
    """A step's answer serialised explicitly: ``pydantic_core.to_json`` of the plain dict of
    floats and lists ``SessionManager.step_body`` builds (no validation: the dict is built to
    the ``StepResponse`` shape), in the step's thread. Measured on one answer of the bundled
    experiment cell (6.2 kB, 10 points with predictions), loaded 2-core machine: 60-85 us,
    against 700-990 us for ``json.dumps`` and 2.5-2.8 ms for FastAPI's own path (validate
    against ``StepResponse``, ``jsonable_encoder``, ``json.dumps``). The route keeps
    ``response_model=StepResponse``, so OpenAPI documents the shape, and
    tests/test_service.py checks real answers against that model."""

    def render(self, content: Any) -> bytes:
        return content if isinstance(content, bytes) else super().render(content)


def _step_json(sessions: deps.Sessions, sid: str, body: StepRequest) -> bytes:
    return pydantic_core.to_json(sessions.step(sid, body))


@router.post("", status_code=201, response_model=SessionCreated, responses=_errors(409, 413, 422, 429, 503))
async def create_session(body: SessionCreate, sessions: Sessions, pools: Annotated[Pools, Depends(deps.pools)]) -> JSONResponse:
    """Create a servo session from a cell (bundled name or inline object) and an optional roadmap id."""
    s = await anyio.to_thread.run_sync(sessions.create, body, limiter=pools.create)
    return JSONResponse(sessions.created_body(s), status_code=201, headers={"Location": f"/v1/sessions/{s.id}"})


@router.post("/{session_id}/step", response_model=StepResponse, response_class=StepJSONResponse, responses=_errors(404, 409, 410, 413, 422, 503))
async def step(session_id: str, body: StepRequest, request: Request) -> StepJSONResponse:
    """One servo step: the certified command, or a stop with a reason. A session has at most one step in
    flight: a step sent while the session's previous one is still being answered gets 409 at once."""
    # app.state read here rather than by three Depends: FastAPI's dependency solving of each costs
    # more per step than the lookup (service.routes.deps has the same objects for the other routes)
    state = request.app.state
    sessions: deps.Sessions = state.sessions
    pools: Pools = state.pools
    admission: StepAdmission = state.admission
    try_step = getattr(sessions, "try_step", None)  # short steps on the loop (service.sessions.SessionManager.try_step)
    with admission.one_at_a_time(session_id):
        out = try_step(session_id, body) if try_step is not None else None
        if out is not None:
            return StepJSONResponse(pydantic_core.to_json(out))
        content = await anyio.to_thread.run_sync(functools.partial(_step_json, sessions, session_id, body), limiter=pools.steps)
    return StepJSONResponse(content)


@router.get("/{session_id}", response_model=SessionState, responses=_errors(404, 410, 503))
def get_session(session_id: str, sessions: Sessions) -> dict[str, Any]:
    """Session state."""
    return sessions.state(session_id)


@router.delete("/{session_id}", responses=_errors(404, 410, 503))
def delete_session(session_id: str, sessions: Sessions) -> dict[str, Any]:
    """End the session and close its recording (the recording stays downloadable)."""
    return sessions.delete(session_id)


@router.get("/{session_id}/recording", response_class=FileResponse,
            responses=_errors(404, 503) | {200: {"content": {"application/octet-stream": {}}, "description": "the .rrd file"}})
def recording(session_id: str, sessions: Sessions) -> FileResponse:
    """The session's rerun recording (.rrd): the finished file, a consistent snapshot of a live one, or the file of a
    session from before a restart (by its id)."""
    path, temporary = sessions.recording_file(session_id)
    cleanup = BackgroundTask(path.unlink, missing_ok=True) if temporary else None
    return FileResponse(path, media_type="application/octet-stream", filename=f"{session_id}.rrd", background=cleanup)
