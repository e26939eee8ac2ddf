"""What the routes are given (``Depends``): the objects ``create_app`` puts on ``app.state``.

Each is ``async def``: FastAPI runs a plain ``def`` dependency in its thread pool, one
thread hop per dependency per request for an attribute lookup. The step route, the hot
path, takes none of them: it reads ``request.app.state`` itself (service/routes/sessions.py)."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Protocol

from fastapi import Request

from service.admission import Pools, StepAdmission
from service.metrics import Metrics
from service.roadmaps import RoadmapRegistry
from service.schemas import SessionCreate, StepRequest


class Sessions(Protocol):
    """The session manager the routes call: ``service.sessions.SessionManager`` (one process)
    or ``service.shards.ShardedSessions`` (``--workers N``)."""

    recording_enabled: bool

    def live_count(self) -> int: ...
    def create(self, body: SessionCreate) -> Any: ...
    def created_body(self, s: Any) -> dict[str, Any]: ...
    def step(self, sid: str, req: StepRequest) -> dict[str, Any]: ...
    def state(self, sid: str) -> dict[str, Any]: ...
    def delete(self, sid: str) -> dict[str, Any]: ...
    def recording_file(self, sid: str) -> tuple[Path, bool]: ...
    def sweep(self) -> None: ...
    def close_all(self, why: str = "shutdown") -> None: ...


async def sessions(request: Request) -> Sessions:
    return request.app.state.sessions  # type: ignore[no-any-return]


async def metrics(request: Request) -> Metrics:
    return request.app.state.metrics  # type: ignore[no-any-return]


async def roadmaps(request: Request) -> RoadmapRegistry:
    return request.app.state.roadmaps  # type: ignore[no-any-return]


async def pools(request: Request) -> Pools:
    return request.app.state.pools  # type: ignore[no-any-return]


async def admission(request: Request) -> StepAdmission:
    return request.app.state.admission  # type: ignore[no-any-return]
