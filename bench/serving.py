"""A service subprocess on a free 127.0.0.1 port, for the service sections."""

from __future__ import annotations

import subprocess
from pathlib import Path

STARTUP_S = 240.0  # imports and the bundled cells: seconds on a quiet machine, minutes on a saturated one


def start_local_service(tmp: Path, record: bool = False, workers: int = 1, env: dict[str, str] | None = None) -> tuple[subprocess.Popen, str]:
    """``servoplan serve`` on a free loopback port with ``tmp/roadmaps``, ``workers``
    session processes (1: sessions in the HTTP process, the service's default), recording
    to ``tmp/recordings`` when ``record``; returns the process and its URL once healthy."""
    from clients.local_service import free_port, start_service, stop_service, wait_healthy

    port = free_port()
    log = tmp / f"service-{port}.log"
    proc = start_service(port, tmp / "roadmaps", tmp / "recordings" if record else None, log, workers=workers, env=env)
    url = f"http://127.0.0.1:{port}"
    if not wait_healthy(url, proc, timeout=STARTUP_S):
        stop_service(proc)  # not left behind (the section's isolation check)
        raise RuntimeError(f"service did not start: {log.read_text()[-2000:]}")
    return proc, url


def tree_cpu_s(pid: int) -> float:
    """CPU seconds of process ``pid`` and its live descendants (``--workers N``: the worker
    processes), each by ``bench.section.process_cpu_s``; children from ``/proc/<pid>/task/*/children``."""
    from bench.section import process_cpu_s

    total, todo, seen = 0.0, [pid], set()
    while todo:
        p = todo.pop()
        if p in seen:
            continue
        seen.add(p)
        total += process_cpu_s(p)
        for task in Path(f"/proc/{p}/task").glob("*/children"):
            try:
                todo += [int(c) for c in task.read_text().split()]
            except (OSError, ValueError):
                continue
    return total
