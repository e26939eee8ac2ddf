"""Bench section ``regions``: region lookup among the roadmap's boxes, against a brute-force
scan; and the corridor a session plans at creation through a roadmap."""

from __future__ import annotations

import time

import numpy as np

from bench.section import BenchContext, Figure, NoGc, pct, ratio, section

# -------------------------------------------------------------- section: regions


@section("regions", "Region lookup among the roadmap's boxes", shares=("roadmaps",))
def bench_regions(ctx: BenchContext, quick: bool) -> list[Figure]:
    """BoxIndex.containing (compiled, planner/box_index.py) and Regions.containing (what the
    controller calls) among the boxes of the largest roadmap of this run (or one built here),
    against a numpy scan of every box on the same queries, plus untimed queries on box faces
    and corners; the index is compiled before timing (numba caches it on disk)."""
    from planner.box_index import BoxIndex

    roadmaps = ctx.cache.get("roadmaps") or {}
    if roadmaps:
        n_ms = max(roadmaps)
        rm = roadmaps[n_ms]
        origin = f"boxes of the {n_ms}-milestone roadmap built by the roadmap section"
    else:
        from planner.roadmap import build_roadmap

        n_ms = 1000 if quick else 5000
        last = [("", -1)]

        def progress(phase: str, k: int, total: int) -> None:
            if (phase, k) != last[0]:
                last[0] = (phase, k)
                ctx.status(f"building a PRM for its boxes, {k}/{total} {phase}")

        rm = build_roadmap(ctx.cell(), milestones=n_ms, seed=0, progress=progress, world=ctx.world())
        ctx.cache.setdefault("roadmaps", {})[n_ms] = rm
        origin = f"boxes of a {n_ms}-milestone roadmap built for this section"
    lo = np.ascontiguousarray(rm.boxes_lo)
    hi = np.ascontiguousarray(rm.boxes_hi)
    B, dof = lo.shape
    ctx.status(f"indexing {B} boxes")
    BoxIndex(lo[:64], hi[:64]).containing(np.zeros(dof))  # compile (or load from numba's cache) before timing
    t0 = time.perf_counter()
    idx = BoxIndex(lo, hi)
    build_ms = (time.perf_counter() - t0) * 1e3

    rng = np.random.default_rng(7)
    n_q = 5000
    half = n_q // 2
    ms = rm.milestones[rng.integers(len(rm.milestones), size=half)]
    near = ms + rng.normal(0.0, 0.05, size=ms.shape)
    span_lo, span_hi = lo.min(axis=0), hi.max(axis=0)
    uniform = rng.uniform(span_lo, span_hi, size=(n_q - half, dof))
    Q = np.vstack([near, uniform])[rng.permutation(n_q)]
    Q = [np.ascontiguousarray(q) for q in Q]

    ctx.status(f"{n_q} lookups among {B} boxes")
    idx.containing(Q[0])  # warm up
    clock = time.perf_counter_ns
    t_idx = np.zeros(n_q)
    found = []
    with NoGc():
        for i, q in enumerate(Q):
            t0 = clock()
            r = idx.containing(q)
            t_idx[i] = clock() - t0
            found.append(r)
    t_idx *= 1e-3  # ns -> µs
    hits = np.array([len(r) for r in found])
    inside = hits > 0

    ctx.status(f"Regions.containing (the controller's call) on the same {n_q} queries")
    from planner.dcc import Dcc
    from planner.regions import Regions

    regions = Regions(Dcc(ctx.world()), rm)
    regions.containing(Q[0])
    t_reg = np.zeros(n_q)
    with NoGc():
        for i, q in enumerate(Q):
            t0 = clock()
            regions.containing(q)
            t_reg[i] = clock() - t0
    t_reg *= 1e-3

    n_bf = 300 if quick else 1000
    ctx.status(f"brute force on {n_bf} of the same queries")
    t_bf = np.zeros(n_bf)
    mismatches = 0
    with NoGc():
        for i in range(n_bf):
            q = Q[i]
            t0 = clock()
            r = np.nonzero(np.all((lo <= q) & (q <= hi), axis=1))[0]
            t_bf[i] = clock() - t0
            if not np.array_equal(found[i], r) or [g.box for g in regions.containing(q)] != r.tolist():
                mismatches += 1
    t_bf *= 1e-3
    # untimed: points on the faces and corners of boxes, and one ulp outside a face
    n_face = 30 if quick else 100
    picks = rng.integers(B, size=n_face)
    corner = np.where(rng.random((n_face, dof)) < 0.5, lo[picks], hi[picks])
    j = rng.integers(dof, size=n_face)
    face = rng.uniform(lo[picks], hi[picks])
    face[np.arange(n_face), j] = corner[np.arange(n_face), j]
    outside = corner.copy()
    outside[np.arange(n_face), j] = np.where(corner[np.arange(n_face), j] == lo[picks, j], np.nextafter(lo[picks, j], -np.inf), np.nextafter(hi[picks, j], np.inf))
    for q in np.vstack([corner, face, outside]):
        if not np.array_equal(idx.containing(q), np.nonzero(np.all((lo <= q) & (q <= hi), axis=1))[0]):
            mismatches += 1
    compared = n_bf + 3 * n_face
    return _corridor_figures(ctx, quick) + [
        Figure("boxes indexed", B, "boxes", detail=origin),
        Figure("index build", build_ms, "ms", detail=f"BoxIndex over {B} boxes, a tree of depth {idx.depth}"),
        Figure("index memory", idx.nbytes / 1e6, "MB"),
        Figure(
            "lookup p50",
            np.median(t_idx),
            "µs",
            5.0,
            detail=f"BoxIndex.containing, {n_q} queries: half milestone + N(0, 0.05 rad), half uniform in the boxes' span; {np.mean(inside):.0%} inside a box, mean {hits[inside].mean() if np.any(inside) else 0:.1f} boxes per hit",
        ),
        Figure("lookup p99", pct(t_idx, 99), "µs", 20.0),
        Figure("lookup p50, q inside a box", np.median(t_idx[inside]) if np.any(inside) else float("nan"), "µs", detail=f"the {int(inside.sum())} queries of the same run that some box contains"),
        Figure("lookup p99, q inside a box", pct(t_idx[inside], 99), "µs"),
        Figure("Regions.containing p50", np.median(t_reg), "µs", detail="the controller's call on the same queries: the lookup and a Region per box found"),
        Figure("Regions.containing p99", pct(t_reg, 99), "µs"),
        Figure("brute force p50", np.median(t_bf), "µs", detail=f"numpy scan of all {B} boxes, first {n_bf} of the same queries"),
        Figure("speed-up brute/index", ratio(np.median(t_bf), np.median(t_idx[:n_bf])), "×", detail="ratio of medians on the same queries"),
        Figure(
            "mismatches vs brute force",
            mismatches,
            "queries",
            0.0,
            detail=f"of {compared}: the first {n_bf} timed queries (BoxIndex and Regions), and {3 * n_face} on box corners, on faces, one ulp outside a face",
        ),
    ]


def _corridor_figures(ctx: BenchContext, quick: bool) -> list[Figure]:
    """``plan_corridor`` as a session calls it at creation (``MpcServo.plan``: a fresh Dcc,
    the servo's in-view test on the milestones) on a465-post, whose straight start-goal
    segment is not free, with its view-focused roadmap: from the cell's start and from 19
    starts near it (N(0, 0.03 rad), collision-free); the first plan also builds the
    roadmap's search structures (once per loaded roadmap)."""
    from controller.mpc_servo import MpcServo
    from controller.task import ServoTask
    from planner.cell import load_cell
    from planner.dcc import Dcc
    from planner.ik import goal_configuration
    from planner.regions import Regions
    from planner.roadmap import build_roadmap

    cell = load_cell("a465-post")
    task = ServoTask.from_cell(cell)
    n_ms = 200 if quick else 5000  # quick: timing only, a corridor is rarely found
    last = [("", -1)]

    def progress(phase: str, k: int, total: int) -> None:
        if (phase, k) != last[0]:
            last[0] = (phase, k)
            ctx.status(f"building the a465-post roadmap for the corridor, {k}/{total} {phase}")

    rm = build_roadmap(cell, milestones=n_ms, seed=0, progress=progress, world=task.world)
    goal = goal_configuration(cell, robot=task.robot, world=task.world).q
    rng = np.random.default_rng(11)
    starts = [cell.q0]
    while len(starts) < 20:
        q = cell.q0 + rng.normal(0.0, 0.03, cell.q0.shape)
        if task.world.distance(q) > cell.collision.margin + 0.005:
            starts.append(q)
    times, found, milestones = [], 0, []
    for q in starts:
        servo = MpcServo(task, Regions(Dcc(task.world), rm), goal_q=goal)
        t0 = time.perf_counter()
        c = servo.plan(q)
        times.append((time.perf_counter() - t0) * 1e3)
        if c is not None and c.milestones:
            found += 1
            milestones.append(len(c.milestones))
    t = np.array(times)
    return [
        Figure(f"corridor at session creation p50, {n_ms} milestones", float(np.median(t[1:])), "ms", 50.0,
               detail=f"a465-post (view-focused roadmap, {len(rm.edges)} edges, {len(rm.boxes_lo)} boxes): DCC connections, cheapest in-view path, "
                      f"edge checks; {found}/{len(starts)} found, median {np.median(milestones) if milestones else 0:.0f} milestones"),
        Figure(f"  corridor p99 / first plan, {n_ms} milestones", pct(t[1:], 99), "ms", detail=f"first plan {t[0]:.1f} ms (builds the roadmap's search structures once)"),
    ]
