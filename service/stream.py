"""The streaming session: ``WS /v1/sessions/{id}/stream``, one WebSocket per cell controller.

For cell controllers that step at a fixed rate: the same step request and answer as
``POST /v1/sessions/{id}/step``, one JSON text frame each way, over one connection, with
none of HTTP's per-request work. The REST route stays; both may be used on one session
(steps are admitted one at a time either way).

Protocol
--------
- Handshake: ``Authorization: Bearer <token>`` when the service has a token (as for every
  ``/v1`` route). A missing or wrong token is accepted and at once closed with code
  **1008** (policy violation) and the reason; a session that is unknown or has already
  ended with **4404**.
- Each text frame the client sends is a ``StepRequest`` object; the answer frame is the
  ``StepResponse`` the REST route would give (with ``timings_ms.service_ms``).
- A frame that REST would answer with a 4xx (a field out of range, a decreasing ``t``, a
  busy session: at most one step per session is in flight, REST and stream together) is answered with ``{"error", "message", "status"[, "detail"]}`` and the
  stream stays open: the session is unchanged, as after a REST 4xx.
- A frame that is not a JSON object (binary, not UTF-8, not JSON, not an object) closes
  the stream with **1007** (invalid payload) and the reason; one larger than the service's
  body limit with **1009**.
- The session ended while the stream is open (deleted, forgotten after a halt, or lost with
  its worker): close **4410**.
- Watchdog: no frame for ``watchdog_s`` closes the stream with **4408**; the session is
  halted by the service's watchdog as for REST (later steps answer ``halted``).

Per frame: a plainly valid frame is decoded by ``service.step_wire.plain_step`` (orjson,
checks by hand), any other by ``json.loads`` and pydantic for the exact message; the step
is run by ``service.admission.run_step``, as for REST; no permessage-deflate, uvicorn's
sans-I/O WebSocket protocol (``service.server``).
"""

from __future__ import annotations

import asyncio
import json
from typing import Any

import anyio.to_thread
from fastapi import APIRouter, WebSocket, WebSocketDisconnect
from pydantic import ValidationError

from service.admission import run_step
from service.auth import check_token
from service.errors import DomainError
from service.http_errors import answer, validation_body
from service.schemas import StepRequest
from service.step_wire import plain_step

router = APIRouter()

CLOSE_POLICY = 1008
CLOSE_INVALID = 1007
CLOSE_TOO_BIG = 1009
CLOSE_UNKNOWN = 4404
CLOSE_IDLE = 4408
CLOSE_ENDED = 4410


def _reason(text: str) -> str:
    """A close reason fits in 123 bytes of UTF-8."""
    raw = text.encode("utf-8")
    return text if len(raw) <= 123 else raw[:120].decode("utf-8", "ignore") + "..."


def _validation_frame(err: ValidationError) -> dict[str, Any]:
    """The REST route's 422 body for the same message (``service.http_errors.validation_body``), with its status."""
    return {**validation_body([{**e, "loc": ("body", *e["loc"])} for e in err.errors()]), "status": 422}  # located as in a REST body


@router.websocket("/v1/sessions/{session_id}/stream")
async def stream(ws: WebSocket, session_id: str) -> None:
    """Step a session over one WebSocket (see the module docstring for the protocol)."""
    app = ws.app
    settings = app.state.settings
    manager = app.state.sessions
    await ws.accept()
    try:
        check_token(settings.token, ws.headers.get("authorization"))  # TokenGate refuses first; kept for apps without it
    except DomainError as exc:
        app.state.metrics.rejected.labels("401").inc()
        await ws.close(CLOSE_POLICY, _reason(exc.message))
        return
    try:
        await anyio.to_thread.run_sync(manager.state, session_id)
    except DomainError as exc:
        status, _, _ = answer(exc)
        await ws.close(CLOSE_UNKNOWN if status in (404, 410) else CLOSE_POLICY, _reason(exc.message))
        return
    state = app.state
    limit = settings.body_limit
    watchdog_s = settings.watchdog_s
    receive = ws.receive
    while True:
        try:
            async with asyncio.timeout(watchdog_s):
                msg = await receive()
        except TimeoutError:
            await ws.close(CLOSE_IDLE, _reason(f"no step for {watchdog_s:g} s (the service's watchdog): the session is halted"))
            return
        if msg["type"] == "websocket.disconnect":
            return
        text = msg.get("text")
        if text is None:
            await ws.close(CLOSE_INVALID, "send each step as a JSON text frame, not binary")
            return
        if len(text) > limit or (4 * len(text) > limit and len(text.encode()) > limit):  # the limit is in bytes, text in characters
            await ws.close(CLOSE_TOO_BIG, _reason(f"frame larger than the service's limit of {limit} bytes"))
            return
        req = plain_step(text)
        if req is None:  # not plainly valid: the ordinary validation, for its exact message
            try:
                data = json.loads(text)
            except ValueError as exc:
                await ws.close(CLOSE_INVALID, _reason(f"frame is not JSON ({exc})"))
                return
            except RecursionError:
                await ws.close(CLOSE_INVALID, _reason("frame is not a step: JSON nested too deep to read"))
                return
            if not isinstance(data, dict):
                await ws.close(CLOSE_INVALID, _reason(f"a step frame is a JSON object with q, features and t, not a {type(data).__name__}"))
                return
            try:
                req = StepRequest.model_validate(data)
            except ValidationError as err:
                app.state.metrics.rejected.labels("422").inc()
                await ws.send_text(json.dumps(_validation_frame(err)))
                continue
        try:
            out = (await run_step(state, session_id, req)).decode()
        except DomainError as exc:
            status, err_body, _ = answer(exc)
            app.state.metrics.rejected.labels(str(status)).inc()
            if status in (404, 410):
                await ws.close(CLOSE_ENDED, _reason(exc.message))
                return
            await ws.send_text(json.dumps({**err_body, "status": status}))
            continue
        try:
            await ws.send_text(out)
        except WebSocketDisconnect:
            return
