"""The batched roadmap build against OMPL's own PRM, its candidate edges against brute force,
and its mapped functions as a remote worker receives them (pickled)."""

from __future__ import annotations

import pickle
from typing import Any

import numpy as np
import pytest

from planner.cell import Cell
from planner.roadmap import ClearanceBatch, EdgeCertifier, build_roadmap, build_roadmap_ompl, candidate_blocks, candidate_count, candidate_edges


@pytest.mark.parametrize("milestones, seed, k", [(150, 3, 10), (90, 8, 4)])
def test_same_graph_as_ompl_prm(experiment_cell: Cell, experiment_world: Any, milestones: int, seed: int, k: int) -> None:
    """OMPL's og.PRM with DCC inline as the motion validator is the independent truth: the same
    milestones, the same edges, bit-identical boxes and clearances."""
    ours = build_roadmap(experiment_cell, milestones=milestones, seed=seed, k_neighbors=k, world=experiment_world)
    ompl = build_roadmap_ompl(experiment_cell, milestones=milestones, seed=seed, k_neighbors=k, world=experiment_world)
    assert ours.meta["motions_checked"] == ompl.meta["motions_checked"]
    assert ours.meta["motions_certified"] == ompl.meta["motions_certified"]
    assert sorted(q.tobytes() for q in ours.milestones) == sorted(q.tobytes() for q in ompl.milestones)
    by_q = {q.tobytes(): c for q, c in zip(ompl.milestones, ompl.clearance)}
    for q, c in zip(ours.milestones, ours.clearance):
        np.testing.assert_array_equal(c, by_q[q.tobytes()])
    g_ours, g_ompl = ours.edges_by_ends(), ompl.edges_by_ends()
    assert g_ours.keys() == g_ompl.keys()
    for key, (lo, hi) in g_ours.items():
        np.testing.assert_array_equal(lo, g_ompl[key][0])
        np.testing.assert_array_equal(hi, g_ompl[key][1])
    assert np.all(ours.edges[:, 0] < ours.edges[:, 1])
    assert np.all(np.diff(ours.edges[:, 0] * len(ours.milestones) + ours.edges[:, 1]) > 0), "edges sorted, unique"


def test_candidate_edges_equal_brute_force() -> None:
    rng = np.random.default_rng(2)
    Q = rng.uniform(-1.0, 1.0, size=(61, 6))
    for k, block in ((5, 7), (10, 512), (70, 16)):
        want = []
        for m in range(1, len(Q)):
            d = np.sqrt(((Q[:m] - Q[m]) ** 2).sum(axis=1))
            want += [(int(j), m) for j in np.argsort(d, kind="stable")[:k]]
        got = candidate_edges(Q, k, block=block)
        assert got.tolist() == [list(p) for p in want], f"k={k}, block={block}"
    assert candidate_edges(Q[:1], 3).shape == (0, 2)
    for n, k, block in ((61, 5, 7), (61, 70, 16), (1, 3, 512), (0, 3, 512)):
        blocks = list(candidate_blocks(Q[:n], k, block))
        assert sum(len(b) for b in blocks) == candidate_count(n, k) == len(candidate_edges(Q[:n], k, block))
        assert all(len(b) <= block * k for b in blocks)


def test_mapped_functions_pickle_without_their_process_state(experiment_cell: Cell, experiment_world: Any) -> None:
    """What a worker gets: the cell and the arrays, never this process's collision objects,
    also after they were used here; and the same answers from them."""
    from planner.dcc import Dcc

    dcc = Dcc(experiment_world)
    Q = np.random.default_rng(0).uniform(experiment_world.robot.lower, experiment_world.robot.upper, size=(40, 6))
    sampler = ClearanceBatch(experiment_cell, dcc)
    eta = sampler(Q)
    remote_eta = pickle.loads(pickle.dumps(sampler))(Q)
    np.testing.assert_array_equal(eta, remote_eta)
    ok = np.all(eta > 0, axis=1)
    pairs = candidate_edges(Q[ok], 3)
    cert = EdgeCertifier(experiment_cell, Q[ok], eta[ok], dcc)
    here = cert(pairs)
    blob = pickle.dumps(cert)
    assert len(blob) < 50_000
    there = pickle.loads(blob)(pairs)
    for a, b in zip(here[:4], there[:4]):
        np.testing.assert_array_equal(a, b)
    assert here[0].any(), "some candidates certified"


def test_bad_build_parameters(experiment_cell: Cell) -> None:
    with pytest.raises(ValueError, match="at least 2 milestones"):
        build_roadmap(experiment_cell, milestones=1)
    with pytest.raises(ValueError, match="k_neighbors"):
        build_roadmap(experiment_cell, milestones=10, k_neighbors=0)
