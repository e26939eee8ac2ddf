"""The REST step's fast lane: ``POST /v1/sessions/{id}/step`` answered without FastAPI's per-request machinery.

A cell controller's step is the one request the service gets 30-100 times a second per
session. Through FastAPI it paid, per request, the router's path matching, a ``Request``
and its exit stacks, the ``Content-Type`` parsed with ``email.message``, ``json.loads``,
pydantic validation of the body, dependency solving and a thread hop: more than the
controller's own step. ``StepLane`` (ASGI middleware, inside ``TokenGate`` and
``BodyLimit``, so the token and the body limit hold as for every route) takes the step
requests that are plainly valid (``Content-Type: application/json`` exactly, a body
``service.step_wire.plain_step`` accepts) and answers them itself: the same
``SessionManager`` call, the same answer bytes (``StepJSONResponse``), the same error
answers (``service.http_errors.answer``, counted in the metrics). Every other request,
including every invalid step, goes on to the app unchanged, so its answer and message
are FastAPI's as before, and the route stays what OpenAPI documents.

The step is run by ``service.admission.run_step``, as for the route and the stream.
"""

from __future__ import annotations

from typing import Any

from fastapi.responses import JSONResponse
from starlette.types import ASGIApp, Receive, Scope, Send

from service.admission import run_step
from service.asgi import replay_body
from service.auth import route_path
from service.errors import DomainError
from service.http_errors import answer
from service.step_wire import plain_step

_PREFIX = "/v1/sessions/"
_SUFFIX = "/step"
_JSON = b"application/json"


def _content_type(scope: Scope) -> bytes | None:
    for name, value in scope["headers"]:
        if name == b"content-type":
            return value  # type: ignore[no-any-return]
    return None


class StepLane:
    """ASGI middleware: the plainly valid REST steps, answered directly (module docstring)."""

    def __init__(self, app: ASGIApp, state: Any, on_reject: Any) -> None:
        self.app = app
        self.state = state  # the app's state, for run_step (its pools exist once the lifespan ran)
        self.on_reject = on_reject

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["method"] != "POST":
            await self.app(scope, receive, send)
            return
        path = route_path(scope)
        sid = path[len(_PREFIX):-len(_SUFFIX)] if path.startswith(_PREFIX) and path.endswith(_SUFFIX) else ""
        if not sid or "/" in sid or _content_type(scope) != _JSON:
            await self.app(scope, receive, send)
            return
        chunks: list[bytes] = []
        more = True
        while more:
            msg = await receive()
            if msg["type"] == "http.disconnect":
                return
            chunks.append(msg.get("body", b""))
            more = msg.get("more_body", False)
        body = chunks[0] if len(chunks) == 1 else b"".join(chunks)
        req = plain_step(body)
        if req is None:
            await self.app(scope, replay_body(body, receive), send)
            return
        try:
            content = await run_step(self.state, sid, req)
        except DomainError as exc:
            status, err, headers = answer(exc)
            self.on_reject(status)
            await JSONResponse(err, status_code=status, headers=headers or None)(scope, receive, send)
            return
        # the headers StepJSONResponse would send, without building a Response per step
        await send({"type": "http.response.start", "status": 200, "headers": [(b"content-length", str(len(content)).encode()), (b"content-type", _JSON)]})
        await send({"type": "http.response.body", "body": content})

