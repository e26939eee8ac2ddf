"""Independent ground truth the tests share: a joint segment sampled densely enough that no
robot point moves more than ``step_m`` between samples (the motion bound of ``Dcc.motion``
is an upper bound on every point's travel), and every checked pair against its own margin."""

from __future__ import annotations

import numpy as np

from planner.collision import CollisionWorld
from planner.dcc import Dcc


def dense_segment(dcc: Dcc, a: np.ndarray, b: np.ndarray, step_m: float = 0.001) -> np.ndarray:
    """(n, dof) configurations from a to b, both included, no robot point moving more than step_m between two."""
    n = int(np.ceil(dcc.motion(b - a).max() / step_m)) + 1
    return a + np.linspace(0.0, 1.0, n + 1)[:, None] * (b - a)


def margin_slack(world: CollisionWorld, Q: np.ndarray) -> np.ndarray:
    """(n,) per configuration, the smallest distance of any checked pair beyond that pair's
    own margin: robot shape × obstacle less ``world.margin`` (δ), self pair (the base's
    included) less ``world.self_margin`` (δ_s); every pair evaluated on its own (no per-body
    minima, no channels, no pruning). Positive: every pair keeps its margin."""
    out = []
    for q in np.atleast_2d(np.asarray(Q, dtype=float)):
        obstacles = world.pair_distances(q) - world.margin if world.obstacles else np.full(1, np.inf)
        own = world.self_pair_distances(q) - world.self_margin if world.self_collision and world.self_pairs else np.full(1, np.inf)
        out.append(min(float(np.min(obstacles)), float(np.min(own))))
    return np.array(out)
