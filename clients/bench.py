"""``servoplan bench``: every performance figure, with its budget from DESIGN.md.

The bench is a registry of *sections*. A section is a function ``(ctx, quick) -> list[Figure]``
registered by name with ``@section("name")``; the runner runs the registered sections in
registration order (or the ones ``--only`` names), prints one table and, with ``--json``,
writes the figures as DESIGN.md specifies. Adding a figure means adding a section (or a
figure to one), never touching the runner.

Every comparison is made in the same run: a method and its baseline are measured on the
same inputs, one after the other, in the same process.
"""

from __future__ import annotations

import gc
import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
import traceback
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console
from rich.table import Table

# --------------------------------------------------------------------------- figures


@dataclass
class Figure:
    """One measured number. ``met`` is derived from ``budget`` and ``compare`` unless given."""

    name: str
    value: float
    unit: str
    budget: float | None = None
    met: bool | None = None
    detail: str = ""
    compare: str = "<="  # how value is held against budget: "<=" or ">="
    section: str = ""  # set by the runner

    def __post_init__(self) -> None:
        if self.compare not in ("<=", ">="):
            raise ValueError(f"compare must be '<=' or '>=', not {self.compare!r}")
        self.value = float(self.value)
        if self.budget is not None:
            self.budget = float(self.budget)
        if self.met is None and self.budget is not None and math.isfinite(self.value):
            self.met = self.value <= self.budget if self.compare == "<=" else self.value >= self.budget

    def as_json(self) -> dict[str, Any]:
        return {
            "section": self.section,
            "name": self.name,
            "value": self.value if math.isfinite(self.value) else None,
            "unit": self.unit,
            "budget": self.budget,
            "compare": self.compare if self.budget is not None else None,
            "met": self.met,
            "detail": self.detail,
        }


@dataclass
class BenchContext:
    """Shared state for the sections of one run: the cell, its collision world, results that
    later sections reuse (``cache``), and ``status(msg)`` for the progress line."""

    quick: bool
    status: Callable[[str], None] = lambda msg: None
    cache: dict[str, Any] = field(default_factory=dict)
    cell_name: str = "paper-experiment"

    def cell(self):  # noqa: ANN201
        if "cell" not in self.cache:
            from planner.cell import load_cell

            self.cache["cell"] = load_cell(self.cell_name)
        return self.cache["cell"]

    def world(self):  # noqa: ANN201
        if "world" not in self.cache:
            from planner.collision import CollisionWorld

            self.cache["world"] = CollisionWorld.from_cell(self.cell())
        return self.cache["world"]


Section = Callable[[BenchContext, bool], list[Figure]]
SECTIONS: dict[str, tuple[Section, str]] = {}


def section(name: str, title: str = "") -> Callable[[Section], Section]:
    """Register a bench section under ``name`` (run in registration order)."""

    def register(fn: Section) -> Section:
        if name in SECTIONS:
            raise ValueError(f"bench section {name!r} registered twice")
        SECTIONS[name] = (fn, title or (fn.__doc__ or name).strip().splitlines()[0])
        return fn

    return register


# --------------------------------------------------------------------------- helpers


def _pct(x: Iterable[float], p: float) -> float:
    a = np.asarray(list(x) if not isinstance(x, np.ndarray) else x, dtype=float)
    return float(np.percentile(a, p)) if a.size else float("nan")


def _ratio(num: float, den: float) -> float:
    return float(num / den) if den > 0 else float("nan")


class _NoGc:
    """Collect, then keep the garbage collector out of a timed loop."""

    def __enter__(self) -> None:
        gc.collect()
        self._was = gc.isenabled()
        gc.disable()

    def __exit__(self, *exc: object) -> None:
        if self._was:
            gc.enable()


def machine_info() -> dict[str, Any]:
    cpu = platform.processor() or ""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            for line in fh:
                if line.lower().startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    info: dict[str, Any] = {
        "platform": platform.platform(),
        "cpu": cpu or "unknown",
        "cores": os.cpu_count(),
        "python": platform.python_version(),
    }
    try:
        from importlib import metadata

        info["servoplan"] = metadata.version("servoplan")
        info["ompl"] = metadata.version("ompl")
    except Exception:  # noqa: BLE001 - informational only
        pass
    return info


# ------------------------------------------------------------- section: distance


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
    with _NoGc():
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
        Figure("exact query p99 (pruned)", _pct(t_exact, 99), "µs"),
        Figure("exact query p50 (every pair)", np.median(t_full), "µs", detail=f"{n_pairs} pairs: {np.median(t_full) / max(n_pairs, 1) * 1e3:.0f} ns per pair"),
        Figure("FCL query p50 (every pair)", np.median(t_fcl), "µs", detail=f"python-fcl {n_pairs} capsule-box distances + posing: {np.median(t_fcl) / max(n_pairs, 1):.1f} µs per pair"),
        Figure("speed-up FCL / exact (pruned)", _ratio(np.median(t_fcl), np.median(t_exact)), "×", detail="medians, same configurations"),
        Figure("FCL over the exact distance, max", float(np.max(over)) * 1e3, "mm", detail="over every separated pair; the exact kernels are within 1e-6 m of the truth (tests/test_distance.py)"),
        Figure("FCL over the exact distance beyond 10 cm, max", float(np.max(over_far)) * 1e3, "mm", detail="what made FCL unfit: DCC adds d(qa) + d(qb)"),
    ]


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
    from planner.validity import ClearanceChecker, FixedResolutionChecker, equal_safety_resolution, joint_space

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
    with _NoGc():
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
    ratio_q = _ratio(q_fix.sum(), q_dcc.sum())
    ratio_t = _ratio(t_fix.sum(), t_dcc.sum())
    called = f"called free: DCC {free_dcc.mean():.0%}, fixed {free_fix.mean():.0%}, OMPL default {free_def.mean():.0%}"
    return [
        Figure("DCC queries/edge, mean", q_dcc.mean(), "queries", detail=f"median {np.median(q_dcc):.0f}; {edges_d}"),
        Figure("DCC queries/edge, median", np.median(q_dcc), "queries", detail=f"p99 {_pct(q_dcc, 99):.0f}"),
        Figure("fixed-res queries/edge, mean", q_fix.mean(), "queries", detail=f"median {np.median(q_fix):.0f}; {fix_d}"),
        Figure("fixed-res queries/edge, median", np.median(q_fix), "queries", detail=f"p99 {_pct(q_fix, 99):.0f}"),
        Figure("queries ratio fixed/DCC", ratio_q, "×", 5.0, compare=">=", detail=f"total over the same {n} edges; ratio of medians {_ratio(np.median(q_fix), np.median(q_dcc)):.1f}"),
        Figure("DCC time/edge p50", np.median(t_dcc), "ms", detail=f"mean {t_dcc.mean():.3f} ms"),
        Figure("DCC time/edge p99", _pct(t_dcc, 99), "ms"),
        Figure("fixed-res time/edge p50", np.median(t_fix), "ms", detail=f"mean {t_fix.mean():.3f} ms"),
        Figure("fixed-res time/edge p99", _pct(t_fix, 99), "ms"),
        Figure("time ratio fixed/DCC", ratio_t, "×", 3.0, compare=">=", detail=f"total over the same {n} edges; ratio of medians {_ratio(np.median(t_fix), np.median(t_dcc)):.1f}; {called}"),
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


# -------------------------------------------------------------- section: roadmap


def _roadmap_checksum(rm) -> str:  # noqa: ANN001
    from planner.roadmap import ARRAYS, _checksum

    return _checksum({name: getattr(rm, name) for name in ARRAYS})


_FRESH_BUILD = """
import sys
from planner.cell import load_cell
from planner.roadmap import ARRAYS, _checksum, build_roadmap
rm = build_roadmap(load_cell(sys.argv[1]), milestones=int(sys.argv[2]), seed=int(sys.argv[3]))
print("CHECKSUM", _checksum({n: getattr(rm, n) for n in ARRAYS}))
"""


def _start_fresh_build(cell_name: str, milestones: int, seed: int) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-c", _FRESH_BUILD, cell_name, str(milestones), str(seed)],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )


def _fresh_checksum(proc: subprocess.Popen) -> str | None:
    try:
        out, _ = proc.communicate(timeout=600)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()
        return None
    for line in out.splitlines():
        if line.startswith("CHECKSUM "):
            return line.split()[1]
    return None


@section("roadmap", "PRM roadmap build with DCC edges")
def bench_roadmap(ctx: BenchContext, quick: bool) -> list[Figure]:
    """PRM build on paper-experiment at several sizes: time, edges, boxes, certified share,
    mean box volume, load time of the saved file; and same seed, same roadmap."""
    from planner.roadmap import Roadmap, build_roadmap

    cell = ctx.cell()
    world = ctx.world()
    sizes = (300, 1000) if quick else (1000, 2000, 5000)
    seed = 0
    figures: list[Figure] = []
    roadmaps: dict[int, Any] = ctx.cache.setdefault("roadmaps", {})
    checksums: dict[int, str] = {}
    with tempfile.TemporaryDirectory(prefix="servoplan-bench-") as tmp:
        for n in sizes:
            last = [-1]

            def progress(k: int, n: int = n) -> None:
                if k != last[0]:
                    last[0] = k
                    ctx.status(f"building PRM, {k}/{n} milestones")

            t0 = time.perf_counter()
            rm = build_roadmap(cell, milestones=n, seed=seed, progress=progress, world=world)
            build_s = time.perf_counter() - t0
            roadmaps[n] = rm
            checksums[n] = _roadmap_checksum(rm)
            s = rm.summary()
            path = rm.save(Path(tmp) / f"roadmap-{n}.npz")
            ctx.status(f"loading the {n}-milestone roadmap")
            loads = []
            for _ in range(5):
                t0 = time.perf_counter()
                Roadmap.load(path, cell)
                loads.append((time.perf_counter() - t0) * 1e3)
            size_mb = path.stat().st_size / 1e6
            figures += [
                Figure(f"build, {n} milestones", build_s, "s", 60.0 if n == 5000 else None, detail=f"seed {seed} requested; {s['distance_queries']} distance queries, {s['motions_checked']} motions checked"),
                Figure(f"edges, {n} milestones", s["edges"], "edges"),
                Figure(f"boxes, {n} milestones", s["boxes"], "boxes", detail=f"{s['boxes_per_edge']} per edge"),
                Figure(f"certified share, {n} milestones", 100.0 * float(s["certified_share"]), "%", detail="motions OMPL asked about that DCC certified"),
                Figure(f"mean box volume, {n} milestones", s["mean_box_volume_rad6"], "rad⁶", detail=f"median {s['median_box_volume_rad6']:.3g} rad⁶"),
                Figure(f"load time, {n} milestones", float(np.median(loads)), "ms", detail=f"median of 5 Roadmap.load(path, cell), {size_mb:.1f} MB file"),
            ]
    # Same seed, same roadmap: two fresh processes against each other, and this process's
    # builds (its first at this size and a rebuild) against them. Started after the timed
    # builds, so they do not disturb those.
    n0 = sizes[0]
    ctx.status(f"determinism: {n0} milestones, seed {seed}, in two fresh processes and again here")
    procs = [_start_fresh_build(ctx.cell_name, n0, seed) for _ in range(2)]
    again = _roadmap_checksum(build_roadmap(cell, milestones=n0, seed=seed, world=world))
    fresh = [_fresh_checksum(p) for p in procs]
    fresh_ok = fresh[0] is not None and fresh[0] == fresh[1]
    here = [checksums[n0] == fresh[0], again == fresh[0]]
    figures.append(
        Figure(
            f"same seed, same roadmap: fresh processes ({n0})",
            float(fresh_ok),
            "bool",
            1.0,
            compare=">=",
            detail="two `build_roadmap(seed=0)` in new processes, checksums of all arrays" + ("" if all(fresh) else "; a fresh process failed"),
        )
    )
    figures.append(
        Figure(
            f"same seed, same roadmap: in this process ({n0})",
            float(fresh_ok and all(here)),
            "bool",
            1.0,
            compare=">=",
            detail=(
                f"this run's first {n0}-milestone build {'equals' if here[0] else 'differs from'} the fresh processes', "
                f"a rebuild here {'equals' if here[1] else 'differs'}"
                + ("" if all(here) else " (OMPL's RNG takes a seed only before first use: any earlier SpaceInformation.setup() in the process starts it)")
            ),
        )
    )
    return figures


# -------------------------------------------------------------- section: regions


@section("regions", "Region lookup among the roadmap's boxes")
def bench_regions(ctx: BenchContext, quick: bool) -> list[Figure]:
    """BoxIndex.containing among the boxes of the largest roadmap of this run (or one built
    here), against a numpy scan of every box, on the same queries."""
    from planner.regions import BoxIndex

    roadmaps = ctx.cache.get("roadmaps") or {}
    if roadmaps:
        n_ms = max(roadmaps)
        rm = roadmaps[n_ms]
        origin = f"boxes of the {n_ms}-milestone roadmap built by the roadmap section"
    else:
        from planner.roadmap import build_roadmap

        n_ms = 1000 if quick else 5000
        last = [-1]

        def progress(k: int) -> None:
            if k != last[0]:
                last[0] = k
                ctx.status(f"building a PRM for its boxes, {k}/{n_ms} milestones")

        rm = build_roadmap(ctx.cell(), milestones=n_ms, seed=0, progress=progress, world=ctx.world())
        ctx.cache.setdefault("roadmaps", {})[n_ms] = rm
        origin = f"boxes of a {n_ms}-milestone roadmap built for this section"
    lo = np.ascontiguousarray(rm.boxes_lo)
    hi = np.ascontiguousarray(rm.boxes_hi)
    B, dof = lo.shape
    ctx.status(f"indexing {B} boxes")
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
    with _NoGc():
        for i, q in enumerate(Q):
            t0 = clock()
            r = idx.containing(q)
            t_idx[i] = clock() - t0
            found.append(r)
    t_idx *= 1e-3  # ns -> µs

    n_bf = 300 if quick else 1000
    ctx.status(f"brute force on {n_bf} of the same queries")
    t_bf = np.zeros(n_bf)
    mismatches = 0
    with _NoGc():
        for i in range(n_bf):
            q = Q[i]
            t0 = clock()
            r = np.nonzero(np.all((lo <= q) & (q <= hi), axis=1))[0]
            t_bf[i] = clock() - t0
            if not np.array_equal(np.sort(found[i]), r):
                mismatches += 1
    t_bf *= 1e-3
    hits = np.array([len(r) for r in found])
    return [
        Figure("boxes indexed", B, "boxes", detail=origin),
        Figure("index build", build_ms, "ms", detail=f"BoxIndex over {B} boxes"),
        Figure("index memory", idx.nbytes / 1e6, "MB"),
        Figure(
            "lookup p50",
            np.median(t_idx),
            "µs",
            20.0,
            detail=f"{n_q} queries: half milestone + N(0, 0.05 rad), half uniform in the boxes' span; {np.mean(hits > 0):.0%} inside a box, mean {hits[hits > 0].mean() if np.any(hits) else 0:.1f} boxes per hit",
        ),
        Figure("lookup p99", _pct(t_idx, 99), "µs"),
        Figure("brute force p50", np.median(t_bf), "µs", detail=f"numpy scan of all {B} boxes, first {n_bf} of the same queries"),
        Figure("speed-up brute/index", _ratio(np.median(t_bf), np.median(t_idx[:n_bf])), "×", detail="ratio of medians on the same queries"),
        Figure("mismatches vs brute force", mismatches, "queries", 0.0, detail=f"of {n_bf} queries compared"),
    ]


# ----------------------------------------------------------------------- runner


def _fmt(v: float | None) -> str:
    if v is None:
        return "–"
    if not math.isfinite(v):
        return str(v)
    if float(v).is_integer() and abs(v) < 1e15:
        return f"{int(v)}"
    a = abs(v)
    if a >= 100:
        return f"{v:.1f}"
    if a >= 1:
        return f"{v:.3g}" if a < 10 else f"{v:.2f}"
    return f"{v:.3g}"


def _met(m: bool | None) -> str:
    return "–" if m is None else ("[green]✓[/]" if m else "[bold red]✗[/]")


def figures_table(figures: list[Figure], title: str = "servoplan bench") -> tuple[Table, list[str]]:
    """The table, and the figures' details as numbered notes (the table stays narrow)."""
    table = Table(title=title, title_justify="left")
    table.add_column("section", style="bold")
    table.add_column("figure")
    table.add_column("value", justify="right")
    table.add_column("unit")
    table.add_column("budget", justify="right")
    table.add_column("met", justify="center")
    table.add_column("note", justify="right", style="dim")
    notes: list[str] = []
    prev = None
    for i, f in enumerate(figures):
        last_of_section = i + 1 < len(figures) and figures[i + 1].section != f.section
        budget = "–" if f.budget is None else f"{'≤' if f.compare == '<=' else '≥'} {_fmt(f.budget)}"
        mark = ""
        if f.detail:
            notes.append(f.detail)
            mark = str(len(notes))
        table.add_row(f.section if f.section != prev else "", f.name, _fmt(f.value), f.unit, budget, _met(f.met), mark, end_section=last_of_section)
        prev = f.section
    return table, notes


def run_bench(console: Console, quick: bool = False, json_out: Path | None = None, only: list[str] | None = None) -> int:
    """Run the bench sections (all, or those named in ``only``), print the table, write JSON.

    Returns the exit code: 0 when every section ran (missed budgets are part of the report),
    1 when a section failed, 2 for unknown section names."""
    names = list(SECTIONS)
    if only is not None:
        wanted = [s.strip() for s in only if s.strip()]
        unknown = [s for s in wanted if s not in SECTIONS]
        if unknown or not wanted:
            err = Console(stderr=True)
            what = f"unknown bench section{'s' if len(unknown) > 1 else ''}: {', '.join(unknown)}" if unknown else "no bench section named"
            err.print(f"[bold red]error:[/] {what}; valid sections: {', '.join(SECTIONS)}")
            return 2
        names = [n for n in SECTIONS if n in wanted]

    date = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    machine = machine_info()
    console.print(
        f"[bold]servoplan bench[/] {date} · {machine['platform']} · {machine['cpu']} · {machine['cores']} cores"
        f" · Python {machine['python']} · quick={quick} · sections: {', '.join(names)}"
    )
    figures: list[Figure] = []
    timings: dict[str, float] = {}
    failed: list[str] = []
    cache: dict[str, Any] = {}  # one per run: the cell, its world, the roadmaps built
    with console.status("starting") as status:
        for k, name in enumerate(names, 1):
            fn, title = SECTIONS[name]
            prefix = f"[bold]{name}[/] ({k}/{len(names)})"

            def say(msg: str, prefix: str = prefix) -> None:
                status.update(f"{prefix} {msg}")

            ctx = BenchContext(quick=quick, status=say, cache=cache)
            say(title)
            t0 = time.perf_counter()
            try:
                got = fn(ctx, quick)
            except Exception:  # noqa: BLE001 - report and go on with the other sections
                timings[name] = time.perf_counter() - t0
                failed.append(name)
                console.print(f"[bold red]section {name} failed[/] after {timings[name]:.1f} s:")
                console.print(traceback.format_exc(), markup=False, highlight=False)
                continue
            timings[name] = time.perf_counter() - t0
            for f in got:
                f.section = name
            figures += got
            missed = sum(1 for f in got if f.met is False)
            console.print(f"  {name}: {len(got)} figures in {timings[name]:.1f} s" + (f", [red]{missed} budget(s) missed[/]" if missed else ""))
    table, notes = figures_table(figures, title=f"servoplan bench{' --quick' if quick else ''}")
    console.print(table)
    for k, note in enumerate(notes, 1):
        console.print(f"[dim]{k:>3}[/] {note}", highlight=False)
    total = sum(timings.values())
    met = sum(1 for f in figures if f.met is True)
    missed = [f for f in figures if f.met is False]
    console.print(f"{len(figures)} figures in {total:.1f} s; budgets met {met}/{met + len(missed)}" + (f"; missed: {', '.join(f'{f.section}: {f.name}' for f in missed)}" if missed else ""))
    if json_out is not None:
        doc = {
            "date": date,
            "machine": machine,
            "quick": bool(quick),
            "sections": {n: round(t, 3) for n, t in timings.items()},
            "failed": failed,
            "figures": [f.as_json() for f in figures],
        }
        json_out = Path(json_out)
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(json.dumps(doc, indent=2, ensure_ascii=False, allow_nan=False) + "\n", encoding="utf-8")
        console.print(f"wrote {json_out}")
    return 1 if failed else 0



# Sections that live in their own modules register themselves on import.
import clients.bench_servo  # noqa: E402,F401
import clients.bench_service  # noqa: E402,F401
