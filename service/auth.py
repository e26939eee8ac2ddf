"""Bearer-token authentication of the ``/v1`` routes.

When the service has a token (``SERVOPLAN_TOKEN``), every ``/v1`` request must carry
``Authorization: Bearer <token>``; the comparison is constant-time. Without a token the
routes are open, and ``servoplan serve`` refuses to bind anything but loopback.

The rule is enforced where requests arrive too, whatever server runs the app: without a
token (or with one shorter than ``MIN_TOKEN_LENGTH``), a request that reached the service on
a non-loopback address (the ASGI scope's ``server``: the local address of its connection)
is answered 403, so ``create_app`` served on 0.0.0.0 by another ASGI server stays local.
"""

from __future__ import annotations

import functools
import hmac
import json
from typing import Any

from fastapi import Request

from service.errors import DomainError, LoopbackOnly, Unauthorized
from service.http_errors import answer
from service.settings import MIN_TOKEN_LENGTH, TOKEN_ENV, is_loopback

def check_token(expected: str | None, header: str | None) -> None:
    """Raise ``Unauthorized`` unless ``header`` is ``Bearer <expected>`` (or no token is configured)."""
    if not expected:
        return
    if not header:
        raise Unauthorized("missing Authorization header: send 'Authorization: Bearer <token>' (the service's SERVOPLAN_TOKEN)")
    scheme, _, value = header.strip().partition(" ")
    if scheme.lower() != "bearer" or not value.strip():
        raise Unauthorized("Authorization header must be 'Bearer <token>'")
    if not hmac.compare_digest(value.strip().encode("utf-8"), expected.encode("utf-8")):
        raise Unauthorized("invalid bearer token")


async def require_token(request: Request) -> None:
    """FastAPI dependency for the ``/v1`` routers (``async``: no thread hop for a header compare)."""
    check_token(request.app.state.settings.token, request.headers.get("authorization"))


def route_path(scope: Any) -> str:
    """The path the app's routes match: the scope's ``path`` less its ``root_path`` (as
    Starlette's router does), so ``/api/v1/...`` under ``--root-path /api`` is a ``/v1`` path."""
    path: str = scope.get("path", "")
    root: str = scope.get("root_path", "")
    if root and path.startswith(root) and (len(path) == len(root) or path[len(root)] == "/"):
        return path[len(root):]
    return path


class TokenGate:
    """ASGI middleware: with a token configured, a ``/v1`` request (HTTP or WebSocket) without
    the right bearer token is answered 401 before anything reads its body. It is the one check
    of the token on ``create_app``'s ``/v1`` routes (they carry no ``require_token`` dependency
    of their own, which ran on every request again after FastAPI had parsed the body)."""

    def __init__(self, app: Any, token: str | None, on_reject: Any = None) -> None:
        self.app = app
        self.token = token
        self.on_reject = on_reject
        self.loopback_only = not token or len(token) < MIN_TOKEN_LENGTH

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        try:
            if self.loopback_only:
                check_local(scope.get("server"), self.token)
            path = route_path(scope)
            if self.token and (path == "/v1" or path.startswith("/v1/")):
                header = None
                for name, value in scope.get("headers", []):
                    if name == b"authorization":
                        header = value.decode("latin-1")
                        break
                check_token(self.token, header)
        except DomainError as exc:
            status, content, extra = answer(exc)
            if self.on_reject is not None:
                self.on_reject(status)
            if scope["type"] == "websocket":
                # accepted, then closed with the reason: a client sees why (a close before the
                # accept reaches it only as an HTTP 403 without a message)
                await receive()
                await send({"type": "websocket.accept"})
                await send({"type": "websocket.close", "code": 1008, "reason": exc.message[:120]})
                return
            body = json.dumps(content).encode()
            headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
            headers += [(k.lower().encode("latin-1"), v.encode("latin-1")) for k, v in extra.items()]
            await send({"type": "http.response.start", "status": status, "headers": headers})
            await send({"type": "http.response.body", "body": body})
            return
        await self.app(scope, receive, send)


_is_loopback = functools.lru_cache(maxsize=256)(is_loopback)  # per request: the few local addresses of the service's sockets


def check_local(server: Any, token: str | None) -> None:
    """Raise ``LoopbackOnly`` when a request arrived on a non-loopback address (``server``: the
    ASGI scope's (host, port); None for a Unix socket, which is local)."""
    if server is None or _is_loopback(str(server[0])):
        return
    why = "no token" if not token else f"a token shorter than {MIN_TOKEN_LENGTH} characters"
    raise LoopbackOnly(
        f"this service has {why}, so it answers only on loopback (127.0.0.1); its operator must set {TOKEN_ENV} "
        f"(at least {MIN_TOKEN_LENGTH} random characters) to serve other addresses",
    )
