"""BoxIndex against the brute-force scan: random boxes of every size, faces, non-finite q."""

from __future__ import annotations

import numpy as np
import pytest

from planner.box_index import BoxIndex


def _brute(lo: np.ndarray, hi: np.ndarray, q: np.ndarray) -> list[int]:
    return np.nonzero(np.all((lo <= q) & (q <= hi), axis=1))[0].tolist()


@pytest.mark.parametrize("dof", [2, 6, 7])
def test_matches_brute_force_on_random_boxes(dof: int) -> None:
    rng = np.random.default_rng(dof)
    n = 5000
    centre = rng.uniform(-3, 3, (n, dof))
    half = rng.choice([0.001, 0.05, 0.5, 4.0], size=(n, 1)) * rng.uniform(0.2, 1.0, (n, dof))
    lo, hi = centre - half, centre + half
    idx = BoxIndex(lo, hi)
    Q = np.vstack([rng.uniform(-4, 4, (400, dof)), lo[:100], hi[100:200], centre[:100]])
    many = 0
    for q in Q:
        got = idx.containing(q).tolist()
        assert got == _brute(lo, hi, q)
        many = max(many, len(got))
    assert many > 16  # the output buffer grew at least once


def test_every_box_contains_its_own_corners_and_nothing_outside_the_span() -> None:
    rng = np.random.default_rng(1)
    lo = rng.uniform(-1, 0, (300, 6))
    hi = lo + rng.uniform(0, 1, (300, 6))
    idx = BoxIndex(lo, hi)
    for b in range(300):
        assert b in idx.containing(lo[b]).tolist()
        assert b in idx.containing(hi[b]).tolist()
    assert idx.containing(hi.max(axis=0) + 1.0).tolist() == []
    assert idx.containing(lo.min(axis=0) - 1.0).tolist() == []


def test_non_finite_and_malformed_queries() -> None:
    lo = np.full((3, 6), -np.pi)
    hi = np.full((3, 6), np.pi)
    idx = BoxIndex(lo, hi)
    assert idx.containing(np.zeros(6)).tolist() == [0, 1, 2]
    for bad in (np.nan, np.inf, -np.inf):
        q = np.zeros(6)
        q[3] = bad
        assert idx.containing(q).tolist() == []
    with pytest.raises(ValueError, match="6 joint values"):
        idx.containing(np.zeros(5))
    assert BoxIndex(np.zeros((0, 6)), np.zeros((0, 6))).containing(np.zeros(6)).tolist() == []
    with pytest.raises(ValueError, match="same"):
        BoxIndex(np.zeros((3, 6)), np.zeros((3, 5)))
