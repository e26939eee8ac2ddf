"""Bearer-token authentication of the ``/v1`` routes.

When the service has a token (``SERVOPLAN_TOKEN``), every ``/v1`` request must carry
``Authorization: Bearer <token>``; the comparison is constant-time. Without a token the
routes are open, and ``servoplan serve`` refuses to bind anything but loopback.
"""

from __future__ import annotations

import hmac

from fastapi import Request

from service.errors import ApiError

_CHALLENGE = {"WWW-Authenticate": 'Bearer realm="servoplan"'}


def check_token(expected: str | None, header: str | None) -> None:
    """Raise a 401 ApiError unless ``header`` is ``Bearer <expected>`` (or no token is configured)."""
    if not expected:
        return
    if not header:
        raise ApiError(401, "unauthorized", "missing Authorization header: send 'Authorization: Bearer <token>' (the service's SERVOPLAN_TOKEN)", headers=_CHALLENGE)
    scheme, _, value = header.strip().partition(" ")
    if scheme.lower() != "bearer" or not value.strip():
        raise ApiError(401, "unauthorized", "Authorization header must be 'Bearer <token>'", headers=_CHALLENGE)
    if not hmac.compare_digest(value.strip().encode("utf-8"), expected.encode("utf-8")):
        raise ApiError(401, "unauthorized", "invalid bearer token", headers=_CHALLENGE)


def require_token(request: Request) -> None:
    """FastAPI dependency for the ``/v1`` routers."""
    check_token(request.app.state.settings.token, request.headers.get("authorization"))
