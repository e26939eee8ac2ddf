"""The exact distance kernels against independent truths, over the whole range 0-1 m.

Independent truths, none sharing code with ``planner.distance``:

- an *upper* bound that is certain: the distance between two actual points, one on each
  solid (dense surface samples, and the segment point scipy finds). A lower bound on the
  distance may never exceed it: ``kernel <= achieved + ε`` is the property DCC rests on.
- a *lower* bound that is certain: the point-to-core distance on a dense grid of the
  segment parameter, minus the Lipschitz allowance L·Δt/2. The kernel may not fall below
  it by more than ε either (it would be needlessly conservative, or wrong in sign).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import minimize_scalar
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from planner.distance import CYLINDER_TOLERANCE, ERROR_BOUND, segment_box, segment_cylinder, segment_segment

EPS = ERROR_BOUND
GRID = np.linspace(0.0, 1.0, 20001)


def sd_box(x: np.ndarray, h: np.ndarray) -> np.ndarray:
    q = np.abs(x) - h
    return np.linalg.norm(np.maximum(q, 0.0), axis=-1) + np.minimum(q.max(axis=-1), 0.0)


def sd_cylinder(x: np.ndarray, r: float, hz: float) -> np.ndarray:
    qa = np.hypot(x[..., 0], x[..., 1]) - r
    qb = np.abs(x[..., 2]) - hz
    return np.hypot(np.maximum(qa, 0.0), np.maximum(qb, 0.0)) + np.minimum(np.maximum(qa, qb), 0.0)


def dist_point_segment(x: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    u = b - a
    t = np.clip(((x - a) @ u) / max(u @ u, 1e-300), 0.0, 1.0)
    return np.linalg.norm(x - (a + t[..., None] * u), axis=-1)


def bracket(f, p0: np.ndarray, p1: np.ndarray) -> tuple[float, float]:
    """(certain lower bound, achieved value) of min over t of f(p0 + t (p1 - p0))."""
    L = float(np.linalg.norm(p1 - p0))
    vals = f(p0 + GRID[:, None] * (p1 - p0))
    k = int(np.argmin(vals))
    lo_t, hi_t = GRID[max(k - 1, 0)], GRID[min(k + 1, len(GRID) - 1)]
    res = minimize_scalar(lambda t: float(f((p0 + t * (p1 - p0))[None])[0]), bounds=(lo_t, hi_t), method="bounded", options={"xatol": 1e-13})
    achieved = min(float(vals[k]), float(res.fun))
    return float(vals.min()) - L * (GRID[1] - GRID[0]) / 2.0, achieved


def random_segments(rng: np.random.Generator, n: int, spread: float = 0.7) -> tuple[np.ndarray, np.ndarray]:
    p0 = rng.uniform(-spread, spread, (n, 3))
    d = rng.normal(size=(n, 3))
    d *= (rng.uniform(0.0, 0.4, n) / np.linalg.norm(d, axis=1))[:, None]
    return p0, p0 + d


def test_segment_box_random_poses_whole_range(rng: np.random.Generator) -> None:
    n = 600
    p0, p1 = random_segments(rng, n, spread=0.9)
    h = rng.uniform(0.002, 0.3, (n, 3))
    got = segment_box(p0, p1, h)
    truths = np.array([bracket(lambda x, h=h[i]: sd_box(x, h), p0[i], p1[i]) for i in range(n)])
    assert np.all(got <= truths[:, 1] + EPS), np.max(got - truths[:, 1])
    assert np.all(got >= truths[:, 0] - EPS)
    assert got.max() > 1.0 and got.min() < 0.0  # the range 0-1 m is covered, penetration too


def test_segment_box_near_parallel_thin_box_and_grazing(rng: np.random.Generator) -> None:
    """A segment almost parallel to a thin box's face, 0-20 cm away, tilted by up to 1e-3 rad;
    and exact grazing (touching) contacts, which must give <= 0 + ε."""
    n = 400
    h = np.column_stack([rng.uniform(0.05, 0.3, n), rng.uniform(0.05, 0.3, n), np.full(n, 0.001)])
    gap = rng.uniform(0.0, 0.2, n)
    tilt = rng.uniform(-1e-3, 1e-3, n)
    x0 = rng.uniform(-0.4, 0.4, n)
    length = rng.uniform(0.05, 0.5, n)
    yaw = rng.uniform(0, 2 * np.pi, n)
    direction = np.column_stack([np.cos(yaw) * np.cos(tilt), np.sin(yaw) * np.cos(tilt), np.sin(tilt)])
    p0 = np.column_stack([x0, rng.uniform(-0.1, 0.1, n), h[:, 2] + gap])
    p1 = p0 + direction * length[:, None]
    got = segment_box(p0, p1, h)
    truths = np.array([bracket(lambda x, h=h[i]: sd_box(x, h), p0[i], p1[i]) for i in range(n)])
    assert np.all(got <= truths[:, 1] + EPS) and np.all(got >= truths[:, 0] - EPS)
    # grazing: a segment lying on the top face, and one touching an edge from outside
    h1 = np.array([[0.1, 0.2, 0.05]] * 2)
    a = np.array([[-0.3, 0.0, 0.05], [0.1 + 0.03 / np.sqrt(2), 0.0, 0.05 + 0.03 / np.sqrt(2)]])
    b = np.array([[0.3, 0.1, 0.05], [0.1 + 0.03 / np.sqrt(2), 0.3, 0.05 + 0.03 / np.sqrt(2)]])
    got = segment_box(a, b, h1)
    assert got[0] == pytest.approx(0.0, abs=EPS) and got[0] <= EPS
    assert got[1] == pytest.approx(0.03, abs=1e-12)


def test_segment_box_penetration_is_depth(rng: np.random.Generator) -> None:
    """A segment through the box: minus the depth of its deepest point (exactly)."""
    h = np.array([[0.1, 0.2, 0.3]])
    got = segment_box(np.array([[-1.0, 0.05, 0.0]]), np.array([[1.0, 0.05, 0.0]]), h)
    assert got[0] == pytest.approx(-0.1, abs=1e-12)  # at x = 0: depth min(0.1, 0.15, 0.3)
    p0, p1 = random_segments(rng, 300, spread=0.1)
    hh = rng.uniform(0.05, 0.2, (300, 3))
    got = segment_box(p0, p1, hh)
    inside = got < 0
    assert inside.sum() > 100
    for i in np.nonzero(inside)[0]:
        lo, achieved = bracket(lambda x, h=hh[i]: sd_box(x, h), p0[i], p1[i])
        assert lo - EPS <= got[i] <= achieved + EPS


def test_segment_box_against_surface_sampling(rng: np.random.Generator) -> None:
    """Brute force: dense points on the capsule's and the box's surfaces; the kernel may
    never exceed the closest sampled pair, and stays within the sampling resolution of it."""
    for trial in range(12):
        size = rng.uniform(0.02, 0.3, 3)
        h = size / 2.0
        R = Rotation.random(random_state=trial).as_matrix()
        c = rng.uniform(-0.5, 0.5, 3)
        r, length = rng.uniform(0.01, 0.06), rng.uniform(0.05, 0.3)
        a, b = c - R[:, 2] * length / 2, c + R[:, 2] * length / 2
        d = float(segment_box(a[None], b[None], h[None])[0]) - r
        box_pts = _box_surface(rng, h, 60000)
        cap_pts = _capsule_surface(rng, a, b, r, 60000)
        sampled = float(cKDTree(box_pts).query(cap_pts)[0].min())
        if d <= 0:
            continue
        assert d <= sampled + EPS
        assert sampled - d < 6e-3  # the samples' spacing


def _box_surface(rng: np.random.Generator, h: np.ndarray, n: int) -> np.ndarray:
    P = rng.uniform(-h, h, (n, 3))
    axis = rng.integers(0, 3, n)
    P[np.arange(n), axis] = h[axis] * rng.choice([-1.0, 1.0], n)
    return P


def _capsule_surface(rng: np.random.Generator, a: np.ndarray, b: np.ndarray, r: float, n: int) -> np.ndarray:
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    t = rng.uniform(0.0, 1.0, n)
    return a + t[:, None] * (b - a) + r * d  # points within r of the axis, on the sphere around each axis point


def test_segment_cylinder_is_a_certified_lower_bound(rng: np.random.Generator) -> None:
    n = 400
    p0, p1 = random_segments(rng, n)
    r, hz = rng.uniform(0.01, 0.3, n), rng.uniform(0.01, 0.3, n)
    # a third of them near-parallel to the axis, grazing the side
    k = n // 3
    p0[:k] = np.column_stack([r[:k] + rng.uniform(0, 0.05, k), np.zeros(k), rng.uniform(-0.5, 0.5, k)])
    p1[:k] = p0[:k] + np.column_stack([rng.uniform(-1e-3, 1e-3, k), rng.uniform(-1e-3, 1e-3, k), rng.uniform(0.1, 0.5, k)])
    got = segment_cylinder(p0, p1, r, hz)
    for i in range(n):
        lo, achieved = bracket(lambda x, i=i: sd_cylinder(x, r[i], hz[i]), p0[i], p1[i])
        assert got[i] <= achieved + 1e-12  # certified: never above an achieved value
        assert got[i] >= lo - CYLINDER_TOLERANCE - 1e-9


def test_segment_segment_random_and_near_parallel(rng: np.random.Generator) -> None:
    n = 600
    a0, a1 = random_segments(rng, n)
    b0, b1 = random_segments(rng, n)
    k = n // 2  # near-parallel: b is a shifted, scaled copy of a, tilted by up to 1e-9..1e-3 rad
    shift = rng.normal(size=(k, 3)) * rng.uniform(0.0, 0.5, (k, 1))
    b0[:k] = a0[:k] + shift
    b1[:k] = b0[:k] + (a1[:k] - a0[:k]) * rng.uniform(0.3, 2.0, (k, 1)) + rng.normal(size=(k, 3)) * 10 ** rng.uniform(-9, -3, (k, 1))
    got = segment_segment(a0, a1, b0, b1)
    for i in range(n):
        lo, achieved = bracket(lambda x, i=i: dist_point_segment(x, b0[i], b1[i]), a0[i], a1[i])
        assert lo - EPS <= got[i] <= achieved + EPS
    # exactly parallel, overlapping and not; degenerate (point) segments
    z = np.zeros(3)
    e = np.array([1.0, 0.0, 0.0])
    cases = [
        ((z, e, np.array([0.5, 0.3, 0.0]), np.array([1.5, 0.3, 0.0])), 0.3),
        ((z, e, np.array([2.0, 0.4, 0.0]), np.array([3.0, 0.4, 0.0])), np.hypot(1.0, 0.4)),
        ((z, z, np.array([0.0, 0.0, 0.2]), np.array([0.0, 0.0, 0.2])), 0.2),
        ((z, e, np.array([0.5, -1.0, 0.1]), np.array([0.5, 1.0, 0.1])), 0.1),
    ]
    for (p, q, s, t), want in cases:
        assert segment_segment(p[None], q[None], s[None], t[None])[0] == pytest.approx(want, abs=1e-12)
