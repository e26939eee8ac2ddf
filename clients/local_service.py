"""A servoplan service on this machine: start it on a free 127.0.0.1 port, wait for it, stop it
(for the demo, the benchmark and the tests)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def start_service(port: int, roadmaps: Path, recordings: Path | None, log: Path, workers: int | None = None, env: dict[str, str] | None = None) -> subprocess.Popen:
    """``servoplan serve`` on 127.0.0.1:``port``; ``workers`` None: the service's default;
    ``env`` adds to (or overrides) the inherited environment."""
    exe = Path(sys.executable).parent / "servoplan"
    cmd = [str(exe), "serve", "--host", "127.0.0.1", "--port", str(port), "--roadmaps", str(roadmaps)]
    if recordings is not None:
        cmd += ["--recordings", str(recordings)]
    if workers is not None:
        cmd += ["--workers", str(workers)]
    full = {k: v for k, v in os.environ.items() if k not in ("SERVOPLAN_TOKEN", "SERVOPLAN_RECORDINGS")} | (env or {})
    return subprocess.Popen(cmd, stdout=open(log, "w"), stderr=subprocess.STDOUT, start_new_session=True, env=full)


def stop_service(proc: subprocess.Popen) -> None:
    if proc.poll() is not None:
        return
    os.killpg(proc.pid, signal.SIGINT)
    try:
        proc.wait(timeout=15)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()


def wait_healthy(url: str, proc: subprocess.Popen, timeout: float = 90.0) -> bool:
    import httpx

    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if proc.poll() is not None:
            return False
        try:
            if httpx.get(f"{url}/healthz", timeout=1.0).status_code == 200:
                return True
        except httpx.HTTPError:
            pass
        time.sleep(0.25)
    return False
