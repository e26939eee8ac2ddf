"""``GET /v1/cells``."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Depends, Request

from service.cells import CellRegistry
from service.schemas import CellList

router = APIRouter(tags=["cells"])


async def _cells(request: Request) -> CellRegistry:
    return request.app.state.cells  # type: ignore[no-any-return]


@router.get("/cells", response_model=CellList)
async def list_cells(cells: Annotated[CellRegistry, Depends(_cells)]) -> dict[str, Any]:
    """The cells served by name: bundled, and those of the cell directory loaded at start-up (and the files skipped, with why)."""
    return cells.listing()
