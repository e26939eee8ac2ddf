"""Independent ground truth the tests share: a joint segment sampled densely enough that no
robot point moves more than ``step_m`` between samples (the motion bound of ``Dcc.motion``
is an upper bound on every point's travel)."""

from __future__ import annotations

import numpy as np

from planner.dcc import Dcc


def dense_segment(dcc: Dcc, a: np.ndarray, b: np.ndarray, step_m: float = 0.001) -> np.ndarray:
    """(n, dof) configurations from a to b, both included, no robot point moving more than step_m between two."""
    n = int(np.ceil(dcc.motion(b - a).max() / step_m)) + 1
    return a + np.linspace(0.0, 1.0, n + 1)[:, None] * (b - a)
