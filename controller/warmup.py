"""Compile the servo step's kernels once, ahead of the first request.

numba compiles a kernel at its first call and caches it on disk (``cache=True``); a fresh
install or container would otherwise pay several seconds at its first servo step (the
distance kernels, the batch minima, the compiled image model). ``python -m
controller.warmup`` runs one step of each bundled paper cell and the batch collision
queries, which fills that cache; the Dockerfile does it at build time.
"""

from __future__ import annotations

import time

import numpy as np

from controller.mpc_servo import MpcServo
from controller.task import ServoTask
from planner.cell import load_cell
from planner.collision import CollisionWorld

CELLS = ("paper-experiment", "paper-simulation")


def warm_up(cells: tuple[str, ...] = CELLS) -> float:
    """One servo step from each cell's start, and batch distance queries; seconds taken."""
    t0 = time.perf_counter()
    for name in cells:
        cell = load_cell(name)
        world = CollisionWorld.from_cell(cell)
        task = ServoTask.from_cell(cell, world)
        q = np.asarray(cell.q0, dtype=float)
        MpcServo(task).step(q, task.model.features(q), 0.0)
        world.distance(q[None])
        world.collides(q[None])
    return time.perf_counter() - t0


if __name__ == "__main__":
    print(f"servo step kernels compiled in {warm_up():.1f} s")
