"""Bench section ``roadmap``: the PRM build with DCC edges, serial, on a local Dask cluster and
as OMPL's own PRM (the baseline), with its phases, and its repeatability."""

from __future__ import annotations

import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from bench.section import BenchContext, Figure, section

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


def _status(ctx: BenchContext, what: str):  # noqa: ANN202
    last = [("", -1)]

    def progress(phase: str, k: int, total: int) -> None:
        if (phase, k) != last[0]:
            last[0] = (phase, k)
            ctx.status(f"{what}, {k}/{total} {phase}")

    return progress


def _worker_cpu(client) -> dict[str, float]:  # noqa: ANN001
    return client.run(time.process_time)


def dask_build_child(cell_name: str, milestones: int, seed: int, workers: int) -> None:
    """The Dask build of the ``roadmap`` section, run as ``python -c`` in a process of its own.

    Everything ``dask.distributed`` starts lives in this process and dies with it: the local
    cluster's scheduler, its event-loop thread and the ``Dask-Offload`` thread pool that
    ``distributed.utils`` creates on import and starts on first use (a module-level executor
    no public API shuts down). In the bench process they would be alive at the start of
    every later section. Progress lines ``P phase k total`` and one ``RESULT {json}`` line
    go to stdout."""
    import json

    from clients.cluster import cluster
    from planner.cell import load_cell
    from planner.roadmap import build_roadmap

    def progress(phase: str, k: int, total: int) -> None:
        print("P", phase, k, total, flush=True)

    cell = load_cell(cell_name)
    t0 = time.perf_counter()
    with cluster(workers=workers) as dask_map:
        startup_s = time.perf_counter() - t0
        w0 = _worker_cpu(dask_map.client)
        t0, c0 = time.perf_counter(), time.process_time()
        rm = build_roadmap(cell, milestones=milestones, seed=seed, progress=progress, executor=dask_map)
        dask_s, main_cpu = time.perf_counter() - t0, time.process_time() - c0
        w1 = _worker_cpu(dask_map.client)
    spent = sorted((w1[a] - w0[a] for a in w1 if a in w0), reverse=True)
    out = {"startup_s": startup_s, "dask_s": dask_s, "main_cpu": main_cpu, "spent": spent,
           "phase_seconds": rm.meta["phase_seconds"], "checksum": _roadmap_checksum(rm)}
    print("RESULT", json.dumps(out), flush=True)


_DASK_CHILD = "import sys; from bench.roadmap import dask_build_child; dask_build_child(sys.argv[1], *map(int, sys.argv[2:]))"


def _dask_build(ctx: BenchContext, n: int, seed: int, workers: int) -> dict[str, Any]:
    """``dask_build_child`` in a fresh process (this checkout first on its path); its result."""
    import json
    import os

    root = str(Path(__file__).resolve().parents[1])
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([root, *[p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]])}
    what = f"building PRM on Dask ({workers} workers)"
    ctx.status(f"starting a local Dask cluster, {workers} workers, in a process of its own")
    result = None
    with tempfile.TemporaryFile("w+") as errf:
        proc = subprocess.Popen([sys.executable, "-c", _DASK_CHILD, ctx.cell_name, str(n), str(seed), str(workers)],
                                stdout=subprocess.PIPE, stderr=errf, text=True, env=env)
        try:
            assert proc.stdout is not None
            for line in proc.stdout:
                if line.startswith("P "):
                    _, phase, k, total = line.split()
                    ctx.status(f"{what}, {k}/{total} {phase}")
                elif line.startswith("RESULT "):
                    result = json.loads(line[len("RESULT "):])
        finally:
            try:
                proc.wait(timeout=120)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        errf.seek(0)
        err = errf.read()
    if result is None:
        tail = [ln for ln in err.splitlines() if "nanobind" not in ln][-5:]
        raise RuntimeError(f"the Dask build process failed (exit {proc.returncode}): {' | '.join(tail)}")
    return result


def _parallel_figures(ctx: BenchContext, n: int, seed: int, serial, serial_checksum: str, serial_cpu: float) -> list[Figure]:  # noqa: ANN001
    """The n-milestone build three ways in this run: OMPL's og.PRM with DCC inline (the
    baseline, one process), the batched build in this process (timed above), and the batched
    build on a local Dask cluster of this machine's cores (driven from a process of its own,
    ``dask_build_child``: nothing of Dask stays behind in the bench); their phases, and equality.

    CPU seconds beside the wall times: on a machine shared with other work the wall time
    of a parallel build says little, the CPU each worker spent says what it costs."""
    import os

    from planner.roadmap import build_roadmap_ompl

    cell, world = ctx.cell(), ctx.world()
    cores = os.cpu_count() or 1
    t0, c0 = time.perf_counter(), time.process_time()
    ompl = build_roadmap_ompl(cell, milestones=n, seed=seed, world=world)
    ompl_s, ompl_cpu = time.perf_counter() - t0, time.process_time() - c0
    same_graph = ompl.same_graph(serial)
    got = _dask_build(ctx, n, seed, cores)
    startup_s, dask_s, main_cpu, spent = got["startup_s"], got["dask_s"], got["main_cpu"], got["spent"]
    serial_s = float(serial.meta["build_seconds"])
    ph, sph = got["phase_seconds"], serial.meta["phase_seconds"]
    rest = ph["milestones"] + ph["candidates"] + ph["assembly"]
    return [
        Figure(f"build on Dask, {n} milestones", dask_s, "s", 10.0, detail=f"local cluster, {cores} worker processes × 1 thread, started beforehand ({startup_s:.1f} s); "
               f"{dask_s and serial_s / dask_s:.2f}× the serial build, {dask_s and ompl_s / dask_s:.2f}× OMPL's PRM"),
        Figure(f"  Dask build, CPU of the busiest worker, {n} milestones", spent[0] if spent else float("nan"), "s",
               detail=f"workers {', '.join(f'{x:.1f}' for x in spent)} s CPU, the client process {main_cpu:.1f} s (scheduler, client, serial phases)"),
        Figure(f"  baseline: OMPL og.PRM, DCC inline, {n} milestones", ompl_s, "s", detail=f"one process, every motion checked inside growRoadmap (the build before batching); {ompl_cpu:.1f} s CPU"),
        Figure(f"  serial batched build, {n} milestones", serial_s, "s", detail=f"this process, {serial_cpu:.1f} s CPU; phases: milestones {sph['milestones']:.2f} s, candidates {sph['candidates']:.2f} s, "
               f"certification {sph['certification']:.2f} s, assembly {sph['assembly']:.2f} s"),
        Figure(f"  Dask build phases, {n} milestones", ph["certification"], "s", detail=f"certification (parallel, waited for beyond the k-d tree); the rest {rest:.2f} s: "
               f"milestones {ph['milestones']:.2f} s (this process, compiled distances), candidates {ph['candidates']:.2f} s (k-d tree, this process, "
               f"while the workers certify the earlier blocks), assembly {ph['assembly']:.2f} s (this process)"),
        Figure("  Dask cluster start-up", startup_s, "s", detail=f"LocalCluster, {cores} processes, until all workers joined"),
        Figure(f"same roadmap on Dask as serial ({n})", float(got["checksum"] == serial_checksum), "bool", 1.0, compare=">=", detail="checksums of all arrays (the Dask build in a fresh process)"),
        Figure(f"same graph as OMPL's og.PRM ({n})", float(same_graph), "bool", 1.0, compare=">=", detail="milestones, edges and boxes bit for bit; numbering aside"),
    ]


@section("roadmap", "PRM roadmap build with DCC edges", shares=("roadmaps",))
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
    cpu: dict[int, float] = {}
    with tempfile.TemporaryDirectory(prefix="servoplan-bench-") as tmp:
        for n in sizes:
            progress = _status(ctx, "building PRM")

            t0, c0 = time.perf_counter(), time.process_time()
            rm = build_roadmap(cell, milestones=n, seed=seed, progress=progress, world=world)
            build_s = time.perf_counter() - t0
            cpu[n] = time.process_time() - c0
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
    figures += _parallel_figures(ctx, sizes[-1], seed, roadmaps[sizes[-1]], checksums[sizes[-1]], cpu[sizes[-1]])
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


