"""``GET /v1/sessions/{id}/recording/live``: a session's recording as it is written.

The recorder appends to ``<recordings>/<id>.rrd`` (``service.recording``: a rerun stream,
written in batches and flushed every 0.25 s); the route sends that file from byte ``offset`` and
then every byte appended to it, for as long as the session is active. The answer is a
plain rerun stream (``application/octet-stream``): ``rerun -`` reads it from stdin, which
is how ``servoplan replay --follow URL ID --web`` shows a running session in the web
viewer. When the session stops being active (halted by the watchdog, deleted, service
shutting down) the route sends what the recorder still writes, up to the file's footer
(rerun's ``RRF2FOOT``), and ends the answer. A finished session's recording is sent whole.

Why a byte stream and not polling ``GET .../recording`` snapshots: a snapshot is the whole
file each time (O(n²) bytes over a session) and the viewer would hold every message once
per snapshot; the tail sends each byte once, with the recorder's flush period as latency,
and a dropped connection resumes from the last byte received (``offset``). It is plain
HTTP, so it passes load balancers that route by the id (``deploy/haproxy.cfg``).
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import AsyncIterator, Callable
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, Depends, Query
from fastapi.responses import StreamingResponse

from service.auth import require_token
from service.errors import DomainError, SessionNotFound, not_found, validation
from service.ids import SESSION_ID_RE, recording_name
from service.schemas import ErrorBody
from service.settings import Settings

CHUNK = 256 * 1024
POLL_S = 0.1  # how often the file is checked for new bytes
STATE_EVERY_S = 0.5  # how often the session is checked for being active
FOOTER = b"RRF2FOOT"  # a finished .rrd ends with this and a 4-byte footer version (rerun 0.41)
SETTLE_MAX_S = 30.0  # after the session stopped, end even without a footer (its recorder died) after this long


def _active(manager: Any, sid: str) -> bool:
    try:
        return manager.state(sid)["state"] == "active"
    except DomainError:
        return False


def _source(manager: Any, settings: Settings, sid: str) -> tuple[Path, bool]:
    """(the recording file, whether the session is still active)."""
    if SESSION_ID_RE.fullmatch(sid) is None:
        raise not_found(f"no session {sid!r}: session ids are [<replica>-]<16 hex digits>")
    if not manager.recording_enabled or settings.recordings_dir is None:
        raise not_found("recording is disabled on this service: no recordings directory is configured (servoplan serve --recordings DIR)")
    try:
        state = manager.state(sid)
    except SessionNotFound:
        path, temporary = manager.recording_file(sid)  # an ended session: its finished file, or the 404
        if temporary:  # it came back to life between the two calls: follow the live file instead
            path.unlink(missing_ok=True)
            return settings.recordings_dir / recording_name(sid), True
        return path, False
    if not state.get("recording"):
        raise not_found(f"session {sid!r} has no recording (the recorder failed to start; see the service log)")
    return settings.recordings_dir / recording_name(sid), state["state"] == "active"


def finished(last: bytes) -> bool:
    """Whether the bytes read so far end with a finished recording's footer."""
    return last[-len(FOOTER) - 4:-4] == FOOTER


async def tail(path: Path, offset: int, active: Callable[[], bool], live: bool) -> AsyncIterator[bytes]:
    """The bytes of ``path`` from ``offset`` on, following appends while ``active()``; once
    the session is not active, up to the recording's footer (the recorder writes what it
    still has queued when the session ends)."""
    fh = await asyncio.to_thread(open, path, "rb")
    try:
        last = b""
        if offset >= len(FOOTER) + 4:
            fh.seek(offset - len(FOOTER) - 4)
            last = fh.read(len(FOOTER) + 4)
        fh.seek(offset)
        now = time.monotonic()
        last_check = now
        stopped_at = None if live else now
        while True:
            chunk = await asyncio.to_thread(fh.read, CHUNK)
            now = time.monotonic()
            if chunk:
                last = (last + chunk)[-len(FOOTER) - 4:]
                yield chunk
                continue
            if stopped_at is None and now - last_check >= STATE_EVERY_S:
                last_check = now
                if not await asyncio.to_thread(active):
                    stopped_at = now
            if stopped_at is not None and (finished(last) or now - stopped_at >= SETTLE_MAX_S):
                return
            await asyncio.sleep(POLL_S)
    finally:
        fh.close()


def live_router(manager: Any, settings: Settings) -> APIRouter:
    router = APIRouter(prefix="/v1", dependencies=[Depends(require_token)], responses={401: {"model": ErrorBody, "description": "missing or wrong bearer token"}})

    @router.get(
        "/sessions/{session_id}/recording/live",
        tags=["sessions"],
        response_class=StreamingResponse,
        responses={404: {"model": ErrorBody, "description": "unknown session, or no recording"}, 422: {"model": ErrorBody, "description": "offset beyond the recording"},
                   200: {"content": {"application/octet-stream": {}}, "description": "the .rrd stream, growing while the session is active"}},
    )
    def live(session_id: str, offset: Annotated[int, Query(ge=0, description="bytes already received: resume a dropped stream here")] = 0) -> StreamingResponse:
        """The session's rerun recording as it is written (``rerun -`` reads it): from ``offset``,
        then every new byte while the session is active; the answer ends when the session does."""
        path, is_live = _source(manager, settings, session_id)
        deadline = time.monotonic() + 5
        while not path.is_file():  # the recorder creates the file when the session is created
            if time.monotonic() > deadline:
                raise not_found(f"session {session_id!r}: the recording has no data yet")
            time.sleep(0.05)
        size = path.stat().st_size
        if offset > size:
            raise validation(f"offset: {offset} is beyond the recording's {size} bytes; resume from the number of bytes received")
        return StreamingResponse(
            tail(path, offset, lambda: _active(manager, session_id), is_live),
            media_type="application/octet-stream",
            headers={"Cache-Control": "no-store", "X-Accel-Buffering": "no", "X-Servoplan-Session-Active": "1" if is_live else "0"},
        )

    return router
