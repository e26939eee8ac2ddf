"""A service subprocess on a free 127.0.0.1 port, for the service sections."""

from __future__ import annotations

from pathlib import Path


def start_local_service(tmp: Path, record: bool = False, workers: int = 1):  # noqa: ANN202
    """``servoplan serve`` with ``workers`` session processes (1: sessions in the HTTP
    process, the service's default), recording to ``tmp/recordings`` when ``record``."""
    from clients.local_service import free_port, start_service, wait_healthy

    port = free_port()
    proc = start_service(port, tmp / "roadmaps", tmp / "recordings" if record else None, tmp / "service.log", workers=workers)
    url = f"http://127.0.0.1:{port}"
    if not wait_healthy(url, proc):
        raise RuntimeError(f"service did not start: {(tmp / 'service.log').read_text()[-2000:]}")
    return proc, url


