"""Bench sections ``load`` and ``load-workers``: eight sessions at 30 Hz against one service.

``load`` is the service as ``servoplan serve`` starts it by default (one process: the
sessions live in the HTTP process), recording off. ``load-workers`` is the deployment
for loads beyond one core: ``--workers 2`` and every session recorded. Each runs
``N_SESSIONS × RATE × duration`` steps (15 s, 3,600 steps; ``--quick``: 4 s, 960 steps).
"""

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


N_SESSIONS, RATE = 8, 30.0


def _duration(quick: bool) -> float:
    return 4.0 if quick else 15.0


def _run_load(ctx: BenchContext, quick: bool, workers: int, record: bool) -> list[Figure]:
    """Eight cell controllers, each its own process with its own connection and simulated
    plant (as real cell controllers are), step their sessions at 30 Hz for a fixed time
    against one service; client-side latency per step, deadlines missed (> 33 ms), errors.
    Bounded in count and time, 127.0.0.1 only. On this machine the controllers share the
    cores with the service."""
    import multiprocessing as mp

    from clients.local_service import stop_service

    cell = ctx.cell()
    n_sessions, rate, duration = N_SESSIONS, RATE, _duration(quick)

    with tempfile.TemporaryDirectory() as tmpd:
        tmp = Path(tmpd)
        (tmp / "roadmaps").mkdir()
        ctx.status(f"starting the service ({workers} session process{'es' if workers > 1 else ''}, recording {'on' if record else 'off'})")
        proc, url = start_local_service(tmp, record, workers)
        try:
            ctx.status(f"{n_sessions} cell controllers at {rate:.0f} Hz for {duration:.0f} s")
            start_at = time.time() + 8.0
            with mp.get_context("spawn").Pool(n_sessions) as pool:
                jobs = [pool.apply_async(_cell_controller, (url, cell.name, i, start_at, duration, rate)) for i in range(n_sessions)]
                got = [j.get(timeout=duration + 120) for j in jobs]
                pool.close()
                pool.join()
        finally:
            stop_service(proc)
    allv = np.concatenate([np.asarray(lat) for lat, _ in got]) if got else np.zeros(1)
    errors = sum(e for _, e in got)
    achieved = len(allv) / duration
    asked = n_sessions * rate
    service = ("service: one process, sessions in the HTTP process (the default)" if workers == 1 else f"service: --workers {workers}, sessions in {workers} worker processes")
    service += f", recording {'on' if record else 'off'}"
    return [
        Figure(f"p99 step latency, {n_sessions} sessions at {rate:.0f} Hz", pct(allv, 99), "ms", 33.0,
               detail=f"{len(allv)} steps in {duration:.0f} s ({achieved:.0f} steps/s of {asked:.0f} asked); {n_sessions} controller processes; {service}; all on this machine"),
        Figure(f"p50 step latency, {n_sessions} sessions at {rate:.0f} Hz", pct(allv, 50), "ms"),
        Figure("deadlines missed (> 33 ms)", float(np.sum(allv > 33.0)), "steps", detail=f"of {len(allv)}"),
        Figure("errors", float(errors), "requests", 0.0),
        Figure("throughput", achieved, "steps/s", asked * 0.95, compare=">="),
    ]


@section("load", "Eight sessions at 30 Hz each against the default service (one process), recording off")
def bench_load(ctx: BenchContext, quick: bool) -> list[Figure]:
    """Eight sessions at 30 Hz against ``servoplan serve`` as it starts by default."""
    return _run_load(ctx, quick, workers=1, record=False)


@section("load-workers", "Eight sessions at 30 Hz each against --workers 2, recording on")
def bench_load_workers(ctx: BenchContext, quick: bool) -> list[Figure]:
    """Eight sessions at 30 Hz against ``servoplan serve --workers 2``, every session recorded."""
    return _run_load(ctx, quick, workers=2, record=True)
