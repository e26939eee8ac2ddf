"""``GET /v1/roadmaps``."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Depends

from service.roadmaps import RoadmapRegistry
from service.routes import deps
from service.schemas import RoadmapList

router = APIRouter(tags=["roadmaps"])


@router.get("/roadmaps", response_model=RoadmapList)
async def list_roadmaps(roadmaps: Annotated[RoadmapRegistry, Depends(deps.roadmaps)]) -> dict[str, Any]:
    """The roadmaps loaded at start-up (and the files skipped, with why)."""
    return roadmaps.listing()
