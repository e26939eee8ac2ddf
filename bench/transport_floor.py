"""The transport floor: what a step's exchange costs on this machine with none of the service's work in it.

The ``rest`` section's overheads are a client's latency per step minus the controller's
step time inside the service (``timings_ms.total_ms``). Part of that is ours (decoding and
checking the request, the session's bookkeeping, building and encoding the answer, the
client library's decoding) and part is the machine's: the loopback sockets, two process
wake-ups per exchange, uvicorn's protocol, the event loop. On a small virtual machine the
wake-ups alone cost a few tenths of a millisecond when each process has been idle for a
millisecond or two, which is the pattern of a servo episode; a ping-pong of the same frames
with no pause costs a fraction of that.

``replay`` measures that floor on the episode's own pattern. A server of the same build as
``servoplan serve`` (``service.server.config``: the same uvicorn protocols, uvloop, no
deflate) but a bare ASGI app answers the *k*-th request, over the WebSocket or
``POST /floor/k``, with the *k*-th recorded answer frame after running the controller's
step on the request's q, features and t on the event loop (where short steps run in the
service): the real step, not a spin, because a millisecond of the MPC leaves the caches
cold for the transport's code, and that is part of the machine's cost. The client replays
the episode's gaps (busy, as the simulated cell controller computes between steps), sends
the recorded request bytes through the same client code paths (``StepStream``'s framing,
urllib3 keep-alive) and decodes each answer with orjson. Its per-step latency minus the
server's step is the floor; the service's overhead minus the floor, step by step, is what
our code adds: the session's bookkeeping, building and encoding the answer, the client
library's conversion.
"""

from __future__ import annotations

import pickle
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np


@dataclass
class Exchange:
    """One recorded step: the request and answer bytes, the controller's step time inside the
    service [s] and the client's time between the previous answer and this request [s]."""

    request: bytes
    answer: bytes
    work_s: float
    gap_s: float


def _spin(seconds: float) -> None:
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        pass


class _Work:
    """The floor server's stand-in for a step: with a cell, the real controller's step on the
    request's q, features and t (a fresh servo per replay, so it follows the episode and
    leaves the same footprint in the caches as the service's step); without one, a spin of
    the recorded step time. Keeps each one's duration [ms] per transport."""

    def __init__(self, exchanges: list[Exchange], cell_name: str | None) -> None:
        self.exchanges = exchanges
        self.cell_name = cell_name
        self.servo: Any = None
        self.times: dict[str, list[float]] = {"stream": [], "rest": []}

    def restart(self) -> None:
        if self.cell_name is None:
            return
        from controller.mpc import MpcSettings
        from controller.mpc_servo import MpcServo
        from controller.task import ServoTask
        from planner.cell import load_cell
        from planner.dcc import Dcc
        from planner.regions import Regions

        task = ServoTask.from_cell(load_cell(self.cell_name))
        self.servo = MpcServo(task, Regions(Dcc(task.world), None), MpcSettings.from_task(task))

    def run(self, k: int, request: bytes, transport: str) -> bytes:
        import orjson

        ex = self.exchanges[k % len(self.exchanges)]
        t0 = time.perf_counter()
        if self.servo is None:
            _spin(ex.work_s)
        else:
            msg = orjson.loads(request)
            feats = np.array([[np.nan, np.nan] if f is None else f for f in msg["features"]], dtype=float)
            self.servo.step(np.asarray(msg["q"], dtype=float), feats, float(msg["t"]), msg.get("features_t"))
        self.times[transport].append((time.perf_counter() - t0) * 1e3)
        return ex.answer


def floor_app(exchanges: list[Exchange], cell_name: str | None = None) -> Any:
    """The bare ASGI app of the floor server (module docstring); ``GET /floor/times``: the
    durations of its stand-in steps so far [ms], per transport; ``POST /floor/restart``: a
    fresh servo for a REST replay (a WebSocket connection gets one as it opens)."""
    import orjson

    work = _Work(exchanges, cell_name)

    async def app(scope: dict[str, Any], receive: Any, send: Any) -> None:
        if scope["type"] == "lifespan":
            while True:
                msg = await receive()
                if msg["type"] == "lifespan.startup":
                    work.restart()  # imports and numba's links before the first request
                    await send({"type": "lifespan.startup.complete"})
                elif msg["type"] == "lifespan.shutdown":
                    await send({"type": "lifespan.shutdown.complete"})
                    return
        if scope["type"] == "websocket":
            await receive()  # websocket.connect
            work.restart()
            await send({"type": "websocket.accept"})
            k = 0
            while True:
                msg = await receive()
                if msg["type"] == "websocket.disconnect":
                    return
                answer = work.run(k, msg["text"].encode(), "stream")
                k += 1
                await send({"type": "websocket.send", "text": answer.decode()})
        if scope["type"] == "http":
            chunks: list[bytes] = []
            more = True
            while more:
                msg = await receive()
                chunks.append(msg.get("body", b""))
                more = msg.get("more_body", False)
            path = scope["path"]
            if path == "/healthz":
                body = b'{"status":"ok"}'
            elif path == "/floor/times":
                body = orjson.dumps(work.times)
            elif path == "/floor/restart":
                work.restart()
                body = b"{}"
            else:
                body = work.run(int(path.rsplit("/", 1)[-1]), b"".join(chunks), "rest")
            await send({"type": "http.response.start", "status": 200,
                        "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]})
            await send({"type": "http.response.body", "body": body})

    return app


def serve(port: int, exchanges_file: Path, cell_name: str | None = None) -> None:
    """Run the floor server on 127.0.0.1:``port`` until interrupted."""
    import uvicorn

    from service.server import config
    from service.settings import Settings

    exchanges = pickle.loads(exchanges_file.read_bytes())
    uvicorn.Server(config(floor_app(exchanges, cell_name), Settings(port=port))).run()


def replay(exchanges: list[Exchange], tmp: Path, cell_name: str | None = None) -> dict[str, list[float]]:
    """The floor, per step, of the stream and of REST [ms] (module docstring): with
    ``cell_name``, the server runs the real step on each request and its duration is
    subtracted; without, it spins the recorded step time."""
    import orjson
    import urllib3

    from clients.client import StepStream
    from clients.local_service import free_port, wait_healthy

    file = tmp / "floor-exchanges.pkl"
    file.write_bytes(pickle.dumps(exchanges))
    port = free_port()
    log = open(tmp / "floor.log", "w")
    proc = subprocess.Popen([sys.executable, "-m", "bench.transport_floor", str(port), str(file), *([cell_name] if cell_name else [])],
                            stdout=log, stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    out: dict[str, list[float]] = {"stream": [], "rest": []}
    try:
        if not wait_healthy(url, proc, timeout=60):
            raise RuntimeError(f"the transport-floor server did not start: {(tmp / 'floor.log').read_text()[-2000:]}")
        stream = StepStream(url, "floor")
        for ex in exchanges:
            _spin(ex.gap_s)
            t0 = time.perf_counter()
            stream.send_raw(ex.request.decode())
            out["stream"].append((time.perf_counter() - t0) * 1e3)
        stream.close()
        pool = urllib3.connection_from_url(url, maxsize=1, block=False, retries=False)
        headers = {"Content-Type": "application/json"}
        pool.urlopen("POST", "/floor/restart", body=b"{}", headers=headers, retries=False)  # a fresh servo, before the timed requests
        for k, ex in enumerate(exchanges):
            _spin(ex.gap_s)
            t0 = time.perf_counter()
            r = pool.urlopen("POST", f"/floor/{k}", body=ex.request, headers=headers, retries=False, redirect=False, assert_same_host=False)
            orjson.loads(r.data)
            out["rest"].append((time.perf_counter() - t0) * 1e3)
        worked = orjson.loads(pool.urlopen("GET", "/floor/times", retries=False).data)
        pool.close()
        for key in out:  # latency minus the stand-in step's own duration, step by step
            out[key] = [lat - w for lat, w in zip(out[key], worked[key])]
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        log.close()
    return out


def paired_excess(overhead: list[float], floor: list[float]) -> np.ndarray:
    """Step by step, the overhead above the floor [ms] (the shorter list's length)."""
    n = min(len(overhead), len(floor))
    return np.asarray(overhead[:n], dtype=float) - np.asarray(floor[:n], dtype=float)


if __name__ == "__main__":
    serve(int(sys.argv[1]), Path(sys.argv[2]), sys.argv[3] if len(sys.argv) > 3 else None)
