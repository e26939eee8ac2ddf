"""Bench section ``load``: many 30 Hz sessions, each stepped by its own controller process."""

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


def _run_load(tmp: Path, cell_name: str, n_sessions: int, rate: float, duration: float, record: bool, stream: bool, status) -> dict:  # noqa: ANN001
    """``n_sessions`` controller processes against one fresh service; every latency."""
    import multiprocessing as mp

    from clients.local_service import stop_service

    status(f"load: starting the service{' (recording)' if record else ''}")
    proc, url = start_local_service(tmp, record, env={"SERVOPLAN_MAX_SESSIONS": str(max(16, n_sessions + 4))})
    try:
        status(f"load: {n_sessions} cell controllers at {rate:.0f} Hz for {duration:.0f} s{' (recording)' if record else ''}")
        start_at = time.time() + 4.0 + 0.6 * n_sessions  # every controller process up and its session created
        with mp.get_context("spawn").Pool(n_sessions) as pool:
            jobs = [pool.apply_async(_cell_controller, (url, cell_name, i, start_at, duration, rate, stream)) for i in range(n_sessions)]
            got = [j.get(timeout=duration + 180) for j in jobs]
    finally:
        stop_service(proc)
    lat = np.concatenate([np.asarray(x, dtype=float) for x, _ in got]) if got else np.zeros(0)
    return {"lat": lat, "errors": sum(e for _, e in got), "asked": n_sessions * rate * duration}


def _holds(run: dict, deadline_ms: float) -> bool:
    lat = run["lat"]
    return bool(len(lat) and run["errors"] == 0 and np.sum(lat > deadline_ms) == 0 and len(lat) >= 0.97 * run["asked"])


@section("load", "Sessions at 30 Hz, controllers in their own processes, bounded load on 127.0.0.1")
def bench_load(ctx: BenchContext, quick: bool) -> list[Figure]:
    """Cell controllers, each its own process with its own connection (the WebSocket
    stream) and simulated plant (as real cell controllers are), step their sessions at
    30 Hz for a fixed time against one service process; client-side latency per step,
    deadlines missed (> 33 ms), errors. First 24 sessions (the budget), then a sweep of
    session counts with and without recording for the largest count that holds (0 late,
    0 errors, >= 97 % of the asked steps). Bounded in count and time, 127.0.0.1 only. On
    this machine the controllers share the two cores with the service."""
    cell = ctx.cell()
    rate, deadline = 30.0, 1e3 / 30.0
    duration = 4.0 if quick else 10.0
    n_main = 8 if quick else 24
    sweep = (4, 8) if quick else (8, 12, 16, 20, 24, 32)
    with tempfile.TemporaryDirectory() as tmpd:
        tmp = Path(tmpd)
        (tmp / "roadmaps").mkdir()
        main = _run_load(tmp, cell.name, n_main, rate, duration, False, True, ctx.status)
        largest: dict[bool, int] = {}
        for record in (False, True):
            largest[record] = 0
            for n in sweep:
                run = main if (n == n_main and not record) else _run_load(tmp, cell.name, n, rate, duration, record, True, ctx.status)
                if not _holds(run, deadline):
                    break
                largest[record] = n
    allv, errors = main["lat"], main["errors"]
    achieved = len(allv) / duration
    asked = n_main * rate
    return [
        Figure(f"p99 step latency, {n_main} sessions at 30 Hz", pct(allv, 99), "ms", 33.0, detail=f"{len(allv)} steps in {duration:.0f} s ({achieved:.0f} steps/s of {asked:.0f} asked); {n_main} controller processes on the WebSocket stream, one service process, all on this machine"),
        Figure(f"p50 step latency, {n_main} sessions at 30 Hz", pct(allv, 50), "ms"),
        Figure("deadlines missed (> 33 ms)", float(np.sum(allv > deadline)), "steps", 0.0, detail=f"of {len(allv)}"),
        Figure("errors", float(errors), "requests", 0.0),
        Figure("throughput", achieved, "steps/s", asked * 0.97, compare=">="),
        Figure("largest 30 Hz session count that holds", largest[False], "sessions", detail=f"swept {', '.join(map(str, sweep))}; holds = 0 late, 0 errors, >= 97 % of the asked steps; {duration:.0f} s each"),
        Figure("same, recording on", largest[True], "sessions", detail="every session recorded to .rrd"),
    ]
