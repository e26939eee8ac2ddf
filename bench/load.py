"""Bench sections ``load`` and ``load-workers``: many 30 Hz sessions, each stepped by its
own cell-controller process over the WebSocket stream.

``load`` is the service as ``servoplan serve`` starts it by default (one process: the
sessions live in the HTTP process): 24 sessions (the budget), then a sweep of session
counts, with and without recording, for the largest count that holds. ``load-workers``
is the deployment for loads beyond one core: ``--workers 2`` and every session recorded.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from bench.section import BenchContext, Figure, pct, section
from bench.serving import start_local_service


def _cell_controller(url: str, cell_name: str, seed: int, start_at: float, duration: float, rate: float, stream: bool = True) -> tuple[list[float], int]:
    """One simulated cell controller in its own process: step a session at ``rate`` Hz
    from ``start_at`` (wall clock) for ``duration`` s; client-side latencies in ms."""
    from clients.client import RemoteServo, ServoClient
    from planner.cell import load_cell
    from sim.plant import Plant

    cell = load_cell(cell_name)
    plant = Plant.from_cell(cell, seed=seed, noise_px=0.3)
    lat: list[float] = []
    errors = 0
    with ServoClient(url) as client:
        remote = RemoteServo(client, cell_name, stream=stream)
        remote.reset()
        time.sleep(max(0.0, start_at - time.time()))
        start = time.perf_counter()
        period = 1.0 / rate
        k = 0
        while time.perf_counter() - start < duration:
            q, f, t = plant.measure()
            t0 = time.perf_counter()
            try:
                r = remote.step(q, f, t)
                lat.append((time.perf_counter() - t0) * 1e3)
                plant.apply(r.qdot, plant.dt)
            except Exception:  # noqa: BLE001
                errors += 1
            k += 1
            sleep = start + k * period - time.perf_counter()
            if sleep > 0:
                time.sleep(sleep)
        remote.close()
    return lat, errors


RATE = 30.0
DEADLINE_MS = 1e3 / RATE


def _run_load(tmp: Path, cell_name: str, n_sessions: int, duration: float, record: bool, workers: int, status) -> dict:  # noqa: ANN001
    """``n_sessions`` controller processes against one fresh service; every latency."""
    import multiprocessing as mp

    from clients.local_service import stop_service

    what = f"{workers} session process{'es' if workers > 1 else ''}, recording {'on' if record else 'off'}"
    status(f"starting the service ({what})")
    proc, url = start_local_service(tmp, record, workers, env={"SERVOPLAN_MAX_SESSIONS": str(max(16, n_sessions + 4))})
    try:
        status(f"{n_sessions} cell controllers at {RATE:.0f} Hz for {duration:.0f} s ({what})")
        start_at = time.time() + 4.0 + 0.6 * n_sessions  # every controller process up and its session created
        with mp.get_context("spawn").Pool(n_sessions) as pool:
            jobs = [pool.apply_async(_cell_controller, (url, cell_name, i, start_at, duration, RATE, True)) for i in range(n_sessions)]
            got = [j.get(timeout=duration + 180) for j in jobs]
            pool.close()
            pool.join()
    finally:
        stop_service(proc)
    lat = np.concatenate([np.asarray(x, dtype=float) for x, _ in got]) if got else np.zeros(0)
    return {"lat": lat, "errors": sum(e for _, e in got), "asked": n_sessions * RATE * duration, "n": n_sessions, "duration": duration, "what": what}


def _holds(run: dict) -> bool:
    lat = run["lat"]
    return bool(len(lat) and run["errors"] == 0 and np.sum(lat > DEADLINE_MS) == 0 and len(lat) >= 0.97 * run["asked"])


def _figures(run: dict) -> list[Figure]:
    lat, n, duration = run["lat"], run["n"], run["duration"]
    achieved = len(lat) / duration
    asked = n * RATE
    return [
        Figure(f"p99 step latency, {n} sessions at 30 Hz", pct(lat, 99), "ms", 33.0,
               detail=f"{len(lat)} steps in {duration:.0f} s ({achieved:.0f} steps/s of {asked:.0f} asked); {n} controller processes on the WebSocket stream; service: {run['what']}; all on this machine"),
        Figure(f"p50 step latency, {n} sessions at 30 Hz", pct(lat, 50), "ms"),
        Figure("deadlines missed (> 33 ms)", float(np.sum(lat > DEADLINE_MS)), "steps", 0.0, detail=f"of {len(lat)}"),
        Figure("errors", float(run["errors"]), "requests", 0.0),
        Figure("throughput", achieved, "steps/s", asked * 0.97, compare=">="),
    ]


@section("load", "24 sessions at 30 Hz against the default service (one process), and the largest count that holds")
def bench_load(ctx: BenchContext, quick: bool) -> list[Figure]:
    """Cell controllers, each its own process with its own connection (the WebSocket
    stream) and simulated plant (as real cell controllers are), step their sessions at
    30 Hz for a fixed time against ``servoplan serve`` as it starts by default;
    client-side latency per step, deadlines missed (> 33 ms), errors. Then a sweep of
    session counts with and without recording: the largest count that holds (0 late,
    0 errors, >= 97 % of the asked steps). Bounded in count and time, 127.0.0.1 only. On
    this machine the controllers share the two cores with the service."""
    cell = ctx.cell()
    duration = 4.0 if quick else 10.0
    n_main = 8 if quick else 24
    sweep = (4, 8) if quick else (8, 16, 24, 32)
    with tempfile.TemporaryDirectory() as tmpd:
        tmp = Path(tmpd)
        (tmp / "roadmaps").mkdir()
        main = _run_load(tmp, cell.name, n_main, duration, False, 1, ctx.status)
        largest: dict[bool, int] = {}
        for record in (False, True):
            largest[record] = 0
            for n in sweep:
                run = main if (n == n_main and not record) else _run_load(tmp, cell.name, n, duration, record, 1, ctx.status)
                if not _holds(run):
                    break
                largest[record] = n
    return _figures(main) + [
        Figure("largest 30 Hz session count that holds", largest[False], "sessions", detail=f"swept {', '.join(map(str, sweep))}; holds = 0 late, 0 errors, >= 97 % of the asked steps; {duration:.0f} s each"),
        Figure("same, recording on", largest[True], "sessions", detail="every session recorded to .rrd"),
    ]


@section("load-workers", "24 sessions at 30 Hz against --workers 2, recording on")
def bench_load_workers(ctx: BenchContext, quick: bool) -> list[Figure]:
    """The same cell controllers against ``servoplan serve --workers 2``, every session recorded."""
    cell = ctx.cell()
    with tempfile.TemporaryDirectory() as tmpd:
        tmp = Path(tmpd)
        (tmp / "roadmaps").mkdir()
        run = _run_load(tmp, cell.name, 8 if quick else 24, 4.0 if quick else 10.0, True, 2, ctx.status)
    return _figures(run)
