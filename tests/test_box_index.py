"""BoxIndex against the brute-force scan: random boxes of every size, roadmap-like chains of
slivers, points on faces and one ulp outside, queries of every array flavour, non-finite q."""

from __future__ import annotations

import threading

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
    assert many > 64  # the answer outgrew the index's scratch buffer at least once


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


def _chains(rng: np.random.Generator, n_chains: int, per: int, dof: int) -> tuple[np.ndarray, np.ndarray]:
    """Boxes like a roadmap's: along random segments, overlapping slivers of varied widths."""
    a = rng.uniform(-3, 3, (n_chains, 1, dof))
    b = a + rng.normal(0, 1.0, (n_chains, 1, dof))
    t = np.linspace(0, 1, per)[None, :, None]
    centre = (a + t * (b - a)).reshape(-1, dof)
    half = rng.choice([1e-4, 0.01, 0.1], size=(len(centre), 1)) * rng.uniform(0.1, 1.0, centre.shape)
    return centre - half, centre + half


def test_faces_corners_and_one_ulp_outside_match_brute_force() -> None:
    rng = np.random.default_rng(11)
    lo, hi = _chains(rng, 200, 40, 6)
    idx = BoxIndex(lo, hi)
    picks = rng.integers(0, len(lo), 300)
    corner = rng.random((300, 6)) < 0.5
    on = np.where(corner, lo[picks], hi[picks])  # a corner: every joint on a face
    face = rng.uniform(lo[picks], hi[picks])
    j = rng.integers(0, 6, 300)
    face[np.arange(300), j] = np.where(corner[:, 0], lo[picks, j], hi[picks, j])  # one joint on a face
    outside = on.copy()
    outside[np.arange(300), j] = np.where(corner[np.arange(300), j], np.nextafter(lo[picks, j], -np.inf), np.nextafter(hi[picks, j], np.inf))
    far = rng.uniform(-10, 10, (300, 6))
    for kind, Q in (("corner", on), ("face", face), ("outside", outside), ("far", far)):
        for q, b in zip(Q, picks):
            got = idx.containing(q).tolist()
            assert got == _brute(lo, hi, q), kind
            if kind != "far":
                assert (b in got) == (kind != "outside"), kind


def test_query_flavours_and_independent_answers() -> None:
    rng = np.random.default_rng(5)
    lo, hi = _chains(rng, 50, 30, 6)
    idx = BoxIndex(lo, hi)
    q = 0.5 * (lo[7] + hi[7])
    want = _brute(lo, hi, q)
    wide = np.zeros((6, 2))
    wide[:, 0] = q
    frozen = q.copy()
    frozen.flags.writeable = False
    for flavour in (q.tolist(), wide[:, 0], q.astype(">f8"), tuple(q), frozen):
        assert idx.containing(flavour).tolist() == want  # list, strided view, big-endian, tuple, read-only
    whole = np.rint(q).astype(int)
    assert idx.containing(whole).tolist() == _brute(lo, hi, whole.astype(float))
    first = idx.containing(q)
    first_copy = first.copy()
    idx.containing(0.5 * (lo[900] + hi[900]))
    np.testing.assert_array_equal(first, first_copy)  # a later query does not overwrite an answer
    assert idx.containing(np.full(6, 50.0)).tolist() == []
    assert BoxIndex(np.zeros((1, 6)), np.ones((1, 6))).containing(np.full(6, 0.5)).tolist() == [0]


def test_nan_bounds_are_refused() -> None:
    lo = np.zeros((4, 6))
    hi = np.ones((4, 6))
    lo[2, 3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        BoxIndex(lo, hi)
    lo[2, 3] = np.inf  # an inverted box contains nothing, and hides nothing
    lo[1] = -np.inf
    hi[1] = np.inf
    idx = BoxIndex(lo, hi)
    assert idx.containing(np.full(6, 0.5)).tolist() == [0, 1, 3]
    assert idx.containing(np.full(6, -1e300)).tolist() == [1]


def test_threads_sharing_one_index_get_their_own_answers() -> None:
    """Sessions share a roadmap's index across the service's threads (the lookup releases the GIL)."""
    rng = np.random.default_rng(8)
    lo, hi = _chains(rng, 100, 40, 6)
    idx = BoxIndex(lo, hi)
    Q = np.vstack([0.5 * (lo[::7] + hi[::7]), rng.uniform(-4, 4, (200, 6))])
    want = [_brute(lo, hi, q) for q in Q]
    wrong: list[int] = []

    def worker(offset: int) -> None:
        for _ in range(30):
            for i in range(offset, len(Q), 3):
                if idx.containing(Q[i]).tolist() != want[i]:
                    wrong.append(i)

    threads = [threading.Thread(target=worker, args=(k,)) for k in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert wrong == []
