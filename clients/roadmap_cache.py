"""The roadmap cache: a cell's roadmap built once and reused, keyed by its content hash and
the certificate version this code gives it (so a change of bounds, distances or shapes
builds a new one)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from rich.console import Console


def cache_dir() -> Path:
    return Path(os.environ.get("SERVOPLAN_CACHE", Path.home() / ".cache" / "servoplan"))


def _view_tag(cell: Any) -> str:
    """The file-name part for a cell whose roadmap draws view-set milestones (``[roadmap]``)."""
    r = cell.roadmap
    return "" if r.view_share == 0 else f"-view{r.view_share:g}-{r.view_pad_deg:g}-{r.view_margin_px:g}"


def cached_roadmap(cell: Any, milestones: int = 2000, seed: int = 0, console: Console | None = None, directory: Path | None = None, executor: Any = None,
                   progress: Any = None):  # noqa: ANN201
    """The cell's roadmap from the cache (keyed by its content hash and certificate
    version), built if missing (on ``executor``, with ``progress``, see ``build_roadmap``): (roadmap, path, reused)."""
    from planner.roadmap import Roadmap, RoadmapError, build_roadmap, certificate_version

    directory = directory or cache_dir() / "roadmaps"
    path = directory / f"{cell.name}-{cell.content_hash()[:16]}-{certificate_version(cell)[:12]}-{milestones}-{seed}{_view_tag(cell)}.npz"
    if path.is_file():
        try:
            return Roadmap.load(path, cell), path, True
        except RoadmapError as exc:
            if console:
                console.print(f"[yellow]cached roadmap unusable, rebuilding:[/] {exc}")
    if console:
        console.print(f"building the roadmap of {cell.name} ({milestones} milestones, once; cached in {directory}) ...")
    rm = build_roadmap(cell, milestones=milestones, seed=seed, executor=executor, progress=progress)
    rm.save(path)
    return rm, path, False
