"""Bench section ``dcc``: DCC against fixed-resolution checking at equal safety."""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from bench.section import BenchContext, Figure, NoGc, pct, ratio, section

# ------------------------------------------------------------------ section: dcc


def _edges(world, rng: np.random.Generator, n: int, status: Callable[[str], None]) -> tuple[list[tuple[np.ndarray, np.ndarray]], np.ndarray]:
    """PRM-like edges between valid configurations: half from starts near obstacles (clearance
    between the margin and 5 cm), half from starts farther away; the end is a Gaussian step
    of 0.1-0.5 rad per joint from the start, clipped to the limits, and valid too.
    Returns the edges (shuffled) and a bool array: started near an obstacle."""
    robot = world.robot
    lo_ok = world.margin + world.distance_tolerance
    near_hi = 0.05

    def dist(q: np.ndarray) -> float:
        return float(world.body_distances(q).min())

    def uniform() -> np.ndarray:
        return rng.uniform(robot.lower, robot.upper)

    def near_start() -> np.ndarray:
        while True:
            qc = uniform()
            while dist(qc) > 0.0:
                qc = uniform()
            qf = uniform()
            while dist(qf) <= near_hi:
                qf = uniform()
            a, b = 0.0, 1.0  # bisect between free (t=0) and colliding (t=1) for the band
            for _ in range(40):
                t = 0.5 * (a + b)
                q = qf + t * (qc - qf)
                d = dist(q)
                if lo_ok < d < near_hi:
                    return q
                if d <= lo_ok:
                    b = t
                else:
                    a = t

    def far_start() -> np.ndarray:
        while True:
            q = uniform()
            if dist(q) > near_hi:
                return q

    edges, near = [], []
    for i in range(n):
        if i % 50 == 0:
            status(f"sampling edges {i}/{n}")
        is_near = i % 2 == 0
        while True:
            a = near_start() if is_near else far_start()
            for _ in range(50):
                sigma = rng.uniform(0.1, 0.5)
                b = np.clip(a + rng.normal(0.0, sigma, robot.dof), robot.lower, robot.upper)
                if dist(b) > lo_ok:
                    break
            else:
                continue
            break
        edges.append((a, b))
        near.append(is_near)
    order = rng.permutation(n)
    return [edges[i] for i in order], np.array(near)[order]


def _ground_truth(world, dcc, a: np.ndarray, b: np.ndarray, step_m: float = 0.001) -> bool:
    """True when the straight motion a -> b collides: exact distances at configurations so dense that no
    robot point moves more than ``step_m`` between two of them."""
    n = max(1, int(np.ceil(dcc.motion(b - a).max() / step_m)))
    t = np.linspace(0.0, 1.0, n + 1)
    return bool(np.any(world.collides(a + t[:, None] * (b - a))))


@section("dcc", "DCC vs fixed-resolution checking at equal safety")
def bench_dcc(ctx: BenchContext, quick: bool) -> list[Figure]:
    """DCC against OMPL's discrete motion validator at a resolution of equal safety, on the
    same edges: distance queries and time per edge, and how often each is wrong."""
    from ompl import base as ob

    from planner.dcc import Dcc
    from planner.validity import (
        ClearanceChecker,
        FixedResolutionChecker,
        equal_safety_resolution,
        joint_space,
    )

    world = ctx.world()
    robot = world.robot
    dof = robot.dof
    n_edges = 300 if quick else 2000
    n_truth = 60 if quick else 300
    n_disagree_cap = 60 if quick else 300
    rng = np.random.default_rng(20240603)
    ctx.status(f"sampling {n_edges} edges")
    edges, near = _edges(world, rng, n_edges, lambda m: ctx.status(m))

    dcc = Dcc(world)
    space = joint_space(robot.lower, robot.upper)
    si_fixed = ob.SpaceInformation(space)
    fixed_checker = FixedResolutionChecker(si_fixed, dcc)
    si_fixed.setStateValidityChecker(fixed_checker)
    resolution = equal_safety_resolution(space, dcc)
    si_fixed.setStateValidityCheckingResolution(resolution)
    si_fixed.setup()

    dcc_default = Dcc(world)  # its own cache, cleared per edge
    space_d = joint_space(robot.lower, robot.upper)
    si_default = ob.SpaceInformation(space_d)
    default_checker = ClearanceChecker(si_default, dcc_default)
    si_default.setStateValidityChecker(default_checker)
    si_default.setup()
    default_resolution = si_default.getStateValidityCheckingResolution()

    s1, s2 = space.allocState(), space.allocState()
    d1, d2 = space_d.allocState(), space_d.allocState()

    def ompl_check(si, checker, x1, x2) -> tuple[int, int, bool]:  # noqa: ANN001
        """(time, validity checks, free) of OMPL's validity of x1 plus its motion check x1 → x2."""
        c0 = checker.calls
        t0 = clock()
        ok = si.isValid(x1) and si.checkMotion(x1, x2)
        return clock() - t0, checker.calls - c0, ok

    def set_states(x1, x2, a: np.ndarray, b: np.ndarray) -> None:
        for i in range(dof):
            x1[i] = float(a[i])
            x2[i] = float(b[i])

    n = len(edges)
    q_dcc = np.zeros(n, dtype=np.int64)
    q_fix = np.zeros(n, dtype=np.int64)
    q_def = np.zeros(n, dtype=np.int64)
    t_dcc = np.zeros(n)
    t_fix = np.zeros(n)
    t_def = np.zeros(n)
    free_dcc = np.zeros(n, dtype=bool)
    free_fix = np.zeros(n, dtype=bool)
    free_def = np.zeros(n, dtype=bool)
    clock = time.perf_counter_ns
    with NoGc():
        for e, (a, b) in enumerate(edges):
            if e % 25 == 0:
                ctx.status(f"checking edge {e}/{n} (DCC, fixed resolution, OMPL default)")
            # DCC: a fresh cache per edge, so no query is shared between edges; both
            # endpoint queries are made (and counted) inside check().
            dcc._cache.clear()
            t0 = clock()
            res = dcc.check(a, b)
            t_dcc[e] = clock() - t0
            q_dcc[e] = res.queries
            free_dcc[e] = res.free
            # OMPL's discrete motion validator checks s2 and the interior, not s1 (a PRM
            # knows its milestones are valid); s1 is checked here too, so that endpoint
            # queries count for both methods.
            set_states(s1, s2, a, b)
            t_fix[e], q_fix[e], free_fix[e] = ompl_check(si_fixed, fixed_checker, s1, s2)
            # OMPL's default: 1 % of the extent, validity = clearance > margin.
            dcc_default._cache.clear()
            set_states(d1, d2, a, b)
            t_def[e], q_def[e], free_def[e] = ompl_check(si_default, default_checker, d1, d2)
    t_dcc *= 1e-6  # ns -> ms
    t_fix *= 1e-6
    t_def *= 1e-6

    # ground truth: a random subset (the edges are shuffled), plus edges on which the
    # methods disagree, where a wrong verdict is most likely to hide
    truth_idx = list(range(min(n_truth, n)))
    disagree = [e for e in range(len(truth_idx), n) if not (free_dcc[e] == free_fix[e] == free_def[e])]
    truth_idx += disagree[:n_disagree_cap]
    truth = {}
    for k, e in enumerate(truth_idx):
        if k % 10 == 0:
            ctx.status(f"ground truth (dense exact distances, 1 mm) {k}/{len(truth_idx)}")
        a, b = edges[e]
        truth[e] = _ground_truth(world, dcc, a, b)
    T = np.array(truth_idx, dtype=np.int64)
    collides = np.array([truth[e] for e in truth_idx], dtype=bool)

    def wrong(free: np.ndarray) -> int:
        return int(np.sum(free[T] & collides))

    def conservative(free: np.ndarray) -> int:
        return int(np.sum(~free[T] & ~collides))

    n_near = int(near.sum())
    edges_d = f"{n} edges ({n_near} from starts 1-5 cm from obstacles, {n - n_near} farther; Gaussian steps 0.1-0.5 rad)"
    truth_d = (
        f"ground truth by dense exact distances (no point moves > 1 mm) on {min(n_truth, n)} random edges"
        f" + {len(truth_idx) - min(n_truth, n)} where the methods disagree; {int(collides.sum())} of {len(T)} collide"
    )
    res_step = resolution * space.getMaximumExtent()
    # Σ_j r_j·|Δq_j| <= |r|₂·|Δq|₂: how far a robot point may move between two checked states
    default_move = default_resolution * space.getMaximumExtent() * float(np.linalg.norm(dcc.r))
    fix_d = f"OMPL DiscreteMotionValidator, resolution {resolution:.3g} of extent ({res_step * 1e3:.2f} mrad), clearance > 1.5·δ; endpoint s1 checked too"
    ratio_q = ratio(q_fix.sum(), q_dcc.sum())
    ratio_t = ratio(t_fix.sum(), t_dcc.sum())
    called = f"called free: DCC {free_dcc.mean():.0%}, fixed {free_fix.mean():.0%}, OMPL default {free_def.mean():.0%}"
    return [
        Figure("DCC queries/edge, mean", q_dcc.mean(), "queries", detail=f"median {np.median(q_dcc):.0f}; {edges_d}"),
        Figure("DCC queries/edge, median", np.median(q_dcc), "queries", detail=f"p99 {pct(q_dcc, 99):.0f}"),
        Figure("fixed-res queries/edge, mean", q_fix.mean(), "queries", detail=f"median {np.median(q_fix):.0f}; {fix_d}"),
        Figure("fixed-res queries/edge, median", np.median(q_fix), "queries", detail=f"p99 {pct(q_fix, 99):.0f}"),
        Figure("queries ratio fixed/DCC", ratio_q, "×", 5.0, compare=">=", detail=f"total over the same {n} edges; ratio of medians {ratio(np.median(q_fix), np.median(q_dcc)):.1f}"),
        Figure("DCC time/edge p50", np.median(t_dcc), "ms", detail=f"mean {t_dcc.mean():.3f} ms"),
        Figure("DCC time/edge p99", pct(t_dcc, 99), "ms"),
        Figure("fixed-res time/edge p50", np.median(t_fix), "ms", detail=f"mean {t_fix.mean():.3f} ms"),
        Figure("fixed-res time/edge p99", pct(t_fix, 99), "ms"),
        Figure("time ratio fixed/DCC", ratio_t, "×", 3.0, compare=">=", detail=f"total over the same {n} edges; ratio of medians {ratio(np.median(t_fix), np.median(t_dcc)):.1f}; {called}"),
        Figure("DCC wrong (free, but collides)", wrong(free_dcc), "edges", 0.0, detail=truth_d),
        Figure("fixed-res wrong (free, but collides)", wrong(free_fix), "edges", 0.0, detail=f"of {len(T)} edges with ground truth"),
        Figure("DCC conservative (blocked, but free)", conservative(free_dcc), "edges", detail=f"of {len(T)}: blocked though nothing touches (passes within δ, or below DCC's smallest piece); not wrong, a missed edge"),
        Figure("fixed-res conservative (blocked, but free)", conservative(free_fix), "edges", detail=f"of {len(T)}"),
        Figure(
            "OMPL default queries/edge, mean",
            q_def.mean(),
            "queries",
            detail=f"resolution {default_resolution:g} of extent ({default_resolution * space.getMaximumExtent():.3f} rad), clearance > δ; p50 time {np.median(t_def):.3f} ms",
        ),
        Figure(
            "OMPL default wrong (free, but collides)",
            wrong(free_def),
            "edges",
            detail=f"of {len(T)} with ground truth; between its checked states a robot point may move up to {default_move * 100:.1f} cm (δ = {dcc.margin * 100:g} cm): no guarantee",
        ),
        Figure("OMPL default conservative", conservative(free_def), "edges", detail=f"of {len(T)}"),
    ]


