"""The client's step transport (urllib3 keep-alive pool) and the one token check on /v1.

Real uvicorn on 127.0.0.1: a restart of the service under a kept-alive connection, a
``Connection: close`` answer, a service that accepts and never answers, threads sharing one
client, a wrong token; and the token gate under ``--root-path``, now the only check of the
token on the ``/v1`` routes.
"""

from __future__ import annotations

import contextlib
import socket
import threading
import time

import httpx
import numpy as np
import pytest

from clients.client import ServiceError, ServoClient
from clients.local_service import free_port
from controller.task import ServoTask
from planner.cell import load_cell
from service.settings import Settings
from serving import running

TOKEN = "test-token-0123456789abcdef"


def serve_on(port: int, settings: Settings | None = None, **uvicorn_kw: object) -> contextlib.AbstractContextManager[str]:
    """The service on a given 127.0.0.1 port, no recording."""
    return running(settings, port=port, uvicorn_kw=uvicorn_kw)


@pytest.fixture(scope="module")
def task() -> ServoTask:
    return ServoTask.from_cell(load_cell("paper-experiment"))


def _measurement(task: ServoTask) -> tuple[np.ndarray, np.ndarray]:
    """The cell's start q and the pixels the camera sees there."""
    q = np.asarray(load_cell("paper-experiment").q0, dtype=float)
    return q, task.model.features(q)


def test_step_reconnects_after_the_service_restarts(task: ServoTask) -> None:
    """The kept-alive connection of the first service is dead after its restart: the next step
    must reach the new service (an HTTP answer, 404 with its message: the session died with the
    old one), not fail with status 0; while nothing listens the step is status 0."""
    port = free_port()
    q, uv = _measurement(task)
    with ServoClient(f"http://127.0.0.1:{port}", timeout=30) as c:
        with serve_on(port):
            sid = c.create_session("paper-experiment")
            assert c.step(sid, q, uv, 0.0)["step"] == 0
            assert c.step(sid, q, uv, 0.1)["step"] == 1
        with pytest.raises(ServiceError) as down:
            c.step(sid, q, uv, 0.2)
        assert down.value.status == 0 and "cannot reach the servoplan service" in down.value.message
        with serve_on(port):
            with pytest.raises(ServiceError) as gone:
                c.step(sid, q, uv, 0.2)
            assert gone.value.status == 404 and sid in gone.value.message
            sid2 = c.create_session("paper-experiment")
            assert c.step(sid2, q, uv, 0.0)["step"] == 0


def test_step_reconnects_after_the_service_closes_the_connection(task: ServoTask) -> None:
    """A 413 answer carries ``Connection: close`` (service.app.BodyLimit): the error is the
    service's message, and the next step goes over a new connection."""
    q, uv = _measurement(task)
    with serve_on(free_port(), Settings(body_limit=2048)) as u, ServoClient(u) as c:
        sid = c.create_session("paper-experiment")
        assert c.step(sid, q, uv, 0.0)["step"] == 0
        with pytest.raises(ServiceError) as big:
            c.step(sid, np.full(300, 0.123456789), uv, 0.1)
        assert big.value.status == 413 and big.value.code == "too_large" and "2048 bytes" in big.value.message
        for i in range(3):
            assert c.step(sid, q, uv, 0.1 + i)["step"] == 1 + i


def test_step_errors_keep_their_meaning(task: ServoTask) -> None:
    """Wrong token: 401 with the service's message; a non-finite q or t: ValueError before
    anything is sent (the session's step count does not move); a bad field: 422 naming it."""
    q, uv = _measurement(task)
    with serve_on(free_port(), Settings(token=TOKEN)) as u, ServoClient(u, token=TOKEN) as c:
        sid = c.create_session("paper-experiment")
        with ServoClient(u, token="wrong") as bad, pytest.raises(ServiceError) as exc:
            bad.step(sid, q, uv, 0.0)
        assert exc.value.status == 401 and exc.value.message == "invalid bearer token"
        for qq, t in ((np.full_like(q, np.nan), 0.0), (q, float("inf"))):
            with pytest.raises(ValueError, match="not JSON compliant"):
                c.step(sid, qq, uv, t)
        assert c.state(sid)["steps"] == 0
        with pytest.raises(ServiceError) as short:
            c.step(sid, q[:-1], uv, 0.0)
        assert short.value.status == 422 and "q" in short.value.message
        lost = uv.copy()
        lost[1] = np.nan
        assert c.step(sid, q, lost, 0.0)["step"] == 0
        with pytest.raises(ServiceError) as unknown:
            c.step("no-such-session", q, uv, 0.0)
        assert unknown.value.status == 404


def test_step_times_out_with_status_0(task: ServoTask) -> None:
    """A service that accepts the connection and never answers: ServiceError(0) after the timeout."""
    q, uv = _measurement(task)
    with socket.socket() as srv:
        srv.bind(("127.0.0.1", 0))
        srv.listen(1)
        port = srv.getsockname()[1]
        with ServoClient(f"http://127.0.0.1:{port}", timeout=0.3) as c:
            t0 = time.monotonic()
            with pytest.raises(ServiceError) as exc:
                c.step("abc", q, uv, 0.0)
            assert exc.value.status == 0 and "timed out" in exc.value.message.lower()
            assert time.monotonic() - t0 < 10


def test_threads_share_one_client(task: ServoTask) -> None:
    """Four threads step their own sessions through one ServoClient: every answer is its own
    session's next step."""
    q, uv = _measurement(task)
    errors: list[BaseException] = []
    with serve_on(free_port()) as u, ServoClient(u) as c:
        sids = [c.create_session("paper-experiment") for _ in range(4)]

        def run(sid: str) -> None:
            try:
                for i in range(6):
                    assert c.step(sid, q, uv, 0.1 * i)["step"] == i
            except BaseException as exc:  # noqa: BLE001
                errors.append(exc)

        ths = [threading.Thread(target=run, args=(s,)) for s in sids]
        for th in ths:
            th.start()
        for th in ths:
            th.join(60)
        assert not errors, errors
        assert [c.state(s)["steps"] for s in sids] == [6] * 4


def test_token_gate_under_a_root_path() -> None:
    """The /v1 routes rely on TokenGate alone: under uvicorn's ``--root-path`` the scope's path
    carries the prefix, and the gate must still see a /v1 path."""
    with serve_on(free_port(), Settings(token=TOKEN), root_path="/api") as u:
        for path in ("/v1/roadmaps", "/v1/sessions/x", "/v1"):
            r = httpx.get(u + path, timeout=10)
            assert r.status_code == 401, (path, r.status_code, r.text)
        r = httpx.get(u + "/v1/roadmaps", headers={"Authorization": f"Bearer {TOKEN}"}, timeout=10)
        assert r.status_code == 200 and r.json()["roadmaps"] == []
