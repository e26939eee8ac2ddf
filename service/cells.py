"""The cells the service serves by name: the bundled ones and the operator's.

``servoplan serve --cells DIR`` (or ``$SERVOPLAN_CELLS``) names a directory of cell files
(``*.toml`` in it and one level down, with their URDFs and meshes beside them: trusted
files on the server). Each is read and validated at start-up exactly as ``load_cell``
does (schema, URDF, meshes, limits, start configuration); a file that fails, or whose
name is already taken, is logged and skipped, never served, like a bad roadmap.

A session names a served cell by its name, or sends an inline cell. An inline cell's
``robot.urdf`` is a robot file *name*: a bundled robot (``crs_a465.urdf``, ``ur5.urdf``) or
the file name of a robot that a served cell uses (with that cell's package path), never a
path. Answers carry names and hashes only, never server paths.
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from planner.cell import BUNDLED_CELLS, Cell, CellError, bundled_robots, cell_files, load_cell, parse_cell
from service.errors import validation
from service.logs import log_event
from service.redact import redact_paths


@dataclass
class ServedCell:
    name: str
    cell: Cell
    origin: str  # "bundled" or the file name in the cells directory
    dof: int

    def info(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "robot": Path(self.cell.robot.urdf).name,
            "dof": self.dof,
            "content_hash": self.cell.content_hash(),
            "source": self.origin,
        }


class CellRegistry:
    """Bundled cells and the operator's, by name; the robot files inline cells may name."""

    def __init__(self, directory: Path | None = None) -> None:
        self.directory = directory
        self.items: dict[str, ServedCell] = {}
        self.skipped: list[dict[str, str]] = []
        self.robots: dict[str, tuple[Path, tuple[Path, ...]]] = {}  # file name -> (URDF, package path)
        self._bundled_robots = set(bundled_robots())
        for name in BUNDLED_CELLS:
            cell = load_cell(name)
            self.items[name] = ServedCell(name, cell, "bundled", len(cell.start.q_deg))
        if directory is not None:
            self.load_dir(directory)

    def load_dir(self, directory: Path) -> None:
        if not directory.is_dir():
            log_event("cells.missing_dir", level="warning", directory=str(directory))
            self.skipped.append({"file": directory.name, "reason": "cell directory does not exist"})
            return
        for path in cell_files(directory):
            rel = str(path.relative_to(directory))
            try:
                cell = load_cell(path)
            except CellError as exc:
                self._skip(rel, str(exc), directory)
                continue
            except Exception as exc:  # noqa: BLE001 - a file must never take the service down
                self._skip(rel, f"{type(exc).__name__}: {exc}", directory)
                continue
            if cell.name in self.items:
                self._skip(rel, f"cell name {cell.name!r} is already served ({self.items[cell.name].origin})")
                continue
            robot = Path(cell.robot.urdf).name
            urdf = cell.urdf_path().resolve()
            if robot in self._bundled_robots and urdf != Path(str(resources.files("planner.robots").joinpath(robot))).resolve():
                self._skip(rel, f"robot file name {robot!r} is a bundled robot's; rename the URDF")
                continue
            known = self.robots.get(robot)
            if known is not None and known[0] != urdf:
                self._skip(rel, f"robot file name {robot!r} is already used by another served cell for a different file")
                continue
            if robot not in self._bundled_robots:
                self.robots[robot] = (urdf, tuple(cell.package_path()))
            self.items[cell.name] = ServedCell(cell.name, cell, rel, len(cell.start.q_deg))
            log_event("cell.loaded", name=cell.name, file=rel, robot=robot, dof=len(cell.start.q_deg))

    def _skip(self, file: str, reason: str, directory: Path | None = None) -> None:
        """Logged as it is; listed (``GET /v1/cells``) with the cell directory as ``<cells>``
        and any other server path by its file name."""
        log_event("cell.skipped", level="warning", file=file, reason=reason)
        self.skipped.append({"file": file, "reason": redact_paths(reason, directory, "<cells>")})

    # ------------------------------------------------------------------ lookups
    def get(self, name: str) -> Cell | None:
        item = self.items.get(name)
        return None if item is None else item.cell

    def resolve(self, spec: str | dict[str, Any]) -> tuple[Cell, str]:
        """The cell a session asks for: (cell, "name" or "inline"); InvalidInput (422) otherwise."""
        if isinstance(spec, str):
            cell = self.get(spec)
            if cell is None:
                raise validation(f"cell: {spec!r} is not a bundled cell nor one served from the cell directory; use one of {', '.join(self.items)} (GET /v1/cells) or send the whole cell object")
            return cell, spec
        robot = spec.get("robot") if isinstance(spec, dict) else None
        urdf = robot.get("urdf") if isinstance(robot, dict) else None
        names = sorted(self._bundled_robots | set(self.robots))
        if isinstance(urdf, str) and ("/" in urdf or "\\" in urdf or urdf.startswith(".")):
            raise validation(f"cell.robot.urdf: an inline cell names a bundled robot file or a served cell's robot file, not a path ({urdf!r}); served robots: {', '.join(names)}")
        if isinstance(robot, dict) and robot.get("package_path"):
            raise validation("cell.robot.package_path: not allowed in an inline cell (the served robot's package path is used)")
        if isinstance(urdf, str) and urdf not in names:
            raise validation(f"cell.robot.urdf: {urdf!r} is not a bundled robot file nor a served cell's; use one of {', '.join(names)}")
        try:
            cell = parse_cell(spec, "cell", robots=self.robots)
        except CellError as exc:
            raise validation(redact_paths(str(exc))) from None
        return cell, "inline"

    def listing(self) -> dict[str, Any]:
        return {"cells": [c.info() for c in self.items.values()], "skipped": list(self.skipped)}

    def __len__(self) -> int:
        return len(self.items)
