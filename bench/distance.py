"""Bench section ``distance``: the robot-obstacle distance query by the exact kernels
(planner/distance.py) against python-fcl on every pair, and FCL's over-estimate."""

from __future__ import annotations

import time

import numpy as np

from bench.section import BenchContext, Figure, NoGc, pct, ratio, section


@section("distance", "Robot-obstacle distance: exact kernels vs FCL")
def bench_distance(ctx: BenchContext, quick: bool) -> list[Figure]:
    """One distance query (every body's minimum, what DCC asks for) by the exact kernels,
    pruned and exhaustive, against FCL's capsule-box distance on every pair, at the same
    uniform random configurations; and how far FCL's answer is above the exact one."""
    import fcl

    world = ctx.world()
    robot = world.robot
    n = 500 if quick else 3000
    rng = np.random.default_rng(20261216)
    Q = rng.uniform(robot.lower, robot.upper, size=(n, robot.dof))
    req = fcl.DistanceRequest(enable_signed_distance=True)
    obs = [fcl.CollisionObject(o.fcl_geometry(), fcl.Transform(o.origin[:3, :3], o.origin[:3, 3])) for o in world.obstacles]
    caps = [fcl.CollisionObject(bs.shape.fcl_geometry(), fcl.Transform()) for bs in world.shapes]
    n_pairs = len(caps) * len(obs)
    world.body_distances(Q[0])  # compile / load the kernels outside the timing
    clock = time.perf_counter_ns
    t_exact, t_full, t_fcl = np.zeros(n), np.zeros(n), np.zeros(n)
    over = np.full(n, -np.inf)
    over_far = np.full(n, -np.inf)
    ctx.status(f"distance: {n} configurations, {n_pairs} pairs each")
    with NoGc():
        for i, q in enumerate(Q):
            t0 = clock()
            world.body_distances(q)
            t_exact[i] = clock() - t0
            t0 = clock()
            world.body_distances(q, exhaustive=True)
            t_full[i] = clock() - t0
            t0 = clock()
            poses = world.shape_poses(q)
            D = np.empty((len(caps), len(obs)))
            for s, cap in enumerate(caps):
                cap.setTransform(fcl.Transform(poses[s][:3, :3], poses[s][:3, 3]))
                for o, ob in enumerate(obs):
                    D[s, o] = fcl.distance(cap, ob, req, fcl.DistanceResult())
            t_fcl[i] = clock() - t0
            exact = world.pair_distances(q)
            apart = exact > 0
            if apart.any():
                over[i] = float((D - exact)[apart].max())
                far = exact > 0.1
                if far.any():
                    over_far[i] = float((D - exact)[far].max())
    t_exact *= 1e-3
    t_full *= 1e-3
    t_fcl *= 1e-3
    where = f"{n} uniform configurations of {ctx.cell_name}, {len(caps)} robot capsules x {len(obs)} obstacles"
    return [
        Figure("exact query p50 (pruned)", np.median(t_exact), "µs", detail=f"{where}; per-body minima, numba kernels"),
        Figure("exact query p99 (pruned)", pct(t_exact, 99), "µs"),
        Figure("exact query p50 (every pair)", np.median(t_full), "µs", detail=f"{n_pairs} pairs: {np.median(t_full) / max(n_pairs, 1) * 1e3:.0f} ns per pair"),
        Figure("FCL query p50 (every pair)", np.median(t_fcl), "µs", detail=f"python-fcl {n_pairs} capsule-box distances + posing: {np.median(t_fcl) / max(n_pairs, 1):.1f} µs per pair"),
        Figure("speed-up FCL / exact (pruned)", ratio(np.median(t_fcl), np.median(t_exact)), "×", detail="medians, same configurations"),
        Figure("FCL over the exact distance, max", float(np.max(over)) * 1e3, "mm", detail="over every separated pair; the exact kernels are within 1e-6 m of the truth (tests/test_distance.py)"),
        Figure("FCL over the exact distance beyond 10 cm, max", float(np.max(over_far)) * 1e3, "mm", detail="what made FCL unfit: DCC adds d(qa) + d(qb)"),
    ]
