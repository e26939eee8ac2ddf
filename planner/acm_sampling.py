"""Derive a robot's allowed-collision matrix by sampling its collision world (``planner.acm`` says how pairs are classified).

Kept apart from ``planner.acm``, the file format, because the collision world reads that
file: this module sits above both.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np

from planner.acm import CLEARANCE, Acm, PairStats, urdf_sha256
from planner.collision import CollisionWorld
from planner.robot import Robot


def generate(urdf: Path, samples: int = 2000, seed: int = 0, clearance: float = CLEARANCE) -> Acm:
    """Sample ``samples`` configurations of the robot in ``urdf`` and classify its link pairs."""
    if samples < 1:
        raise ValueError(f"samples must be >= 1, got {samples}")
    robot = Robot.from_urdf(urdf)
    world = CollisionWorld(robot, [], self_collision=True)
    names = world.self_pairs
    groups: dict[tuple[str, str], list[int]] = defaultdict(list)
    for i, (a, b) in enumerate(names):
        groups[tuple(sorted((a, b)))].append(i)  # type: ignore[arg-type]
    rng = np.random.default_rng(seed)
    Q = rng.uniform(robot.lower, robot.upper, size=(samples, robot.dof))
    D = np.array([world.self_pair_distances(q) for q in Q]).reshape(samples, len(names))
    pairs = []
    for links, idx in sorted(groups.items()):
        d = D[:, idx].min(axis=1)
        pairs.append(PairStats(links, float(np.mean(d <= 0.0)), float(np.mean(d <= clearance)), float(d.min())))
    return Acm(urdf_sha256(urdf), samples, seed, clearance, pairs)
