"""The one exception the service raises for a request it will not serve, and its JSON form."""

from __future__ import annotations

from typing import Any


class ApiError(Exception):
    """An HTTP error answered as ``{"error": code, "message": message[, "detail": ...]}``."""

    def __init__(self, status: int, code: str, message: str, detail: list[dict[str, Any]] | None = None, headers: dict[str, str] | None = None) -> None:
        super().__init__(message)
        self.status = status
        self.code = code
        self.message = message
        self.detail = detail
        self.headers = headers

    def body(self) -> dict[str, Any]:
        out: dict[str, Any] = {"error": self.code, "message": self.message}
        if self.detail is not None:
            out["detail"] = self.detail
        return out


def validation(message: str, detail: list[dict[str, Any]] | None = None) -> ApiError:
    return ApiError(422, "validation", message, detail)


def not_found(message: str) -> ApiError:
    return ApiError(404, "not_found", message)


def too_many_sessions(limit: int) -> ApiError:
    """The one 429 of both session managers (one process or ``--workers N``)."""
    return ApiError(429, "too_many_sessions", f"the service already runs {limit} live sessions (its limit); DELETE finished sessions or retry later", headers={"Retry-After": "1"})


def worker_lost(sid: str, why: str) -> ApiError:
    """A session whose worker process died or froze (``--workers N``): it is gone for good."""
    return ApiError(410, "session_lost", f"session {sid!r} was lost: {why}; stop the robot and create a new session")


def unavailable(message: str) -> ApiError:
    return ApiError(503, "unavailable", message, headers={"Retry-After": "1"})
