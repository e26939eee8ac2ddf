"""The compiled batch of DCC checks against ``Dcc.check`` edge by edge (the independent
truth: the Python bisection OMPL's PRM calls): same verdicts, bit-identical boxes, same
distance queries; and the edge-by-edge fallback when the given η are not the DCC's."""

from __future__ import annotations

import numpy as np
import pytest

from planner.cell import load_cell
from planner.collision import CollisionWorld
from planner.dcc import Dcc
from planner.dcc_batch import batch_ready, check_edges
from planner.roadmap import ClearanceBatch, candidate_edges


def _milestones(cell_name: str, n: int, seed: int) -> tuple[CollisionWorld, Dcc, np.ndarray, np.ndarray]:
    cell = load_cell(cell_name)
    world = CollisionWorld.from_cell(cell)
    dcc = Dcc(world)
    Q = np.random.default_rng(seed).uniform(world.robot.lower, world.robot.upper, size=(n, world.robot.dof))
    eta = ClearanceBatch(cell, dcc)(Q)
    ok = np.all(eta > 0, axis=1)
    return world, dcc, Q[ok], eta[ok]


def _edge_by_edge(world: CollisionWorld, Q: np.ndarray, eta: np.ndarray, pairs: np.ndarray) -> tuple[list, int]:
    """``Dcc.check`` of each edge with only its endpoints' η known (no midpoint of another edge cached)."""
    dcc = Dcc(world)
    out = []
    for a, b in pairs:
        dcc._cache.clear()
        dcc.seed_eta(Q[a], eta[a])
        dcc.seed_eta(Q[b], eta[b])
        out.append(dcc.check(Q[a], Q[b]))
    return out, dcc.queries


@pytest.mark.parametrize("cell_name, n, seed", [("paper-experiment", 120, 1), ("ur5-shelf", 90, 2), ("a465-bin", 90, 3)])
def test_batch_equals_check_edge_by_edge(cell_name: str, n: int, seed: int) -> None:
    world, dcc, Q, eta = _milestones(cell_name, n, seed)
    assert batch_ready(dcc, Q, eta), "the compiled path applies to the bundled serial arms"
    pairs = candidate_edges(Q, 6)
    # long motions across the joint box too, most of them through obstacles or the arm itself
    far = np.stack([np.arange(len(Q) - 1), np.arange(len(Q) - 1)[::-1] + 1], axis=1)
    pairs = np.vstack([pairs, far[far[:, 0] != far[:, 1]]])
    free, count, lo, hi, queries = check_edges(dcc, Q, eta, pairs)
    truth, truth_queries = _edge_by_edge(world, Q, eta, pairs)
    assert free.tolist() == [r.free for r in truth]
    assert 0 < free.sum() < len(pairs), "both verdicts occur"
    assert count.tolist() == [len(r.boxes_lo) if r.free else 0 for r in truth]
    np.testing.assert_array_equal(lo, np.concatenate([r.boxes_lo for r in truth if r.free]))
    np.testing.assert_array_equal(hi, np.concatenate([r.boxes_hi for r in truth if r.free]))
    assert queries == truth_queries


def test_eta_not_the_dccs_goes_edge_by_edge(experiment_cell, experiment_world) -> None:  # noqa: ANN001
    """η measured with another margin than the DCC's: the compiled formula would not give
    them, so the checks run through ``Dcc.check`` with the given η, as before."""
    world, dcc, Q, eta = _milestones("paper-experiment", 60, 4)
    other = eta - 0.004
    assert not batch_ready(dcc, Q, other)
    pairs = candidate_edges(Q, 4)
    free, count, lo, hi, _ = check_edges(dcc, Q, other, pairs)
    truth, _ = _edge_by_edge(world, Q, other, pairs)
    assert free.tolist() == [r.free for r in truth]
    np.testing.assert_array_equal(lo, np.concatenate([r.boxes_lo for r in truth if r.free]))
    fast = check_edges(Dcc(world), Q, eta, pairs)
    assert fast[0].sum() >= free.sum(), "a smaller clearance certifies no more"


def test_bad_pairs_are_refused(experiment_world) -> None:  # noqa: ANN001
    dcc = Dcc(experiment_world)
    Q = np.zeros((3, 6))
    with pytest.raises(ValueError, match="outside the 3 configurations"):
        check_edges(dcc, Q, np.ones((3, dcc.Rx.shape[1])), np.array([[0, 3]]))
    free, count, lo, hi, nq = check_edges(dcc, Q, np.ones((3, dcc.Rx.shape[1])), np.zeros((0, 2), dtype=np.int64))
    assert free.shape == (0,) and lo.shape == (0, 6) and nq == 0
