"""Bench sections for the service: one REST step end to end, and eight sessions at 30 Hz."""

from __future__ import annotations

import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from clients.bench import BenchContext, Figure, _pct, _ratio, section


def _service(tmp: Path, record: bool = False):  # noqa: ANN202
    from clients.local_service import free_port, start_service, wait_healthy

    port = free_port()
    proc = start_service(port, tmp / "roadmaps", tmp / "recordings" if record else None, tmp / "service.log")
    url = f"http://127.0.0.1:{port}"
    if not wait_healthy(url, proc):
        raise RuntimeError(f"service did not start: {(tmp / 'service.log').read_text()[-2000:]}")
    return proc, url


@section("rest", "REST step end to end, one session, against the in-process step")
def bench_rest(ctx: BenchContext, quick: bool) -> list[Figure]:
    """The same episode stepped over HTTP (a real uvicorn on 127.0.0.1, recording off) and
    in-process; latency measured at the client, per step."""
    from clients.client import RemoteServo, ServoClient
    from clients.local_service import stop_service
    from clients.plant import Plant
    from clients.sim import run_episode
    from controller.mpc_servo import MpcServo
    from controller.task import ServoTask

    cell = ctx.cell()
    steps = 150 if quick else 600
    times: dict[str, list[float]] = {"rest": [], "local": [], "rest-rec": []}

    class Timed:
        def __init__(self, inner, key: str) -> None:  # noqa: ANN001
            self.inner, self.key, self.name = inner, key, "mpc"

        def reset(self) -> None:
            self.inner.reset()

        def step(self, q, features, t=0.0):  # noqa: ANN001, ANN201
            t0 = time.perf_counter()
            r = self.inner.step(q, features, t)
            times[self.key].append((time.perf_counter() - t0) * 1e3)
            return r

    task = ServoTask.from_cell(cell, ctx.world())
    ctx.status("rest: in-process episode")
    run_episode(Timed(MpcServo(task), "local"), Plant.from_cell(cell, world=task.world), max_steps=steps)
    with tempfile.TemporaryDirectory() as tmpd:
        tmp = Path(tmpd)
        (tmp / "roadmaps").mkdir()
        for key, record in (("rest", False), ("rest-rec", True)):
            ctx.status(f"rest: starting the service ({'recording' if record else 'no recording'})")
            proc, url = _service(tmp, record)
            try:
                client = ServoClient(url)
                ctx.status("rest: episode over HTTP")
                remote = RemoteServo(client, cell.name)
                run_episode(Timed(remote, key), Plant.from_cell(cell, world=task.world), max_steps=steps)
                remote.close()
                client.close()
            finally:
                stop_service(proc)
    rest, local, rec = times["rest"], times["local"], times["rest-rec"]
    return [
        Figure("REST step p50", _pct(rest, 50), "ms", 5.0, detail=f"{len(rest)} steps of paper-experiment, client-side, one session, keep-alive"),
        Figure("REST step p99", _pct(rest, 99), "ms", 15.0),
        Figure("in-process step p50", _pct(local, 50), "ms", detail="same episode, MpcServo.step called directly"),
        Figure("in-process step p99", _pct(local, 99), "ms"),
        Figure("HTTP overhead p50", _pct(rest, 50) - _pct(local, 50), "ms"),
        Figure("REST / in-process p50", _ratio(_pct(rest, 50), _pct(local, 50)), "×"),
        Figure("REST step p50, recording on", _pct(rec, 50), "ms", detail="same, with the session recorded to .rrd"),
        Figure("REST step p99, recording on", _pct(rec, 99), "ms"),
    ]


def _cell_controller(url: str, cell_name: str, seed: int, start_at: float, duration: float, rate: float) -> tuple[list[float], int]:
    """One simulated cell controller in its own process: step a session at ``rate`` Hz
    from ``start_at`` (wall clock) for ``duration`` s; client-side latencies in ms."""
    from clients.client import RemoteServo, ServoClient
    from clients.plant import Plant
    from planner.cell import load_cell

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
        proc, url = _service(tmp)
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
        Figure("p99 step latency, 8 sessions at 30 Hz", _pct(allv, 99), "ms", 33.0, detail=f"{len(allv)} steps in {duration:.0f} s ({achieved:.0f} steps/s of 240 asked); 8 controller processes, service with one worker per core, all on this machine"),
        Figure("p50 step latency, 8 sessions at 30 Hz", _pct(allv, 50), "ms"),
        Figure("deadlines missed (> 33 ms)", float(np.sum(allv > 33.0)), "steps", detail=f"of {len(allv)}"),
        Figure("errors", float(errors), "requests", 0.0),
        Figure("throughput", achieved, "steps/s", 240.0 * 0.95, compare=">="),
    ]
