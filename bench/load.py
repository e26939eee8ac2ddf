"""Bench sections for the service: one REST step end to end, and eight sessions at 30 Hz."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from bench.section import BenchContext, Figure, pct, section
from bench.serving import start_local_service


def _cell_controller(url: str, cell_name: str, seed: int, start_at: float, duration: float, rate: float) -> tuple[list[float], int]:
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
        remote = RemoteServo(client, cell_name)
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


@section("load", "Eight sessions at 30 Hz each, bounded load on 127.0.0.1")
def bench_load(ctx: BenchContext, quick: bool) -> list[Figure]:
    """Eight cell controllers, each its own process with its own connection and simulated
    plant (as real cell controllers are), step their sessions at 30 Hz for a fixed time
    against one service (sessions over its worker processes); client-side latency per
    step, deadlines missed (> 33 ms), errors. Bounded in count and time, 127.0.0.1 only.
    On this machine the controllers share the cores with the service."""
    import multiprocessing as mp

    from clients.local_service import stop_service

    cell = ctx.cell()
    n_sessions, rate, duration = 8, 30.0, (4.0 if quick else 15.0)
    with tempfile.TemporaryDirectory() as tmpd:
        tmp = Path(tmpd)
        (tmp / "roadmaps").mkdir()
        ctx.status("load: starting the service")
        proc, url = start_local_service(tmp)
        try:
            ctx.status(f"load: {n_sessions} cell controllers at {rate:.0f} Hz for {duration:.0f} s")
            start_at = time.time() + 8.0
            with mp.get_context("spawn").Pool(n_sessions) as pool:
                jobs = [pool.apply_async(_cell_controller, (url, cell.name, i, start_at, duration, rate)) for i in range(n_sessions)]
                got = [j.get(timeout=duration + 120) for j in jobs]
        finally:
            stop_service(proc)
    allv = np.concatenate([np.asarray(lat) for lat, _ in got]) if got else np.zeros(1)
    errors = sum(e for _, e in got)
    achieved = len(allv) / duration
    return [
        Figure("p99 step latency, 8 sessions at 30 Hz", pct(allv, 99), "ms", 33.0, detail=f"{len(allv)} steps in {duration:.0f} s ({achieved:.0f} steps/s of 240 asked); 8 controller processes, service with one worker per core, all on this machine"),
        Figure("p50 step latency, 8 sessions at 30 Hz", pct(allv, 50), "ms"),
        Figure("deadlines missed (> 33 ms)", float(np.sum(allv > 33.0)), "steps", detail=f"of {len(allv)}"),
        Figure("errors", float(errors), "requests", 0.0),
        Figure("throughput", achieved, "steps/s", 240.0 * 0.95, compare=">="),
    ]
