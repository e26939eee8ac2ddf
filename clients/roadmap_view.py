"""A roadmap in 3-D: milestones as tool positions among the obstacles, edges as lines,
so a user can see where the roadmap covers the cell (``servoplan roadmap info --rerun``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import rerun as rr

from planner.cell import Cell
from planner.roadmap import Roadmap
from planner.robot import Robot
from service.recording import log_obstacles


def write_roadmap_recording(roadmap: Roadmap, cell: Cell, out: Path, max_edges: int = 20_000) -> Path:
    robot = Robot.from_cell(cell)
    tool = robot.fk(roadmap.milestones)[:, :3, 3]
    clearance = roadmap.clearance.min(axis=1)
    rec = rr.RecordingStream("servoplan-roadmap", recording_id=f"roadmap-{roadmap.meta.get('checksum', '')[:12]}")
    out.parent.mkdir(parents=True, exist_ok=True)
    rec.save(str(out))
    scale = np.clip(clearance / max(float(clearance.max()), 1e-9), 0, 1)
    colors = np.stack([255 * (1 - scale), 80 + 120 * scale, 255 * scale], axis=1).astype(np.uint8)
    rec.log("world/milestones", rr.Points3D(tool, colors=colors, radii=0.004), static=True)
    E = roadmap.edges[:max_edges]
    rec.log("world/edges", rr.LineStrips3D(np.stack([tool[E[:, 0]], tool[E[:, 1]]], axis=1), colors=[120, 120, 120, 60], radii=0.0005), static=True)
    log_obstacles(rec, cell.obstacles)
    rec.log("info", rr.TextDocument(f"{len(roadmap.milestones)} milestones, {len(roadmap.edges)} edges, {len(roadmap.boxes_lo)} boxes of cell {cell.name}; colour: clearance (red near, blue far)"), static=True)
    rec.flush()
    rec.disconnect()
    return out
