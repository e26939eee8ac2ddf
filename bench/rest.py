"""Bench section ``rest``: one REST step end to end, against the in-process step."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from bench.section import BenchContext, Figure, pct, ratio, section
from bench.serving import start_local_service


@section("rest", "REST step end to end, one session, against the in-process step")
def bench_rest(ctx: BenchContext, quick: bool) -> list[Figure]:
    """The same episode stepped over HTTP (a real uvicorn on 127.0.0.1, recording off) and
    in-process; latency measured at the client, per step."""
    from clients.client import RemoteServo, ServoClient
    from clients.local_service import stop_service
    from controller.mpc_servo import MpcServo
    from controller.task import ServoTask
    from sim.episode import run_episode
    from sim.plant import Plant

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
            proc, url = start_local_service(tmp, record)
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
        Figure("REST step p50", pct(rest, 50), "ms", 5.0, detail=f"{len(rest)} steps of paper-experiment, client-side, one session, keep-alive"),
        Figure("REST step p99", pct(rest, 99), "ms", 15.0),
        Figure("in-process step p50", pct(local, 50), "ms", detail="same episode, MpcServo.step called directly"),
        Figure("in-process step p99", pct(local, 99), "ms"),
        Figure("HTTP overhead p50", pct(rest, 50) - pct(local, 50), "ms"),
        Figure("REST / in-process p50", ratio(pct(rest, 50), pct(local, 50)), "×"),
        Figure("REST step p50, recording on", pct(rec, 50), "ms", detail="same, with the session recorded to .rrd"),
        Figure("REST step p99, recording on", pct(rec, 99), "ms"),
    ]


