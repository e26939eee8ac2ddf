"""Bench sections for the service: one REST step end to end, and eight sessions at 30 Hz."""

from __future__ import annotations

import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from clients.bench import BenchContext, Figure, _pct, _ratio, section


def _service(tmp: Path, record: bool = False):  # noqa: ANN202
    from clients.demo import free_port, start_service, wait_healthy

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
    from clients.demo import stop_service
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


@section("load", "Eight sessions at 30 Hz each, bounded load on 127.0.0.1")
def bench_load(ctx: BenchContext, quick: bool) -> list[Figure]:
    """N cell controllers (threads in this process, each with its own connection and plant)
    step their sessions at 30 Hz for a fixed time against one service process; latency per
    step at the client, deadlines missed (> 33 ms), errors. Requests are bounded in count
    and time and go to 127.0.0.1 only."""
    from clients.client import RemoteServo, ServoClient
    from clients.demo import stop_service
    from clients.plant import Plant

    cell = ctx.cell()
    n_sessions, rate, duration = 8, 30.0, (4.0 if quick else 15.0)
    period = 1.0 / rate
    lat: list[list[float]] = [[] for _ in range(n_sessions)]
    errors = [0] * n_sessions
    with tempfile.TemporaryDirectory() as tmpd:
        tmp = Path(tmpd)
        (tmp / "roadmaps").mkdir()
        ctx.status("load: starting the service")
        proc, url = _service(tmp)
        try:
            barrier = threading.Barrier(n_sessions)

            def controller(i: int) -> None:
                client = ServoClient(url)
                remote = RemoteServo(client, cell.name)
                remote.reset()
                plant = Plant.from_cell(cell, seed=i, noise_px=0.3)
                barrier.wait()
                start = time.perf_counter()
                k = 0
                while time.perf_counter() - start < duration:
                    q, f, t = plant.measure()
                    t0 = time.perf_counter()
                    try:
                        r = remote.step(q, f, t)
                        lat[i].append((time.perf_counter() - t0) * 1e3)
                        plant.apply(r.qdot, plant.dt)
                    except Exception:  # noqa: BLE001
                        errors[i] += 1
                    k += 1
                    sleep = start + k * period - time.perf_counter()
                    if sleep > 0:
                        time.sleep(sleep)
                remote.close()
                client.close()

            ctx.status(f"load: {n_sessions} sessions at {rate:.0f} Hz for {duration:.0f} s")
            threads = [threading.Thread(target=controller, args=(i,)) for i in range(n_sessions)]
            for t in threads:
                t.start()
            for t in threads:
                t.join()
        finally:
            stop_service(proc)
    allv = np.concatenate([np.asarray(x) for x in lat]) if any(lat) else np.zeros(1)
    achieved = len(allv) / duration
    return [
        Figure("p99 step latency, 8 sessions at 30 Hz", _pct(allv, 99), "ms", 33.0, detail=f"{len(allv)} steps in {duration:.0f} s ({achieved:.0f} steps/s of 240 asked), one service process"),
        Figure("p50 step latency, 8 sessions at 30 Hz", _pct(allv, 50), "ms"),
        Figure("deadlines missed (> 33 ms)", float(np.sum(allv > 33.0)), "steps", detail=f"of {len(allv)}"),
        Figure("errors", float(sum(errors)), "requests", 0.0),
        Figure("throughput", achieved, "steps/s", 240.0 * 0.95, compare=">="),
    ]
