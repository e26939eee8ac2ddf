"""``servoplan demo``: the main job on the bundled cell.

Until the service and the MPC exist this runs the part of the job that does: load the
cell, check the kinematics and collision model, build (or reuse) the roadmap, find the
goal configuration and the corridor to it, and say so.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from rich.console import Console


def cache_dir() -> Path:
    import os

    return Path(os.environ.get("SERVOPLAN_CACHE", Path.home() / ".cache" / "servoplan"))


def cached_roadmap(cell, milestones: int = 2000, seed: int = 0, console: Console | None = None):  # noqa: ANN001, ANN201
    """The cell's roadmap from the cache (keyed by the cell's content hash), built if missing."""
    from planner.roadmap import Roadmap, RoadmapError, build_roadmap

    path = cache_dir() / f"roadmap-{cell.name}-{cell.content_hash()[:16]}-{milestones}-{seed}.npz"
    if path.is_file():
        try:
            return Roadmap.load(path, cell), path, True
        except RoadmapError as exc:
            if console:
                console.print(f"[yellow]cached roadmap unusable, rebuilding:[/] {exc}")
    if console:
        console.print(f"building roadmap for {cell.name} ({milestones} milestones) ...")
    rm = build_roadmap(cell, milestones=milestones, seed=seed)
    rm.save(path)
    return rm, path, False


def run_demo(console: Console) -> int:
    from planner.cell import load_cell
    from planner.collision import CollisionWorld
    from planner.dcc import Dcc
    from planner.ik import goal_configuration
    from planner.regions import Regions

    cell = load_cell("paper-experiment")
    world = CollisionWorld.from_cell(cell)
    robot = world.robot
    console.print(f"[bold]cell[/] {cell.name}: {cell.description}")
    console.print(f"robot {robot.name}, {robot.dof} joints, tip {robot.tip_link}; {len(cell.obstacles)} obstacles; margin {cell.collision.margin} m")
    T = robot.fk(np.zeros(robot.dof))
    console.print(f"FK check: flange at q = 0 is at z = {T[2, 3]:.4f} m (DH table: 1.041 m)")
    console.print(f"start q0 [deg] {np.round(np.degrees(cell.q0), 1).tolist()}, clearance {world.distance(cell.q0):.3f} m")
    t0 = time.perf_counter()
    rm, path, cached = cached_roadmap(cell, console=console)
    s = rm.summary()
    console.print(f"roadmap {'reused' if cached else 'built'} in {time.perf_counter() - t0:.1f} s: {s['milestones']} milestones, {s['edges']} edges, {s['boxes']} boxes ({path})")
    goal = goal_configuration(cell, robot=robot, world=world, prefer=cell.q0)
    if not goal.ok:
        console.print("[red]no goal configuration found[/]")
        return 1
    dcc = Dcc(world)
    regions = Regions(dcc, rm)
    corridor = regions.corridor(cell.q0, goal.q)
    console.print(f"goal q* [deg] {np.round(np.degrees(goal.q), 1).tolist()}, clearance {goal.clearance:.3f} m")
    if corridor is None:
        console.print("[red]no certified corridor from q0 to the goal[/]")
        return 1
    console.print(f"corridor: {len(corridor.boxes_lo)} certified boxes through {len(corridor.milestones)} milestones, joint-space length {corridor.length:.2f} rad")
    console.print("[yellow]Not yet done by this demo:[/] the MPC servo loop, the REST service and the recording (issues 4-6).")
    return 0
