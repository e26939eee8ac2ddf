"""Bench section ``rest``: one REST step end to end, against the in-process step."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from typing import Any

import numpy as np

from bench.section import BenchContext, Figure, pct, process_cpu_s, ratio, section
from bench.serving import start_local_service
from bench.transport_floor import Exchange, paired_excess, replay


@section("rest", "REST and WebSocket step end to end, one session, against the in-process step")
def bench_rest(ctx: BenchContext, quick: bool) -> list[Figure]:
    """The same episode stepped over HTTP (a real uvicorn on 127.0.0.1, recording off) and
    in-process; latency measured at the client, per step."""
    from clients.client import RemoteServo, ServoClient, _step_body
    from clients.local_service import stop_service
    from controller.mpc_servo import MpcServo
    from controller.task import ServoTask
    from service.sessions import SessionManager, answer_json
    from sim.episode import run_episode
    from sim.plant import Plant

    cell = ctx.cell()
    steps = 150 if quick else 600
    times: dict[str, list[float]] = {"local": [], "rest": [], "stream": [], "stream-health": [], "rest-rec": []}
    exchanges: list[Any] = []  # the stream episode's steps, replayed for the transport floor
    # per remote step: client-side latency minus the controller's own step time inside the
    # service (timings_ms.total_ms), i.e. everything that is not the algorithm
    overhead: dict[str, list[float]] = {"rest": [], "stream": [], "rest-rec": []}
    # CPU per step: this thread's for the in-process step, the service process's (all its
    # threads, /proc schedstat) for the remote ones; on a shared machine CPU says what a step costs
    # when wall times say mostly how busy the machine was
    cpu_ms: dict[str, float] = {}
    local_cpu: list[float] = []

    class Timed:
        def __init__(self, inner, key: str) -> None:  # noqa: ANN001
            self.inner, self.key, self.name = inner, key, "mpc"
            self.returned: float | None = None

        def reset(self) -> None:
            self.inner.reset()

        def step(self, q, features, t=0.0, features_t=None):  # noqa: ANN001, ANN201
            c0, t0 = time.thread_time(), time.perf_counter()
            gap = 0.0 if self.returned is None else t0 - self.returned
            r = self.inner.step(q, features, t, features_t)
            ms = (time.perf_counter() - t0) * 1e3
            if self.key == "local":
                local_cpu.append((time.thread_time() - c0) * 1e3)
            times[self.key].append(ms)
            inner_ms = r.timings.get("total_ms")
            if self.key in overhead and inner_ms is not None:
                overhead[self.key].append(ms - float(inner_ms))
                if self.key == "stream":
                    answer = answer_json(SessionManager.step_body(r, len(exchanges), float(r.timings.get("service_ms", 0.0))))
                    exchanges.append(Exchange(_step_body(q, features, t, features_t), answer, float(inner_ms) / 1e3, gap))
            self.returned = time.perf_counter()  # the gap to the next step is the client's own time, not this bookkeeping
            return r

    health: list[float] = []
    task = ServoTask.from_cell(cell, ctx.world())
    ctx.status("rest: in-process episode")
    run_episode(Timed(MpcServo(task), "local"), Plant.from_cell(cell, world=task.world), max_steps=steps)
    with tempfile.TemporaryDirectory() as tmpd:
        tmp = Path(tmpd)
        (tmp / "roadmaps").mkdir()
        for record, runs in ((False, (("rest", False), ("stream", True), ("stream-health", True))), (True, (("rest-rec", False),))):
            ctx.status(f"rest: starting the service ({'recording' if record else 'no recording'})")
            proc, url = start_local_service(tmp, record)
            try:
                client = ServoClient(url)
                for key, stream in runs:
                    ctx.status(f"rest: episode over {'the WebSocket stream' if stream else 'HTTP'}")
                    remote = RemoteServo(client, cell.name, stream=stream)
                    remote.reset()  # the session is created outside the CPU window
                    probe = _HealthProbe(url) if key == "stream-health" else None  # its own episode: the overheads are measured without it
                    c0, n0 = process_cpu_s(proc.pid), len(times[key])
                    run_episode(Timed(remote, key), Plant.from_cell(cell, world=task.world), max_steps=steps, reset=False)
                    cpu_ms[key] = (process_cpu_s(proc.pid) - c0) * 1e3 / max(1, len(times[key]) - n0)
                    if probe is not None:
                        health = probe.stop()
                    remote.close()
                client.close()
            finally:
                stop_service(proc)
        ctx.status("rest: the transport floor (the stream episode replayed against a bare server)")
        floor = replay(exchanges, tmp, cell.name)
    ctx.status("rest: a full garbage collection in a started service process, before and after its start-up freeze")
    gc_ms = _gc_pause()
    rest, local, stream_t, rec = times["rest"], times["local"], times["stream"], times["rest-rec"]
    o_rest, o_stream, o_rec = overhead["rest"], overhead["stream"], overhead["rest-rec"]
    nan = float("nan")
    mean_local_cpu = float(np.mean(local_cpu)) if local_cpu else nan
    cpu_note = "CPU time of the service process's threads over the episode (scheduler ns), per step, minus this thread's CPU per in-process step"
    floor_note = (f"{len(floor['stream'])} steps: the stream episode's request and answer frames and its gaps replayed against a bare ASGI app under the "
                  "service's uvicorn build that runs the controller's step on each request (bench.transport_floor); latency minus that step: sockets, "
                  "wake-ups, framing, decoding, the caches the step leaves")
    paired = "client latency minus the controller's step time inside the service (timings_ms.total_ms), per step"
    return [
        Figure("in-process step p50", pct(local, 50), "ms", detail=f"{len(local)} steps of paper-experiment, MpcServo.step called directly (the baseline)"),
        Figure("in-process step p99", pct(local, 99), "ms"),
        Figure("REST step p50", pct(rest, 50), "ms", 5.0, detail=f"{len(rest)} steps, client-side, one session, keep-alive"),
        Figure("REST step p99", pct(rest, 99), "ms", 15.0),
        Figure("REST overhead p50", pct(o_rest, 50), "ms", 1.0, detail=paired),
        Figure("REST overhead p99", pct(o_rest, 99), "ms"),
        Figure("REST / in-process p50", ratio(pct(rest, 50), pct(local, 50)), "×"),
        Figure("stream step p50", pct(stream_t, 50), "ms", detail=f"{len(stream_t)} steps over WS /v1/sessions/{{id}}/stream, same service"),
        Figure("stream step p99", pct(stream_t, 99), "ms"),
        Figure("stream overhead p50", pct(o_stream, 50), "ms", 0.3, detail=paired),
        Figure("stream / in-process p50", ratio(pct(stream_t, 50), pct(local, 50)), "×"),
        Figure("stream transport floor p50", pct(floor["stream"], 50), "ms", detail=floor_note),
        Figure("stream overhead over the floor p50", pct(paired_excess(o_stream, floor["stream"]), 50), "ms",
               detail="per step, stream overhead minus the floor of the same step: the part that is servoplan's code (service and client)"),
        Figure("REST transport floor p50", pct(floor["rest"], 50), "ms", detail="the same replay over POST, urllib3 keep-alive, as ServoClient.step"),
        Figure("REST overhead over the floor p50", pct(paired_excess(o_rest, floor["rest"]), 50), "ms",
               detail="per step, REST overhead minus the REST floor of the stream episode's step with the same index (the two episodes are the same steps)"),
        Figure("REST step p50, recording on", pct(rec, 50), "ms", detail="same, with the session recorded to .rrd"),
        Figure("REST step p99, recording on", pct(rec, 99), "ms"),
        Figure("recording adds p50", pct(o_rec, 50) - pct(o_rest, 50), "ms", 0.3, detail="REST overhead p50 with recording minus without"),
        Figure("in-process step CPU, mean", mean_local_cpu, "ms", detail="CPU time of this thread per MpcServo.step"),
        Figure("REST: service CPU per step over the in-process step", cpu_ms.get("rest", nan) - mean_local_cpu, "ms", detail=cpu_note),
        Figure("stream: service CPU per step over the in-process step", cpu_ms.get("stream", nan) - mean_local_cpu, "ms", detail=cpu_note),
        Figure("/healthz p99 while a session streams", pct(health, 99), "ms",
               detail=f"{len(health)} GET /healthz every 20 ms from another process during the stream episode: short steps run on the event loop "
               "(service.sessions.SessionManager.try_step), and other requests wait at most for one of them"),
        Figure("full garbage collection in a started service, heap not frozen", gc_ms[0], "ms",
               detail=f"gc.collect() in a fresh process after create_app and the warm-up, {gc_ms[2]:,.0f} objects tracked: the event loop's pause "
               "whenever Python's generation-2 threshold is reached, without service.heap.freeze_heap"),
        Figure("same, after the service's start-up freeze", gc_ms[1], "ms", detail="service.heap.freeze_heap, then gc.collect(): what the service pays now"),
        Figure("recording: service CPU per step it adds", cpu_ms.get("rest-rec", nan) - cpu_ms.get("rest", nan), "ms",
               detail="service CPU per REST step with recording minus without: the recorder thread's batches included"),
    ]




_GC = """
import gc, json, time
from service.app import create_app
from service.heap import freeze_heap
from service.settings import Settings
app = create_app(Settings())
app.state.sessions.warm_up()
n = len(gc.get_objects())
t0 = time.perf_counter(); gc.collect(); before = (time.perf_counter() - t0) * 1e3
freeze_heap()
t0 = time.perf_counter(); gc.collect(); after = (time.perf_counter() - t0) * 1e3
print(json.dumps([before, after, n]))
"""


def _gc_pause() -> list[float]:
    """A full collection's time [ms] in a fresh process set up as the service (``_GC``):
    unfrozen, then after ``freeze_heap``; and the objects tracked."""
    import json
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-c", _GC], capture_output=True, text=True, timeout=300)
    if r.returncode != 0:
        raise RuntimeError(f"the garbage-collection probe failed: {r.stderr[-2000:]}")
    return [float(x) for x in json.loads(r.stdout.strip().splitlines()[-1])]


_PROBE = """
import http.client, json, sys, time
host, port = sys.argv[1], int(sys.argv[2])
conn, lat = http.client.HTTPConnection(host, port, timeout=10), []
while sys.stdin.readable():
    t0 = time.perf_counter()
    conn.request("GET", "/healthz")
    conn.getresponse().read()
    lat.append((time.perf_counter() - t0) * 1e3)
    import select
    if select.select([sys.stdin], [], [], 0.02)[0]:
        break
print(json.dumps(lat))
"""


class _HealthProbe:
    """``GET /healthz`` every 20 ms from a process of its own (no GIL shared with the timed
    client) until ``stop()``, which returns the latencies [ms]."""

    def __init__(self, url: str) -> None:
        import subprocess
        import sys
        from urllib.parse import urlsplit

        u = urlsplit(url)
        self._proc = subprocess.Popen([sys.executable, "-c", _PROBE, str(u.hostname), str(u.port)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)

    def stop(self) -> list[float]:
        import json

        out, _ = self._proc.communicate("stop\n", timeout=30)
        return [float(x) for x in json.loads(out or "[]")]
