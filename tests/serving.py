"""A real uvicorn on 127.0.0.1 in a thread, for the service's integration tests."""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Iterator
from typing import Any

import uvicorn

from clients.local_service import free_port
from service.app import create_app
from service.server import config
from service.settings import Settings


@contextlib.contextmanager
def running(
    settings: Settings | None = None, recorder_factory: Any = None, port: int | None = None, uvicorn_kw: dict[str, Any] | None = None, **kw: Any,
) -> Iterator[str]:
    """``create_app(settings)`` served on 127.0.0.1 (a free port unless ``port``: a second
    server may take the port of a first); yields its URL. ``recorder_factory`` None records
    nothing, "default" records with ``service.recording``; ``uvicorn_kw`` goes to uvicorn's
    config (e.g. ``root_path``), ``kw`` to the settings."""
    settings = (settings or Settings()).with_(port=port or free_port(), **kw)
    app = create_app(settings, recorder_factory=recorder_factory)
    server = uvicorn.Server(config(app, settings.with_(host="127.0.0.1"), **(uvicorn_kw or {})))
    th = threading.Thread(target=server.run, daemon=True)
    th.start()
    url = f"http://127.0.0.1:{settings.port}"
    deadline = time.monotonic() + 20
    while not server.started:
        assert th.is_alive() and time.monotonic() < deadline, "server did not come up"
        time.sleep(0.02)
    try:
        yield url
    finally:
        server.should_exit = True
        th.join(20)
        assert not th.is_alive(), "server did not shut down"
