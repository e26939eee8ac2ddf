"""Fuzz the HTTP API from its own OpenAPI schema (schemathesis) against a real uvicorn on
127.0.0.1: every operation, bounded and derandomized, so a failure reproduces.

What must hold for every generated request, valid or not:

- no 5xx answer (``not_a_server_error``);
- the answer conforms to what the schema declares for its status code (body schema,
  declared status codes, content type);
- errors are the service's JSON error body (``{"error", "message"[, "detail"]}``).

To get past "404 no session" the path parameter is, some of the time, the id of a real
live session (a hook swaps it in); to get past "422 wrong size" the step body is, some of
the time, a near-valid measurement (6 joints around the limits, 10 features or nulls,
extreme but finite numbers) so fuzzed data reaches the controller. Two variants: an open
service, and one with ``SERVOPLAN_TOKEN`` set, where each request carries the right
token, no token, a wrong one or a malformed header (auth paths are fuzzed too).
"""

from __future__ import annotations

import contextlib
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
import uvicorn
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st

schemathesis = pytest.importorskip("schemathesis")

from planner.cell import load_cell  # noqa: E402
from service.app import create_app  # noqa: E402
from controller.task import ServoTask  # noqa: E402
from planner.dcc import Dcc  # noqa: E402
from service.settings import Settings  # noqa: E402

TOKEN = "fuzz-token-0123456789abcdef"
MAX_EXAMPLES = 60  # per operation and variant (the coverage and examples phases add their own cases)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextlib.contextmanager
def _serve(settings: Settings) -> Iterator[str]:
    """A real uvicorn serving ``create_app(settings)`` on 127.0.0.1 in a thread; yields its URL."""
    settings = settings.with_(port=_free_port())
    app = create_app(settings, recorder_factory="default")
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=settings.port, log_level="warning", lifespan="on"))
    th = threading.Thread(target=server.run, daemon=True)
    th.start()
    url = f"http://127.0.0.1:{settings.port}"
    deadline = time.monotonic() + 20
    while True:
        try:
            if httpx.get(url + "/healthz", timeout=1).status_code == 200:
                break
        except httpx.HTTPError:
            pass
        assert time.monotonic() < deadline, "server did not come up"
        time.sleep(0.02)
    try:
        yield url
    finally:
        server.should_exit = True
        th.join(20)
        assert not th.is_alive(), "server did not shut down"


class Live:
    """The service under fuzzing and a real session on it (re-created when the fuzzer deletes it)."""

    def __init__(self, url: str, token: str | None) -> None:
        self.url = url
        self.token = token
        self.headers = {"Authorization": f"Bearer {token}"} if token else {}
        self.sid = self.create()
        self.t_last = 0.0  # t of the live session's last answered step
        self.requests = 0
        self.statuses: dict[int, int] = {}
        self.auth: dict[str, int] = {}
        self.outcomes: dict[str, int] = {}  # step answers by status:reason
        self.moving_checked = 0

    def create(self) -> str:
        r = httpx.post(self.url + "/v1/sessions", json={"cell": "paper-experiment"}, headers=self.headers, timeout=30)
        assert r.status_code == 201, r.text
        return str(r.json()["id"])

    def ensure(self) -> None:
        """A live session again if the fuzzer deleted (or the watchdog halted) the current one."""
        r = httpx.get(f"{self.url}/v1/sessions/{self.sid}", headers=self.headers, timeout=10)
        if r.status_code != 200 or r.json()["state"] != "active":
            self.sid = self.create()
            self.t_last = 0.0


_cell = load_cell("paper-experiment")

_finite = st.floats(allow_nan=False, allow_infinity=False)
_pixel = st.one_of(
    st.none(),
    st.tuples(st.floats(-2000, 3000), st.floats(-2000, 3000)).map(list),
    st.tuples(_finite, _finite).map(list),
)


def _near_valid_step(lower: np.ndarray, upper: np.ndarray, n_points: int) -> st.SearchStrategy[dict[str, Any]]:
    """Right sizes, joints within the limits plus a little, pixels anywhere finite, any t."""
    joints = st.tuples(*[st.floats(float(lo) - 0.06, float(hi) + 0.06) for lo, hi in zip(lower, upper)]).map(list)
    feats = st.lists(_pixel, min_size=n_points, max_size=n_points)
    # t None: "now" (the test fills in an increasing time, so the step reaches the controller)
    return st.fixed_dictionaries({"q": joints, "features": feats, "t": st.one_of(st.none(), st.none(), st.floats(-1e10, 1e10), _finite)})


@pytest.fixture(scope="module", params=["open", "token"])
def live(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Live]:
    token = TOKEN if request.param == "token" else None
    with pytest.MonkeyPatch.context() as mp:
        if token:
            mp.setenv("SERVOPLAN_TOKEN", token)
        else:
            mp.delenv("SERVOPLAN_TOKEN", raising=False)
        st_ = Settings.from_env(recordings_dir=tmp_path_factory.mktemp(f"rec-{request.param}"), watchdog_s=30.0)
    assert st_.token == token
    with _serve(st_) as url:
        live = Live(url, token)
        yield live
        print(f"fuzz[{request.param}]: {live.requests} requests, statuses {dict(sorted(live.statuses.items()))}, auth {live.auth}, "
              f"step answers {dict(sorted(live.outcomes.items()))} ({live.moving_checked} moving, re-checked)")


def check_moving(q: np.ndarray, features: list[Any], ans: dict[str, Any]) -> None:
    """A moving answer to a fuzzed measurement obeys the safety invariant: velocity and joint
    limits, q_ref = q + dt·qdot from the (clipped) measured q, a segment that dense FCL
    sampling (1 mm of point motion) finds collision-free, tracked features predicted in view."""
    qdot = np.asarray(ans["qdot"], dtype=float)
    q_ref = np.asarray(ans["q_ref"], dtype=float)
    assert np.all(np.abs(qdot) <= _robot.velocity_limit * (1 + 1e-9)), ans
    assert np.all(q_ref >= _robot.lower - 1e-12) and np.all(q_ref <= _robot.upper + 1e-12), ans
    q0 = np.clip(q, _robot.lower, _robot.upper)
    np.testing.assert_allclose(q_ref, q0 + _cell.mpc.dt * qdot, atol=1e-9)
    n = max(10, int(np.ceil(float(_dcc.motion(q_ref - q0).max()) / 1e-3)))
    Q = q0 + np.linspace(0.0, 1.0, n + 1)[:, None] * (q_ref - q0)
    assert not np.any(_world.collides(Q)), ("the commanded segment collides", ans)
    f = np.array([[np.nan, np.nan] if p is None else p for p in features], dtype=float)
    tracked = np.all(np.isfinite(f), axis=1)
    model = _task.model
    uv = model.features(q_ref) + np.where(tracked[:, None], f - model.features(q0), 0.0)
    umin, umax, vmin, vmax = _task.camera.bounds
    inside = (uv[:, 0] >= umin) & (uv[:, 0] <= umax) & (uv[:, 1] >= vmin) & (uv[:, 1] <= vmax) & (model.depths(q_ref) > 0)
    assert np.all(inside[tracked]), ("a tracked feature is predicted outside the image", ans)


# The schema is the app's own (the same ``create_app`` the server runs; ``test_served_schema``
# checks that the live server serves exactly this). It is loaded at import, not from the
# running server through ``schemathesis.pytest.from_fixture``: that lazy loader touches
# pytest internals (``Node._nodeid``) that pytest 9 no longer has.
SPEC = create_app(Settings(), recorder_factory=None).openapi()
schema = schemathesis.openapi.from_dict(SPEC)
_task = ServoTask.from_cell(_cell)
_world = _task.world
_robot = _task.robot
_dcc = Dcc(_world)
_step_body = _near_valid_step(_robot.lower, _robot.upper, len(_cell.target.points))
LIVE = "__live__"
# what the Authorization header carries: the right token, none, a wrong token, a malformed header
AUTH = {"right": "Bearer __token__", "none": "__none__", "wrong": "Bearer nope", "malformed": "Token x y"}


@schema.hook
def flatmap_path_parameters(ctx: Any, path_parameters: dict[str, Any]) -> st.SearchStrategy[dict[str, Any]]:
    """Half of the time the session id is a real live session's (swapped in by the test)."""
    if not path_parameters or "session_id" not in path_parameters:
        return st.just(path_parameters)
    return st.sampled_from([path_parameters, {**path_parameters, "session_id": LIVE}])


@schema.hook
def flatmap_body(ctx: Any, body: Any) -> st.SearchStrategy[Any]:
    """Step bodies: the schema's, or a near-valid measurement that reaches the controller."""
    if ctx.operation is not None and ctx.operation.path.endswith("/step"):
        return st.one_of(st.just(body), _step_body)
    return st.just(body)


@schema.hook
def flatmap_case(ctx: Any, case: Any) -> st.SearchStrategy[Any]:
    """Each case carries one of the AUTH header kinds (the test puts the real token in)."""

    def with_auth(kind: str) -> Any:
        case.headers = {**(case.headers or {}), "Authorization": AUTH[kind]}
        return case

    return st.sampled_from(list(AUTH)).map(with_auth)



CHECKS = [schemathesis.checks.not_a_server_error, schemathesis.checks.status_code_conformance,
          schemathesis.checks.content_type_conformance, schemathesis.checks.response_schema_conformance]


@schema.parametrize()
@settings(max_examples=MAX_EXAMPLES, derandomize=True, deadline=None, database=None,
          suppress_health_check=list(HealthCheck))
def test_api_fuzz(case: Any, live: Live) -> None:
    m = case.meta
    print("META", m.phase.name.value if m else None, m.generation.mode.value if m else None, case.path_parameters, "Authorization" in (case.headers or {}))
    if case.path_parameters and case.path_parameters.get("session_id") == LIVE:
        live.ensure()
        case.path_parameters["session_id"] = live.sid
    if isinstance(case.body, dict) and "t" in case.body and case.body["t"] is None:
        case.body = {**case.body, "t": live.t_last + 0.1}
    headers = dict(case.headers or {})
    sent = headers.pop("Authorization", AUTH["right"])  # cases the hooks did not see: the right token
    auth = next((k for k, v in AUTH.items() if v == sent), "right")
    if auth == "right" and live.token:
        headers["Authorization"] = f"Bearer {live.token}"
    elif auth in ("wrong", "malformed"):
        headers["Authorization"] = sent
    case.headers = headers
    response = case.call_and_validate(base_url=live.url, timeout=30, checks=CHECKS)
    live.auth[auth] = live.auth.get(auth, 0) + 1
    live.requests += 1
    live.statuses[response.status_code] = live.statuses.get(response.status_code, 0) + 1
    if response.status_code == 200 and case.path.endswith("/step"):
        ans = response.json()
        if case.path_parameters["session_id"] == live.sid:
            live.t_last = max(live.t_last, float(case.body["t"]))
        key = f"{ans['status']}:{ans['reason']}"
        live.outcomes[key] = live.outcomes.get(key, 0) + 1
        assert ans["reason"] != "internal_error", ans  # the controller raised on this input
        if ans["status"] == "moving":
            check_moving(np.asarray(case.body["q"], dtype=float), case.body["features"], ans)
            live.moving_checked += 1
        else:
            assert all(v == 0 for v in ans["qdot"]) and ans["reason"], ans
    if response.status_code >= 400:
        body = response.json()
        if case.path.endswith("/step") and case.path_parameters["session_id"] == live.sid:
            print("REJ", body["message"][:150])
        assert isinstance(body, dict) and set(body) >= {"error", "message"}, response.text
    if live.token and case.path.startswith("/v1") and auth != "right":
        assert response.status_code == 401, (auth, response.status_code, response.text)


def test_served_schema_is_the_fuzzed_one(live: Live) -> None:
    served = httpx.get(live.url + "/openapi.json", timeout=10).json()
    assert served["paths"] == SPEC["paths"] and served["components"] == SPEC["components"]
