"""``GET``/``HEAD /healthz`` and ``GET /metrics``: open (no token), never waiting on a session or a worker."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Depends, Response

from planner.version import version
from service.metrics import Metrics
from service.roadmaps import RoadmapRegistry
from service.routes import deps
from service.schemas import Health

router = APIRouter(tags=["operations"])


@router.get("/healthz", response_model=Health)
async def healthz(sessions: Annotated[deps.Sessions, Depends(deps.sessions)], roadmaps: Annotated[RoadmapRegistry, Depends(deps.roadmaps)]) -> dict[str, Any]:
    """Liveness (never waits on a session or a worker process)."""
    return {"status": "ok", "version": version(), "sessions": sessions.live_count(), "roadmaps": len(roadmaps)}


@router.head("/healthz", include_in_schema=False)
async def healthz_head() -> Response:
    return Response(status_code=200)


@router.get("/metrics", response_class=Response)
async def prometheus(sessions: Annotated[deps.Sessions, Depends(deps.sessions)], metrics: Annotated[Metrics, Depends(deps.metrics)]) -> Response:
    """Prometheus text exposition."""
    metrics.live_sessions.set(sessions.live_count())
    return Response(metrics.render(), media_type=metrics.content_type)
