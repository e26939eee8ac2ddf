"""The streaming session (WS /v1/sessions/{id}/stream) against a real uvicorn on 127.0.0.1:
the same answers as REST for the same inputs, a converging episode, auth, bad frames, the
watchdog, a deleted session."""

from __future__ import annotations

import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import httpx
import pytest
from websockets.sync.client import connect

from clients.client import RemoteServo, ServiceError, ServoClient
from controller.task import ServoTask
from planner.cell import Cell, load_cell
from service.settings import Settings
from serving import running
from sim.episode import episode_ok, run_episode
from sim.plant import Plant

TOKEN = "stream-token-0123456789abcdef"


@pytest.fixture(scope="module")
def cell() -> Cell:
    return load_cell("paper-experiment")


@pytest.fixture(scope="module")
def task(cell: Cell) -> ServoTask:
    return ServoTask.from_cell(cell)


@pytest.fixture(scope="module")
def url() -> Iterator[str]:
    with running() as u:
        yield u


def _answer_key(a: dict[str, Any]) -> tuple:
    return (a["step"], a["status"], a["reason"], tuple(a["qdot"]), tuple(a["q_ref"]), a["error_px"], a["region"] and tuple(a["region"]["lo"]))


def test_stream_episode_converges_with_the_same_answers_as_rest(url: str, cell: Cell) -> None:
    """One episode over REST, recording every measurement and answer; the same
    measurements sent over a stream to a fresh session give the same answers."""
    inputs: list[tuple[np.ndarray, np.ndarray, float]] = []
    answers: list[dict[str, Any]] = []
    with ServoClient(url) as c:
        sid = c.create_session("paper-experiment", q0=cell.q0)

        class Recording(RemoteServo):
            def step(self, q: Any, features: Any, t: float = 0.0, features_t: float | None = None):  # noqa: ANN202
                inputs.append((np.array(q, dtype=float), np.array(features, dtype=float), float(t), features_t))
                ans = c.step(sid, q, features, t, features_t)
                answers.append(ans)
                from clients.client import step_result_from_json

                return step_result_from_json(ans)

            def reset(self) -> None:
                self._live = True

        res = run_episode(Recording(c, "paper-experiment"), Plant.from_cell(cell), max_steps=1200)
        summary = {k: v for k, v in res.items() if k != "history"}
        assert episode_ok(summary), summary
        assert answers[-1]["status"] == "converged"
        c.delete(sid)

        sid2 = c.create_session("paper-experiment", q0=cell.q0)
        with c.stream(sid2) as s:
            for (q, f, t, ft), rest in zip(inputs, answers, strict=True):
                got = s.step(q, f, t, ft)
                assert _answer_key(got) == _answer_key(rest)
        assert c.state(sid2)["steps"] == len(answers)
        assert c.state(sid2)["last"]["status"] == "converged"
        c.delete(sid2)


def test_remote_servo_over_the_stream_converges(url: str, cell: Cell) -> None:
    with ServoClient(url) as c:
        ctrl = RemoteServo(c, "paper-experiment", q0=cell.q0, stream=True)
        res = run_episode(ctrl, Plant.from_cell(cell), max_steps=1200)
        sid = ctrl.session_id
        assert c.state(sid)["last"]["status"] == "converged"
        ctrl.close()
    assert episode_ok({k: v for k, v in res.items() if k != "history"})


def _closed(url: str, sid: str, frame: str | bytes | None, headers: dict[str, str] | None = None) -> tuple[int, str]:
    ws_url = url.replace("http://", "ws://") + f"/v1/sessions/{sid}/stream"
    with connect(ws_url, additional_headers=headers, open_timeout=10) as ws:
        if frame is not None:
            ws.send(frame)
        with pytest.raises(Exception):  # noqa: B017 - ConnectionClosed of either kind
            ws.recv(timeout=10)
        assert ws.close_code is not None
        return ws.close_code, ws.close_reason or ""


def test_stream_refuses_a_wrong_token_with_1008(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SERVOPLAN_TOKEN", TOKEN)
    with running(Settings.from_env()) as u, ServoClient(u, token=TOKEN) as c:
        sid = c.create_session("paper-experiment")
        code, reason = _closed(u, sid, None)
        assert code == 1008 and "Authorization" in reason
        code, reason = _closed(u, sid, None, {"Authorization": "Bearer wrong"})
        assert code == 1008 and "invalid bearer token" in reason
        with c.stream(sid) as s:  # the right token streams
            cell = load_cell("paper-experiment")
            task = ServoTask.from_cell(cell)
            assert s.step(cell.q0, task.model.features(cell.q0), 0.0)["status"] == "moving"


def test_bad_frames(url: str, cell: Cell, task: ServoTask) -> None:
    with ServoClient(url) as c:
        sid = c.create_session("paper-experiment")
        assert _closed(url, sid, b"\x00\x01binary")[0] == 1007
        code, reason = _closed(url, sid, "{not json")
        assert code == 1007 and "not JSON" in reason
        code, reason = _closed(url, sid, "[1, 2, 3]")
        assert code == 1007 and "JSON object" in reason
        code, reason = _closed(url, sid, "é" * 200_000)  # 400 kB in 200,000 characters: the limit is in bytes
        assert code == 1009 and "262144" in reason, (code, reason)
        ws_url = url.replace("http://", "ws://") + f"/v1/sessions/{sid}/stream"
        with connect(ws_url, open_timeout=10) as ws:  # 10 MB: refused as it arrives (uvicorn's own limit was 16 MiB, buffered whole)
            with pytest.raises(Exception):  # noqa: B017 - the close, or the reset of a send the service stopped reading
                ws.send("x" * 10_000_000)
                ws.recv(timeout=10)
            assert ws.close_code in (1009, 1006), ws.close_code  # 1006: the reset reached the client before the close frame
        code, reason = _closed(url, sid, "[" * 2000 + "]" * 2000)  # json.loads's recursion limit: the handler died without a close
        assert code == 1007 and "nested too deep" in reason
        code, reason = _closed(url, sid, '{"q": ' + "[" * 2000 + "]" * 2000 + "}")
        assert code == 1007 and "nested too deep" in reason
        assert _closed(url, "0123456789abcdef", None)[0] == 4404
        q, f = cell.q0, task.model.features(cell.q0)
        with c.stream(sid) as s:
            with pytest.raises(ServiceError) as exc:
                s.send_raw('{"q": [1, 2], "features": [], "t": 0}')
            assert exc.value.status == 422 and "features" in exc.value.message
            with pytest.raises(ServiceError) as exc:
                s.send_raw('{"q": [0, 0, 0, 0, 0, 0], "features": [[1, 2]], "t": 0, "extra": 1}')
            assert exc.value.status == 422 and "extra: unknown field (misspelt?)" in exc.value.message  # REST's words
            frame = '{"q": [0, 0, 0, 0, 0, 0], "features": [[1, 2]], "t": 0, "extra": 1}'
            rest = httpx.post(f"{url}/v1/sessions/{sid}/step", content=frame, headers={"Content-Type": "application/json"}, timeout=10).json()
            assert {k: exc.value.body[k] for k in ("error", "message", "detail")} == rest  # the same body as REST's 422
            frame = '{"q": [0, 0, 0, 0, 0, 0], "features": [[1, 2]], "t": 0, "path": 1, "header": 2}'  # field names REST strips as prefixes
            with pytest.raises(ServiceError) as exc:
                s.send_raw(frame)
            rest = httpx.post(f"{url}/v1/sessions/{sid}/step", content=frame, headers={"Content-Type": "application/json"}, timeout=10).json()
            assert "path: unknown field" in exc.value.message and {k: exc.value.body[k] for k in ("error", "message", "detail")} == rest
            assert s.step(q, f, 1.0)["step"] == 0  # the errors left the session as it was
            with pytest.raises(ServiceError) as exc:
                s.step(q, f, 0.5)  # t decreased
            assert exc.value.status == 422 and "earlier" in exc.value.message
            assert s.step(q, f, 1.1)["step"] == 1
        assert c.state(sid)["steps"] == 2
        with c.stream(sid) as s:
            s.step(q, f, 1.2)
            c.delete(sid)
            with pytest.raises(ServiceError) as exc:
                s.step(q, f, 1.3)
            assert exc.value.status == 4410


def test_stream_watchdog_closes_an_idle_stream() -> None:
    with running(watchdog_s=0.5) as u, ServoClient(u) as c:
        sid = c.create_session("paper-experiment")
        t0 = time.monotonic()
        code, reason = _closed(u, sid, None)
        assert code == 4408 and "watchdog" in reason
        assert time.monotonic() - t0 < 5.0
