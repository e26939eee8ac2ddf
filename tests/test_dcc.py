"""DCC: the motion bounds are true bounds, and DCC never calls a colliding motion free."""

from __future__ import annotations

import numpy as np
import pytest

from ground_truth import dense_segment, margin_slack

from planner.bounds import motion_bounds, paper_radii
from planner.collision import CollisionWorld
from planner.dcc import Dcc


def test_motion_bounds_hold_and_are_tight(experiment_world: CollisionWorld, rng: np.random.Generator) -> None:
    robot = experiment_world.robot
    R = motion_bounds(robot, experiment_world.shapes)
    seen = np.zeros_like(R)
    surface = [(bs.body, bs.shape.sample_surface(rng, 100)) for bs in experiment_world.shapes]
    n_configs = 500
    for q in rng.uniform(robot.lower, robot.upper, size=(n_configs, robot.dof)):
        Tb = robot.body_transforms(q)
        for body, P in surface:
            X = P @ Tb[body, :3, :3].T + Tb[body, :3, 3]
            for j in range(body + 1):
                axis = Tb[j, :3, :3] @ robot.axes[j]
                rel = X - Tb[j, :3, 3]
                dist = np.linalg.norm(rel - np.outer(rel @ axis, axis), axis=1).max()
                seen[j, body] = max(seen[j, body], dist)
    points = n_configs * sum(len(P) for _, P in surface)
    assert np.all(seen <= R + 1e-12), f"a sampled point exceeded its bound ({points} points tried)"
    tight = seen[R > 0] / R[R > 0]
    print(f"r_j bounds: {points} surface points tried, none beyond; tightness min {tight.min():.3f} median {np.median(tight):.3f}")
    assert np.median(tight) > 0.9
    np.testing.assert_allclose(paper_radii(R), R.max(axis=1))


def _random_free(world: CollisionWorld, rng: np.random.Generator, n: int, lo: float, hi: float) -> np.ndarray:
    robot = world.robot
    out = []
    while len(out) < n:
        q = rng.uniform(robot.lower, robot.upper)
        d = world.distance(q)
        if lo < d < hi:
            out.append(q)
    return np.array(out)


def _dense_collision(world: CollisionWorld, dcc: Dcc, a: np.ndarray, b: np.ndarray, step_m: float = 0.001) -> bool:
    """Ground truth: the world at a resolution where no robot point moves more than step_m."""
    return bool(world.collides(dense_segment(dcc, a, b, step_m)).any())


def test_dcc_soundness(experiment_world: CollisionWorld, rng: np.random.Generator) -> None:
    """Thousands of segments, short and long, near and far: no false 'free', every box free."""
    world = experiment_world
    dcc = Dcc(world)
    robot = world.robot
    near = _random_free(world, rng, 200, world.margin, 0.04)
    far = _random_free(world, rng, 200, 0.05, np.inf)  # with self-collision every configuration has a pair within 8 cm
    starts = np.vstack([near, far])
    segments = []
    for a in starts:
        for scale in (0.02, 0.1, 0.4):
            b = np.clip(a + rng.normal(0.0, scale, robot.dof), robot.lower, robot.upper)
            segments.append((a, b))
    for _ in range(500):
        segments.append((starts[rng.integers(len(starts))], starts[rng.integers(len(starts))]))
    tried = free = boxes = box_samples = 0
    for a, b in segments:
        res = dcc.check(a, b)
        tried += 1
        if not res.free:
            continue
        free += 1
        assert not _dense_collision(world, dcc, a, b), "DCC called a colliding segment free"
        samples = []
        for lo, hi in zip(res.boxes_lo, res.boxes_hi):
            boxes += 1
            samples += [rng.uniform(lo, hi, size=(3, robot.dof)), np.where(rng.random((2, robot.dof)) < 0.5, lo, hi)]
        if samples:
            Q = np.vstack(samples)
            box_samples += len(Q)
            assert np.all(world.distance(Q) > world.margin - 1e-4), "a configuration inside a certified box is not free"
    print(f"DCC soundness: {tried} segments, {free} certified free, {boxes} boxes, {box_samples} box samples: 0 exceptions")
    assert tried >= 1500 and free > 300 and tried - free > 100


def test_dcc_detects_a_known_collision(experiment_world: CollisionWorld, experiment_cell) -> None:
    dcc = Dcc(experiment_world)
    through_table = np.radians([90, 45, 90, 0, 0, 0])
    res = dcc.check(experiment_cell.q0, through_table)
    assert not res.free and res.reason in ("endpoint", "collision", "resolution")
    qa = experiment_cell.q0
    qb = np.radians([90, 60, 60, 0, 0, 0])  # inside the table
    mid = qa + 0.5 * (qb - qa)
    res = dcc.check(qa, mid if experiment_world.collides(mid) else qb)
    assert not res.free


def test_prefix_mode_shrinks_to_the_certified_part(experiment_world: CollisionWorld, experiment_cell) -> None:
    dcc = Dcc(experiment_world)
    qa = experiment_cell.q0
    qb = np.radians([90, 45, 90, 0, 0, 0])
    res = dcc.check(qa, qb, prefix=True)
    assert not res.free and 0.0 < res.certified_to < 1.0
    cut = qa + res.certified_to * (qb - qa)
    again = dcc.check(qa, cut)
    assert again.free
    assert not _dense_collision(experiment_world, dcc, qa, cut)


def test_box_at_clearance(experiment_world: CollisionWorld, experiment_cell, rng: np.random.Generator) -> None:
    dcc = Dcc(experiment_world)
    lo, hi = dcc.box_at(experiment_cell.q0)
    assert np.all(lo <= experiment_cell.q0) and np.all(experiment_cell.q0 <= hi) and np.all(hi > lo)
    for q in rng.uniform(lo, hi, size=(200, 6)):
        assert experiment_world.distance(q) > experiment_world.margin - 1e-4
    assert dcc.box_at(np.radians([90, 60, 60, 0, 0, 0])) is None


def test_inflated_boxes_contain_the_segment_and_are_larger(experiment_world: CollisionWorld, rng: np.random.Generator) -> None:
    plain, grown = Dcc(experiment_world, inflate=False), Dcc(experiment_world, inflate=True)
    a = _random_free(experiment_world, rng, 1, 0.05, np.inf)[0]
    b = np.clip(a + 0.2, experiment_world.robot.lower, experiment_world.robot.upper)
    p, g = plain.check(a, b), grown.check(a, b)
    assert p.free and g.free
    assert np.all(g.boxes_lo <= p.boxes_lo + 1e-15) and np.all(g.boxes_hi >= p.boxes_hi - 1e-15)
    assert np.prod(g.boxes_hi - g.boxes_lo, axis=1).sum() > np.prod(p.boxes_hi - p.boxes_lo, axis=1).sum()
    assert np.all(g.boxes_lo >= experiment_world.robot.lower) and np.all(g.boxes_hi <= experiment_world.robot.upper)


@pytest.mark.parametrize("margin", [0.0, 0.02])
def test_margin_is_respected(experiment_cell, rng: np.random.Generator, margin: float) -> None:
    world = CollisionWorld.from_cell(experiment_cell)
    dcc = Dcc(world, margin=margin)
    starts = _random_free(world, rng, 30, margin, 0.06)
    for a in starts:
        b = np.clip(a + rng.normal(0, 0.1, 6), world.robot.lower, world.robot.upper)
        res = dcc.check(a, b)
        if res.free:
            for t in np.linspace(0, 1, 25):
                assert world.distance(a + t * (b - a)) > margin - 1e-4


def test_dcc_soundness_for_self_collision(simulation_cell, rng: np.random.Generator) -> None:
    """No obstacles, self-collision only: segments between configurations 1-4 cm from
    self-contact and random steps from them. Along every certified segment (densely, no
    point moving more than 1 mm) and in its boxes, every checked self pair stays beyond its
    own margin (paper-simulation's ``self_margin``, 5 mm; ``ground_truth.margin_slack``).
    Both bodies of a pair move; the bound that certifies it is the later body's (a pair
    channel without its motion bound fails here: wrist-only and one-joint motions then look
    free)."""
    world = CollisionWorld.from_cell(simulation_cell)
    assert not world.obstacles and world.self_pairs and world.self_margin < world.margin
    dcc = Dcc(world)
    robot = world.robot
    starts = []
    while len(starts) < 120:
        q = rng.uniform(robot.lower, robot.upper)
        if 0.0 < margin_slack(world, q)[0] < 0.03:
            starts.append(q)
    free = tried = 0
    for a in starts:
        wrist_only = a.copy()  # moves the tool against the forearm, which stays still
        wrist_only[3:] += rng.normal(0.0, 1.0, 3)
        one_joint = a.copy()  # one joint between the two bodies of a pair, the others still
        one_joint[rng.integers(1, robot.dof)] += rng.normal(0.0, 1.5)
        for b in [a + rng.normal(0.0, scale, robot.dof) for scale in (0.1, 0.5, 1.5)] + [wrist_only, one_joint]:
            b = np.clip(b, robot.lower, robot.upper)
            res = dcc.check(a, b)
            tried += 1
            if not res.free:
                continue
            free += 1
            assert margin_slack(world, dense_segment(dcc, a, b)).min() > -1e-9, "DCC certified a segment into a self pair's margin"
            for lo, hi in zip(res.boxes_lo, res.boxes_hi):
                corners = np.where(rng.random((4, robot.dof)) < 0.5, lo, hi)
                assert margin_slack(world, corners).min() > -1e-9, "a certified box reaches into a self pair's margin"
    print(f"DCC self-collision: {tried} segments, {free} certified")
    assert free > 60 and tried - free > 30


@pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")  # the bound overflows: that is the case
def test_a_non_finite_motion_bound_is_refused_not_halved_forever(experiment_world: CollisionWorld, experiment_cell) -> None:
    """A displacement whose motion bound overflows (here 1e308 rad per joint; before the
    URDF bounds, link offsets of 1e300 m did it for any step) is never certified: halving
    an infinite bound never met the exit tests, and the first step spun for ever."""
    from planner.dcc import Dcc

    q0 = experiment_cell.q0
    res = Dcc(experiment_world).check(q0, q0 + 1e308, prefix=True)  # prefix: the far end is not checked first
    assert not res.free and res.reason == "non-finite"
    assert Dcc(experiment_world).check(q0, q0 + 1e-3).free
