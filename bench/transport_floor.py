"""The transport floor: what a step's exchange costs on this machine with none of servoplan's work in it.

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
``POST /floor/k``, with the *k*-th recorded answer frame after busy-spinning the *k*-th
step's ``total_ms`` on the event loop (where short steps run in the service). The client
replays the episode's gaps (busy, as the simulated cell controller computes between steps),
sends the recorded request bytes through the same client code paths (``StepStream``'s
framing, urllib3 keep-alive) and decodes each answer with orjson. Its per-step latency minus
the spin is the floor; the service's overhead minus the floor, step by step, is what our
code adds.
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


def floor_app(exchanges: list[Exchange]) -> Any:
    """The bare ASGI app of the floor server (module docstring)."""

    async def app(scope: dict[str, Any], receive: Any, send: Any) -> None:
        if scope["type"] == "lifespan":
            while True:
                msg = await receive()
                if msg["type"] == "lifespan.startup":
                    await send({"type": "lifespan.startup.complete"})
                elif msg["type"] == "lifespan.shutdown":
                    await send({"type": "lifespan.shutdown.complete"})
                    return
        if scope["type"] == "websocket":
            await receive()  # websocket.connect
            await send({"type": "websocket.accept"})
            k = 0
            while True:
                msg = await receive()
                if msg["type"] == "websocket.disconnect":
                    return
                ex = exchanges[k % len(exchanges)]
                k += 1
                _spin(ex.work_s)
                await send({"type": "websocket.send", "text": ex.answer.decode()})
        if scope["type"] == "http":
            more = True
            while more:
                msg = await receive()
                more = msg.get("more_body", False)
            path = scope["path"]
            if path == "/healthz":
                body = b'{"status":"ok"}'
            else:
                ex = exchanges[int(path.rsplit("/", 1)[-1]) % len(exchanges)]
                _spin(ex.work_s)
                body = ex.answer
            await send({"type": "http.response.start", "status": 200,
                        "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]})
            await send({"type": "http.response.body", "body": body})

    return app


def serve(port: int, exchanges_file: Path) -> None:
    """Run the floor server on 127.0.0.1:``port`` until interrupted."""
    import uvicorn

    from service.server import config
    from service.settings import Settings

    exchanges = pickle.loads(exchanges_file.read_bytes())
    uvicorn.Server(config(floor_app(exchanges), Settings(port=port))).run()


def replay(exchanges: list[Exchange], tmp: Path) -> dict[str, list[float]]:
    """The floor, per step, of the stream and of REST [ms] (module docstring)."""
    import orjson
    import urllib3

    from clients.client import StepStream
    from clients.local_service import free_port, wait_healthy

    file = tmp / "floor-exchanges.pkl"
    file.write_bytes(pickle.dumps(exchanges))
    port = free_port()
    log = open(tmp / "floor.log", "w")
    proc = subprocess.Popen([sys.executable, "-m", "bench.transport_floor", str(port), str(file)], stdout=log, stderr=subprocess.STDOUT)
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
            out["stream"].append((time.perf_counter() - t0 - ex.work_s) * 1e3)
        stream.close()
        pool = urllib3.connection_from_url(url, maxsize=1, block=False, retries=False)
        headers = {"Content-Type": "application/json"}
        for k, ex in enumerate(exchanges):
            _spin(ex.gap_s)
            t0 = time.perf_counter()
            r = pool.urlopen("POST", f"/floor/{k}", body=ex.request, headers=headers, retries=False, redirect=False, assert_same_host=False)
            orjson.loads(r.data)
            out["rest"].append((time.perf_counter() - t0 - ex.work_s) * 1e3)
        pool.close()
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
    serve(int(sys.argv[1]), Path(sys.argv[2]))
