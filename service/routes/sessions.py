"""``/v1/sessions``: create, step, state, delete, recording.

The CPU-bound calls run in threads of their own pools (``service.admission``): a create in
the create pool; a step by ``service.admission.run_step`` after its session's admission (a
second step of a session while one is in flight: 409 at once, no thread taken). State, delete and recording
are plain ``def`` routes (FastAPI's default pool).
"""

from __future__ import annotations

from typing import Annotated, Any

import anyio.to_thread
from fastapi import APIRouter, Depends, Request
from fastapi.responses import FileResponse, JSONResponse
from starlette.background import BackgroundTask

from service.admission import Pools, run_step
from service.asgi import StepJSONResponse
from service.recording_files import verifiable_snapshot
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


@router.post("", status_code=201, response_model=SessionCreated, responses=_errors(409, 413, 422, 429, 503))
async def create_session(body: SessionCreate, sessions: Sessions, pools: Annotated[Pools, Depends(deps.pools)]) -> JSONResponse:
    """Create a servo session from a cell (bundled name or inline object) and an optional roadmap id."""
    s = await anyio.to_thread.run_sync(sessions.create, body, limiter=pools.create)
    return JSONResponse(sessions.created_body(s), status_code=201, headers={"Location": f"/v1/sessions/{s.id}"})


@router.post("/{session_id}/step", response_model=StepResponse, response_class=StepJSONResponse, responses=_errors(404, 409, 410, 413, 422, 503))
async def step(session_id: str, body: StepRequest, request: Request) -> StepJSONResponse:
    """One servo step: the certified command, or a stop with a reason. A session has at most one step in
    flight: a step sent while the session's previous one is still being answered gets 409 at once."""
    # app.state read here rather than by Depends: FastAPI's dependency solving costs more per step than the lookup
    return StepJSONResponse(await run_step(request.app.state, session_id, body))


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
    if temporary:  # a live session's copy: re-encoded with a footer here, in this route's thread
        path = verifiable_snapshot(path, session_id)
    cleanup = BackgroundTask(path.unlink, missing_ok=True) if temporary else None
    return FileResponse(path, media_type="application/octet-stream", filename=f"{session_id}.rrd", background=cleanup)
