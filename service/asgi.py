"""Small ASGI pieces the routes and middlewares share: the step's JSON response, and a body given back to ``receive``."""

from __future__ import annotations

from typing import Any

from fastapi.responses import JSONResponse
from starlette.types import Message, Receive


class StepJSONResponse(JSONResponse):
    """A step's answer, already JSON bytes (``service.sessions.answer_json``: orjson of the
    body ``SessionManager.step_body`` builds, its arrays written by orjson's numpy support, no
    validation: the body is built to the ``StepResponse`` shape), encoded in the step's thread.
    FastAPI's own path (validate against ``StepResponse``, ``jsonable_encoder``,
    ``json.dumps``) took 2.5-2.8 ms per answer here. The route keeps
    ``response_model=StepResponse``, so OpenAPI documents the shape, and
    tests/test_service.py checks real answers against that model."""

    def render(self, content: Any) -> bytes:
        return content if isinstance(content, bytes) else super().render(content)


def replay_body(body: bytes, receive: Receive) -> Receive:
    """``receive`` with the body already read given back first."""
    sent = False

    async def again() -> Message:
        nonlocal sent
        if not sent:
            sent = True
            return {"type": "http.request", "body": body, "more_body": False}
        return await receive()

    return again
