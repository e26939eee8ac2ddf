"""The errors the service's domain raises for a request it will not serve.

They say *what* went wrong, not how HTTP says it: ``service.http_errors`` maps each kind to
its status and JSON body ``{"error": code, "message": message[, "detail": ...]}`` in one
place. Every message is meant for the client: it names the field or the session and the fix,
never a server path.
"""

from __future__ import annotations

from typing import Any


class DomainError(Exception):
    """A request the service refuses; ``detail`` (optional) lists per-field problems and
    ``retry_after`` (seconds, optional) says when trying again may succeed."""

    def __init__(self, message: str, detail: list[dict[str, Any]] | None = None, retry_after: float | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.detail = detail
        self.retry_after = retry_after


class InvalidInput(DomainError):
    """The request is malformed or out of range (a field, its value and why)."""


class NotFound(DomainError):
    """The thing named does not exist here (a recording, a feature switched off)."""


class SessionNotFound(NotFound):
    """No such session: never created, ended, or from before a restart."""


class SessionBusy(DomainError):
    """The session is answering another step: send one step at a time."""


class RoadmapMismatch(DomainError):
    """The roadmap named was built for another cell."""


class TooManySessions(DomainError):
    """The service runs as many live sessions as it may."""


class SessionLost(DomainError):
    """The session's worker process died or froze: the session is gone for good."""


class Unavailable(DomainError):
    """The service cannot answer now (a worker process is not answering); retry."""


class Unauthorized(DomainError):
    """Missing or wrong bearer token."""


class LoopbackOnly(DomainError):
    """A request on a non-loopback address to a service that may serve only loopback."""


class InternalError(DomainError):
    """A fault of the service itself (a bug or a broken installation)."""


KINDS: dict[str, type[DomainError]] = {cls.__name__: cls for cls in (
    DomainError, InvalidInput, NotFound, SessionNotFound, SessionBusy, RoadmapMismatch, TooManySessions,
    SessionLost, Unavailable, Unauthorized, LoopbackOnly, InternalError,
)}


def to_wire(exc: DomainError) -> tuple[str, str, list[dict[str, Any]] | None, float | None]:
    """A picklable form of ``exc`` (for worker processes' answers)."""
    return type(exc).__name__, exc.message, exc.detail, exc.retry_after


def from_wire(wire: tuple[str, str, list[dict[str, Any]] | None, float | None]) -> DomainError:
    kind, message, detail, retry_after = wire
    return KINDS.get(kind, InternalError)(message, detail, retry_after)


def validation(message: str, detail: list[dict[str, Any]] | None = None) -> InvalidInput:
    return InvalidInput(message, detail)


def not_found(message: str) -> SessionNotFound:
    return SessionNotFound(message)


def too_many_sessions(limit: int) -> TooManySessions:
    """The one refusal of both session managers (one process or ``--workers N``)."""
    return TooManySessions(f"the service already runs {limit} live sessions (its limit); DELETE finished sessions or retry later", retry_after=1)


def worker_lost(sid: str | None, why: str) -> SessionLost:
    return SessionLost(f"session {sid!r} was lost: {why}; stop the robot and create a new session")


def unavailable(message: str) -> Unavailable:
    return Unavailable(message, retry_after=1)
