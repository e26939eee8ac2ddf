"""The roadmaps the service serves: every ``*.npz`` in the roadmap directory, loaded and
verified at start-up (``Roadmap.load`` checks format, checksum and consistency). A file
that fails is logged (with its path) and skipped, never served; the skip reasons that
``GET /v1/roadmaps`` shows name the file only, never a server path. The id of a roadmap is
its file stem."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from planner.roadmap import Roadmap, RoadmapError
from service.logs import log_event
from service.redact import redact_paths

log = logging.getLogger("servoplan.service")


@dataclass
class LoadedRoadmap:
    id: str
    path: Path
    roadmap: Roadmap

    def info(self) -> dict[str, Any]:
        rm = self.roadmap
        m = rm.meta
        return {
            "id": self.id,
            "cell": m.get("cell"),
            "cell_hash": m.get("cell_hash"),
            "dof": rm.dof,
            "milestones": int(len(rm.milestones)),
            "edges": int(len(rm.edges)),
            "boxes": int(len(rm.boxes_lo)),
            "created": m.get("created"),
            "code_version": m.get("code_version"),
            "certificate_version": m.get("certificate_version"),
        }


class RoadmapRegistry:
    def __init__(self, directory: Path | None = None) -> None:
        self.directory = directory
        self.items: dict[str, LoadedRoadmap] = {}
        self.skipped: list[dict[str, str]] = []
        if directory is not None:
            self.load_dir(directory)

    def load_dir(self, directory: Path) -> None:
        if not directory.is_dir():
            log_event("roadmaps.missing_dir", level="warning", directory=str(directory))
            self.skipped.append({"file": directory.name, "reason": "roadmap directory does not exist"})
            return
        for path in sorted(directory.glob("*.npz")):
            try:
                rm = Roadmap.load(path)
            except RoadmapError as exc:
                self._skip(path, str(exc))
                continue
            except Exception as exc:  # noqa: BLE001 - a file must never take the service down
                self._skip(path, f"{type(exc).__name__}: {exc}")
                continue
            self.items[path.stem] = LoadedRoadmap(path.stem, path, rm)
            log_event("roadmap.loaded", id=path.stem, cell=rm.meta.get("cell"), milestones=int(len(rm.milestones)), boxes=int(len(rm.boxes_lo)))

    def _skip(self, path: Path, reason: str) -> None:
        log_event("roadmap.skipped", level="warning", file=str(path), reason=reason)
        public = reason
        for full in {str(path.resolve()), str(path)}:
            public = public.replace(full, path.name)
        self.skipped.append({"file": path.name, "reason": redact_paths(public, path.parent, "<roadmap directory>")})

    def get(self, rid: str) -> LoadedRoadmap | None:
        return self.items.get(rid)

    def listing(self) -> dict[str, Any]:
        return {"roadmaps": [r.info() for r in self.items.values()], "skipped": list(self.skipped)}

    def __len__(self) -> int:
        return len(self.items)
