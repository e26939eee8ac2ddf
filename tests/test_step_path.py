"""The step's fast path: ``service.step_wire.plain_step`` against pydantic's validation (the
independent truth), ``SessionManager.try_step`` (a step on the event loop only when it is
short and cannot wait), ``service.step_lane.StepLane`` (plainly valid REST steps answered
without FastAPI, everything else handed on), and the watchdog and other requests while a
session streams back to back (real uvicorn on 127.0.0.1)."""

from __future__ import annotations

import asyncio
import json
import math
import time
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from clients.client import ServoClient, _step_body
from controller.task import ServoTask
from planner.cell import load_cell
from service.admission import Pools
from service.app import create_app
from service.schemas import StepRequest
from service.sessions import INLINE_MAX_MS
from service.settings import Settings
from service.step_lane import StepLane
from service.step_wire import plain_step
from serving import running

CELL = load_cell("paper-experiment")
TASK = ServoTask.from_cell(CELL)


def _truth(raw: bytes) -> StepRequest | None:
    """What the ordinary path makes of ``raw``: ``json.loads`` then pydantic (None: refused)."""
    try:
        data = json.loads(raw)
        return StepRequest.model_validate(data) if isinstance(data, dict) else None
    except (ValueError, ValidationError):
        return None


def _same(fast: StepRequest, truth: StepRequest) -> None:
    assert fast.model_dump() == truth.model_dump()
    assert all(type(x) is float for x in fast.q) and type(fast.t) is float
    assert all(f is None or all(type(x) is float for x in f) for f in fast.features)


def _measurement(q: np.ndarray) -> np.ndarray:
    return TASK.model.features(q)


_numbers = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True), st.integers(min_value=-(2**70), max_value=2**70), st.booleans(),
    st.sampled_from([0, -0.0, 9e9, -9e9, 9.000000001e9, 1e18, -1e18, 2**63, 2**64 - 1, 1e308]), st.text(max_size=3), st.none(),
)
_pixel = st.one_of(st.none(), st.lists(_numbers, min_size=0, max_size=3), _numbers)
_step_like = st.fixed_dictionaries(
    {},
    optional={
        "q": st.one_of(st.lists(_numbers, min_size=0, max_size=9), _numbers),
        "features": st.one_of(st.lists(_pixel, min_size=0, max_size=12), _numbers),
        "t": _numbers,
        "features_t": st.one_of(st.none(), _numbers),
        "extra": _numbers,
    },
)


@settings(max_examples=300, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(_step_like)
def test_plain_step_accepts_nothing_pydantic_refuses(doc: dict[str, Any]) -> None:
    """Random near-step documents (NaN and Infinity literals, integers beyond 64 bits, bools,
    strings, wrong sizes, extra keys): whatever ``plain_step`` accepts, pydantic accepts
    with the same values; the rest goes the ordinary way."""
    raw = json.dumps(doc, allow_nan=True).encode()
    fast = plain_step(raw)
    if fast is not None:
        truth = _truth(raw)
        assert truth is not None, raw
        _same(fast, truth)


@pytest.mark.parametrize("raw", [
    b'{"q": [1, 2, 3, 4, 5, 6], "features": [[1, 2], null], "t": 0}',
    b'{"q": [12345678901234567890123, 0], "features": [[1, 2]], "t": 0}',  # json.loads keeps the int, orjson makes it a float
    b'{"q": [18446744073709551615], "features": [[1, 2]], "t": 0}',
    b'{"q": [1e400], "features": [[1, 2]], "t": 0}',
    b'{"q": [NaN], "features": [[1, 2]], "t": 0}',
    b'{"q": [0.5], "features": [[1, 2]], "t": 9e9}',
    b'{"q": [0.5], "features": [[1, 2]], "t": 9.0000001e9}',
    b'{"q": [0.5], "features": [[1, 2]], "t": 1, "t": 2}',
    b'{"q": [true], "features": [[1, 2]], "t": 0}',
    b'{"q": [0.5], "features": [[1, 2, 3]], "t": 0}',
    b'{"q": [0.5], "features": [], "t": 0}',
    b'{"q": [0.5], "features": [[1, 2]]}',
    b'{"q": [0.5], "features": [[1, 2]], "t": 0, "x": null}',
    b'\xef\xbb\xbf{"q": [0.5], "features": [[1, 2]], "t": 0}',
    b'[{"q": [0.5], "features": [[1, 2]], "t": 0}]',
    b'{"q": [0.5], "features": [[1, 2]], "t": 1, "features_t": 0.95}',
    b'{"q": [0.5], "features": [[1, 2]], "t": 1, "features_t": 1.5}',  # captured after t: pydantic refuses
    b'{"q": [0.5], "features": [[1, 2]], "t": 1, "features_t": null}',
    b'{"q": [0.5], "features": [[1, 2]], "t": 1, "features_t": NaN}',
    b'{"q": [0.5], "features": [[1, 2]], "t": 1, "features_t": true}',
    b'{"q": [0.5], "features": [[1, 2]], "features_t": 0.5, "x": 1}',
])
def test_plain_step_on_the_edges(raw: bytes) -> None:
    fast, truth = plain_step(raw), _truth(raw)
    if fast is not None:
        assert truth is not None
        _same(fast, truth)


def test_plain_step_takes_every_frame_the_client_sends() -> None:
    """The fast path is the common path: the client's own step frames, with lost points, are all plain."""
    rng = np.random.default_rng(0)
    for k in range(50):
        q = CELL.q0 + rng.normal(0, 0.05, CELL.q0.shape)
        f = _measurement(q)
        f[rng.random(len(f)) < 0.2] = np.nan
        raw = _step_body(q, f, 0.1 * k, 0.1 * k - 0.04 if k % 2 else None)
        fast = plain_step(raw)
        assert fast is not None, raw
        _same(fast, _truth(raw))  # type: ignore[arg-type]


def _listed(x: Any) -> Any:
    """The answer body with every array as nested lists of Python floats, non-finite ones None:
    what the service sent before its arrays went to orjson as they are."""
    if isinstance(x, np.ndarray):
        return np.where(np.isfinite(x), x, None).tolist()
    if isinstance(x, dict):
        return {k: _listed(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_listed(v) for v in x]
    return x


_FLOATS = st.floats(allow_nan=True, allow_infinity=True, width=64)


@settings(max_examples=150, deadline=None)
@given(
    st.integers(1, 7), st.integers(1, 12), st.integers(0, 3), st.data(),
)
def test_the_answer_bytes_are_the_lists_of_floats_they_stand_for(dof: int, points: int, boxes: int, data: st.DataObject) -> None:
    """``answer_json`` writes the body's arrays with orjson's numpy support: the bytes are those
    of the same body with lists of Python floats (``pydantic_core.to_json``, the encoder before),
    and ``json.loads`` reads back every finite value exactly (its sign too) and null for the rest."""
    import pydantic_core

    from controller.step import StepResult
    from service.sessions import SessionManager, answer_json

    def arr(*shape: int) -> np.ndarray:
        return np.array(data.draw(st.lists(_FLOATS, min_size=int(np.prod(shape)), max_size=int(np.prod(shape)))), dtype=float).reshape(shape)

    h = data.draw(st.integers(1, 4))
    r = StepResult(
        qdot=arr(dof), q_ref=arr(dof), status=data.draw(st.sampled_from(["moving", "recovering", "stopped", "converged"])),
        reason="", error_px=data.draw(_FLOATS), region=(arr(dof), arr(dof)), region_source="dcc",
        prediction_q=arr(h, dof)[:, ::-1], prediction_uv=arr(h, points, 2), certified_fraction=data.draw(st.floats(0, 1)),
        timings={"total_ms": 1.0, "solve_free_ms": data.draw(_FLOATS)}, extra={"detail": "d"},
        boxes=(arr(boxes, dof), arr(boxes, dof)) if boxes else None, valid_until=data.draw(st.floats(0, 1e3)), q_start=arr(dof).T,
    )
    body = SessionManager.step_body(r, 3, 0.5)
    raw = answer_json(body)
    reference = _listed(body)
    assert raw == pydantic_core.to_json(reference)
    back = json.loads(raw)
    assert back == reference
    for got, want in zip(back["qdot"], r.qdot):
        assert (got is None) == (not np.isfinite(want)) and (got is None or np.copysign(1.0, got) == np.copysign(1.0, want))


def _without_timings(a: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in a.items() if k != "timings_ms"}


def test_try_step_runs_short_steps_and_declines_the_rest() -> None:
    """``try_step`` answers exactly as ``step`` (a twin session stepped the ordinary way) once
    the session has a short step behind it; it declines (None, the session unchanged) the
    first step, a step while the session's lock is held, and one that would halt the session."""
    app = create_app(Settings(watchdog_s=30.0), recorder_factory=None)
    manager = app.state.sessions
    from service.schemas import SessionCreate

    a, b = (manager.create(SessionCreate(cell="paper-experiment")) for _ in range(2))
    q = CELL.q0.copy()

    def req(t: float) -> StepRequest:
        return StepRequest(q=q.tolist(), features=[list(p) for p in _measurement(q)], t=t)

    assert manager.try_step(a.id, req(0.0)) is None and a.steps == 0  # never stepped: no cost known yet
    for k in range(2):  # in a thread: the first steps of a session cost more (its caches), then steps are short
        first = [manager.step(s.id, req(0.1 * k)) for s in (a, b)]
        assert _without_timings(first[0]) == _without_timings(first[1])
    inline = 0
    for k in range(2, 12):
        got = manager.try_step(a.id, req(0.1 * k))
        if got is None:  # declined only for the cost of the step before
            assert a.step_cpu_ms > INLINE_MAX_MS, f"step {k} declined after a step of {a.step_cpu_ms:.2f} ms CPU"
            got = manager.step(a.id, req(0.1 * k))
        else:
            inline += 1
        assert _without_timings(got) == _without_timings(manager.step(b.id, req(0.1 * k)))
    assert inline >= 5, f"{inline} of 10 steps on the caller's thread"
    with a.lock:  # a delete or the watchdog's sweep holds it
        assert manager.try_step(a.id, req(2.0)) is None
    assert a.steps == 12 and a.last_t == pytest.approx(1.1)
    a.last_activity -= 31.0  # as if 31 s had passed: the watchdog is due, and halting closes the recording (too long for the loop)
    assert manager.try_step(a.id, req(2.0)) is None and a.state == "active"
    assert manager.step(a.id, req(2.0))["reason"] == "halted"
    manager.close_all()


def test_a_cheap_stop_does_not_put_the_next_solve_on_the_loop() -> None:
    """The loop's estimate of a session's next step is what its last MPC step cost: a stop
    before the solve (here: no feature tracked) costs a fraction of it and may raise the
    estimate, never lower it, so the full solve after it is not run on the event loop
    unless a solve has been seen to be short; a short solve lowers it again."""
    app = create_app(Settings(watchdog_s=30.0), recorder_factory=None)
    manager = app.state.sessions
    from service.schemas import SessionCreate

    a = manager.create(SessionCreate(cell="paper-experiment"))
    q = CELL.q0.copy()

    def req(t: float, lost: bool = False) -> StepRequest:
        return StepRequest(q=q.tolist(), features=[None if lost else list(p) for p in _measurement(q)], t=t)

    for k in range(2):
        assert "solve_free_ms" in manager.step(a.id, req(0.1 * k))["timings_ms"]
    slow = INLINE_MAX_MS + 5.0
    a.solve_cpu_ms = a.step_cpu_ms = slow  # as if that solve had taken 15 ms of CPU (a long horizon on a loaded machine)
    stop = manager.step(a.id, req(0.2, lost=True))  # in a thread, its CPU measured: a fraction of a millisecond
    assert stop["reason"] == "lost_features" and "solve_free_ms" not in stop["timings_ms"]
    assert a.step_cpu_ms == slow
    assert manager.try_step(a.id, req(0.3)) is None and a.steps == 3  # the solve after the stop is declined, not run on the loop
    moved = manager.step(a.id, req(0.3))  # in a thread: a solve, its CPU measured
    assert "solve_free_ms" in moved["timings_ms"] and a.step_cpu_ms == a.solve_cpu_ms != slow  # the solve sets the estimate
    a.solve_cpu_ms = a.step_cpu_ms = 0.5  # as if that solve had taken 0.5 ms of CPU
    a.step_cpu_ms = math.inf  # and then a stop took longer than INLINE_MAX_MS of wall time on the loop
    stop = manager.step(a.id, req(0.4, lost=True))  # in a thread, measured: cheap
    assert "solve_free_ms" not in stop["timings_ms"] and a.step_cpu_ms == 0.5  # back to the last solve's cost, not inf for ever
    assert manager.try_step(a.id, req(0.5)) is not None  # and the loop takes the session's steps again
    manager.close_all()


def test_step_lane_answers_plain_steps_and_hands_on_the_rest() -> None:
    """The lane answers a plain step itself (the app below it never sees it) with the
    session's answer; a step with another Content-Type, or one that is not plainly valid,
    reaches the app with its body intact."""
    app = create_app(Settings(), recorder_factory=None)
    manager = app.state.sessions
    from service.schemas import SessionCreate

    sid = manager.create(SessionCreate(cell="paper-experiment")).id
    q = CELL.q0.copy()
    body = _step_body(q, _measurement(q), 0.0)
    seen: list[bytes] = []
    rejected: list[int] = []

    async def below(scope: Any, receive: Any, send: Any) -> None:
        msg = await receive()
        seen.append(msg["body"])
        await send({"type": "http.response.start", "status": 299, "headers": []})
        await send({"type": "http.response.body", "body": b"app"})

    async def post(raw: bytes, content_type: bytes = b"application/json", path: str = f"/v1/sessions/{sid}/step") -> tuple[int, bytes]:
        app.state.pools = Pools(4)
        lane = StepLane(below, app.state, rejected.append)
        scope = {"type": "http", "method": "POST", "path": path, "root_path": "", "headers": [(b"content-type", content_type)]}
        sent: list[dict[str, Any]] = []

        async def receive() -> dict[str, Any]:
            return {"type": "http.request", "body": raw, "more_body": False}

        async def send(msg: dict[str, Any]) -> None:
            sent.append(msg)

        await lane(scope, receive, send)
        return sent[0]["status"], b"".join(m.get("body", b"") for m in sent[1:])

    status, out = asyncio.run(post(body))
    assert status == 200 and not seen and json.loads(out)["step"] == 0
    assert asyncio.run(post(body, b"application/json; charset=utf-8")) == (299, b"app") and seen == [body]
    bad = body.replace(b'"t":0.0', b'"t":NaN')
    assert asyncio.run(post(bad)) == (299, b"app") and seen[-1] == bad
    status, out = asyncio.run(post(body, path="/v1/sessions/nope/step"))  # a domain error: the service's answer, counted
    assert status == 404 and json.loads(out)["error"] == "not_found" and rejected == [404]
    manager.close_all()


def test_watchdog_and_other_requests_while_a_session_streams() -> None:
    """One session stepped back to back over the stream (its steps on the event loop): an idle
    session is still halted by the watchdog, and state and health requests are answered."""
    with running(watchdog_s=3.0, sweep_interval_s=0.2) as url, ServoClient(url) as c:
        busy, idle = c.create_session("paper-experiment"), c.create_session("paper-experiment")
        q = CELL.q0.copy()
        f = _measurement(q)
        halted = False
        with c.stream(busy) as s:
            deadline = time.monotonic() + 30.0
            k = 0
            while time.monotonic() < deadline and not halted:
                for _ in range(20):
                    s.step(q, f, 0.01 * k)
                    k += 1
                assert c.health()["status"] == "ok"
                halted = c.state(idle)["state"] == "halted"
        assert halted, "the idle session was not halted while another streamed"
        assert c.state(busy)["state"] == "active" and c.state(busy)["steps"] == k


def test_service_error_pickles() -> None:
    """A controller process's ``ServiceError`` crosses a multiprocessing pool (the load bench);
    before, unpickling it raised TypeError in the pool's result thread and the run hung."""
    import pickle

    from clients.client import ServiceError

    e = pickle.loads(pickle.dumps(ServiceError(429, "too many sessions", "too_many_sessions", {"error": "too_many_sessions"})))
    assert (e.status, e.message, e.code, e.body, str(e)) == (429, "too many sessions", "too_many_sessions", {"error": "too_many_sessions"}, "429: too many sessions")
