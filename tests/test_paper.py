"""Reproduce the paper in simulation: both cells converge with zero violations; IBVS beside them."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import pytest

from sim.plant import Plant
from sim.plots import plot_episode
from sim.episode import episode_ok, run_episode
from controller.ibvs import IbvsController
from controller.mpc_servo import MpcServo
from controller.task import ServoTask
from planner.cell import load_cell
from planner.dcc import Dcc
from planner.ik import goal_configuration
from planner.regions import Regions
from planner.roadmap import build_roadmap


def test_paper_simulation_converges(tmp_path: Path) -> None:
    cell = load_cell("paper-simulation")
    task = ServoTask.from_cell(cell)
    res = run_episode(MpcServo(task), Plant.from_cell(cell), max_steps=3000)
    print("paper-simulation MPC:", {k: res[k] for k in ("converged", "steps", "final_error_px", "violations")})
    assert episode_ok(res), res["reason"]
    files = plot_episode(res["history"], task, tmp_path, cell.name)
    assert [f.name for f in files] == ["fig3_image.png", "fig4_camera_path.png", "fig5_joints.png", "fig6_velocities.png"]
    assert all(f.stat().st_size > 10_000 for f in files)


def test_ibvs_breaks_joint_limits_on_the_simulation() -> None:
    cell = load_cell("paper-simulation")
    res = run_episode(IbvsController(ServoTask.from_cell(cell)), Plant.from_cell(cell), max_steps=3000)
    print("paper-simulation IBVS:", {k: res[k] for k in ("converged", "steps", "violations")})
    assert res["violations"]["joint"] > 0


@pytest.mark.parametrize("mode", ["online", "roadmap"])
def test_paper_experiment_converges_without_collision(mode: str) -> None:
    cell = load_cell("paper-experiment")
    task = ServoTask.from_cell(cell)
    roadmap = build_roadmap(cell, milestones=300, seed=0, world=task.world) if mode == "roadmap" else None
    regions = Regions(Dcc(task.world), roadmap)
    goal = goal_configuration(cell, robot=task.robot, world=task.world, prefer=cell.q0)
    sources: Counter[str] = Counter()
    res = run_episode(
        MpcServo(task, regions=regions, goal_q=goal.q),
        Plant.from_cell(cell, world=task.world),
        max_steps=2000,
        on_step=lambda k, r, p: sources.update([r.region_source or r.reason]),
    )
    print(f"paper-experiment MPC ({mode}):", {k: res[k] for k in ("converged", "steps", "final_error_px", "min_clearance_m", "violations")}, dict(sources))
    assert episode_ok(res), res["reason"]
    assert res["min_clearance_m"] > cell.collision.margin
    assert sources["bisection"] + sources["roadmap"] + sources["clearance"] > 0, "the DCC boxes were never used"
