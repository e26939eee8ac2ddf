"""Small ASGI pieces the routes and middlewares share: the step's JSON response, and a body given back to ``receive``."""

from __future__ import annotations

from typing import Any

from fastapi.responses import JSONResponse
from starlette.types import Message, Receive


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
