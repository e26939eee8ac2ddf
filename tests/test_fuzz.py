"""Fuzz the HTTP API from its own OpenAPI schema (schemathesis) against a real uvicorn on
127.0.0.1: every operation, bounded and derandomized, so a failure reproduces.

For every generated request, valid or not:

- no 5xx answer (``not_a_server_error``);
- the answer conforms to what the schema declares: a declared status code, the declared
  content type, the declared body schema for that status;
- an error is the service's JSON error body (``{"error", "message"[, "detail"]}``);
- with a token configured, a ``/v1`` request without the right token is a 401, whatever
  its body (malformed, oversized, ...);
- a ``moving`` step answer obeys the safety invariant (limits, velocity, dense FCL check of
  the commanded segment, tracked features predicted in view); a stop has q̇ = 0 and a
  reason, and never ``internal_error`` (the controller raising on some input).

Reaching past the first checks: the session id is, much of the time, a real live session's
(a hook puts a marker there and the test swaps the live id in; coverage-phase cases with
a valid-looking id get it too), and the step body is, some of the time, a near-valid
measurement (6 joints around the limits, 10 pixels or nulls with extreme but finite values,
t now or anything), so fuzzed data reaches the controller. Two variants: an open service,
and one with ``SERVOPLAN_TOKEN`` set where each fuzzed request carries the right token,
none, a wrong one or a malformed header.

The schema is the app's own ``create_app(...).openapi()``, loaded at import
(``test_served_schema_is_the_fuzzed_one`` checks the live server serves exactly it), not
through ``schemathesis.pytest.from_fixture``: that lazy loader uses a pytest internal
(``Node._nodeid``) that pytest 9 removed.
"""

from __future__ import annotations

import contextlib
import logging
import os
from collections.abc import Iterator
from typing import Any

import httpx
import numpy as np
import pytest
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st

schemathesis = pytest.importorskip("schemathesis")

from schemathesis.core.parameters import ParameterLocation  # noqa: E402

from controller.task import ServoTask  # noqa: E402
from planner.cell import load_cell  # noqa: E402
from planner.dcc import Dcc  # noqa: E402
from serving import running  # noqa: E402
from service.app import create_app  # noqa: E402
from service.settings import Settings  # noqa: E402

TOKEN = "fuzz-token-0123456789abcdef"
MAX_EXAMPLES = 100  # fuzzing-phase examples per operation and variant (the coverage phase adds its own, ~10-70)
LIVE = "__live__"  # marker for "the live session's id"
# what a fuzzed request's Authorization header carries
AUTH = {"right": "Bearer __token__", "none": "__none__", "wrong": "Bearer nope", "malformed": "Token x y"}
CHECKS = [schemathesis.checks.not_a_server_error, schemathesis.checks.status_code_conformance,
          schemathesis.checks.content_type_conformance, schemathesis.checks.response_schema_conformance]

CELL = load_cell("paper-experiment")
TASK = ServoTask.from_cell(CELL)
ROBOT, WORLD = TASK.robot, TASK.world
DCC = Dcc(WORLD)


# ----------------------------------------------------------------------- the server
def serve(settings: Settings, recorder_factory: Any = "default") -> contextlib.AbstractContextManager[str]:
    """A real uvicorn serving ``create_app(settings)`` on 127.0.0.1 in a thread; yields its URL."""
    return running(settings, recorder_factory)


class _Events(logging.Handler):
    """Collects the service's warning/error events and logged exceptions."""

    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.records: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(f"{record.name}: {record.getMessage()}")


class Live:
    """The service under fuzzing, a real session on it (re-created when the fuzzer deletes it) and tallies."""

    def __init__(self, url: str, token: str | None) -> None:
        self.url = url
        self.token = token
        self.headers = {"Authorization": f"Bearer {token}"} if token else {}
        self.sid: str | None = self.create()
        self.t_last = 0.0  # t of the live session's last answered step
        self.requests = 0
        self.statuses: dict[int, int] = {}
        self.auth: dict[str, int] = {}
        self.outcomes: dict[str, int] = {}  # step answers by status:reason
        self.moving = 0

    def create(self) -> str:
        r = httpx.post(self.url + "/v1/sessions", json={"cell": CELL.name}, headers=self.headers, timeout=30)
        assert r.status_code == 201, r.text
        return str(r.json()["id"])

    def ensure(self) -> str:
        """The id of a live, active session (a new one if the fuzzer deleted the last)."""
        if self.sid is None:
            self.sid = self.create()
            self.t_last = 0.0
        return self.sid

    def renew(self) -> str:
        """End the live session and start another (its t is used up)."""
        httpx.delete(f"{self.url}/v1/sessions/{self.sid}", headers=self.headers, timeout=30)
        self.sid = None
        return self.ensure()

    def report(self, name: str) -> str:
        return (f"fuzz[{name}]: {self.requests} requests, statuses {dict(sorted(self.statuses.items()))}, auth {self.auth}, "
                f"step answers {dict(sorted(self.outcomes.items()))} ({self.moving} moving, re-checked)")


@pytest.fixture(scope="module", params=["open", "token"])
def live(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Live]:
    token = TOKEN if request.param == "token" else None
    with pytest.MonkeyPatch.context() as mp:
        for name in [k for k in os.environ if k.startswith("SERVOPLAN_")]:  # only what this test sets
            mp.delenv(name)
        if token:
            mp.setenv("SERVOPLAN_TOKEN", token)
        settings_ = Settings.from_env(recordings_dir=tmp_path_factory.mktemp(f"rec-{request.param}"), watchdog_s=60.0, max_sessions=64)
    assert settings_.token == token
    events = _Events()
    loggers = [logging.getLogger("servoplan.events"), logging.getLogger("servoplan.service")]
    for lg in loggers:
        lg.addHandler(events)
    try:
        with serve(settings_) as url:
            lv = Live(url, token)
            yield lv
            print(lv.report(request.param))
    finally:
        for lg in loggers:
            lg.removeHandler(events)
    # a recorder that gave up, a controller that raised, a watchdog that crashed: bugs, even when answered 2xx/4xx
    assert not events.records, events.records


# ---------------------------------------------------------------- the schema, hooks
SPEC = create_app(Settings(), recorder_factory=None).openapi()
schema = schemathesis.openapi.from_dict(SPEC)
schema.config.seed = 20240607  # with derandomize: the same cases on every run, whatever else runs

_finite = st.floats(allow_nan=False, allow_infinity=False)
_pixel = st.one_of(st.tuples(st.floats(-2000, 3000), st.floats(-2000, 3000)).map(list), st.tuples(_finite, _finite).map(list), st.none())
_joints = st.tuples(*[st.floats(float(lo) - 0.06, float(hi) + 0.06) for lo, hi in zip(ROBOT.lower, ROBOT.upper)]).map(list)
# near the cell's start (target in view) or anywhere around the joint box
_joints_near = st.tuples(*[st.floats(-0.25, 0.25) for _ in range(ROBOT.dof)]).map(lambda d: (CELL.q0 + np.asarray(d)).tolist())
_t = st.one_of(st.none(), st.floats(-1e10, 1e10), _finite)  # None: "now" (filled in by the test)


def _consistent(q: list[float], lost: list[bool], noise: float) -> list[Any]:
    """The features a camera would see at q (plus noise), some of them lost."""
    uv = TASK.model.features(np.clip(q, ROBOT.lower, ROBOT.upper)) + noise
    return [None if gone or not np.all(np.isfinite(p)) else [float(p[0]), float(p[1])] for p, gone in zip(uv, lost)]


_near_valid_step = st.one_of(
    # a plausible measurement: what the camera sees at q, with noise and lost points
    st.tuples(st.one_of(_joints_near, _joints), st.lists(st.booleans(), min_size=TASK.n_points, max_size=TASK.n_points), st.floats(-5, 5), _t).map(
        lambda a: {"q": a[0], "features": _consistent(a[0], a[1], a[2]), "t": a[3]}
    ),
    # right sizes, joints around the limits, pixels anywhere
    st.fixed_dictionaries({"q": _joints, "features": st.lists(_pixel, min_size=TASK.n_points, max_size=TASK.n_points), "t": _t}),
)


@schema.hook
def flatmap_path_parameters(ctx: Any, path_parameters: dict[str, Any]) -> st.SearchStrategy[dict[str, Any]]:
    """Three times in four the session id is the live session's (the test swaps it in)."""
    if not path_parameters or "session_id" not in path_parameters:
        return st.just(path_parameters)
    live_ = {**path_parameters, "session_id": LIVE}
    if ctx.operation is not None and ctx.operation.method.upper() == "DELETE":  # each live delete costs a new session
        return st.sampled_from([path_parameters, live_])
    return st.sampled_from([live_, live_, live_, path_parameters])  # first: what hypothesis draws most


@schema.hook
def flatmap_body(ctx: Any, body: Any) -> st.SearchStrategy[Any]:
    """Step bodies: the schema's, or a near-valid measurement that reaches the controller."""
    if ctx.operation is not None and ctx.operation.path.endswith("/step"):
        return st.one_of(_near_valid_step, _near_valid_step, st.just(body))
    return st.just(body)


@schema.hook
def flatmap_case(ctx: Any, case: Any) -> st.SearchStrategy[Any]:
    """Each fuzzed case carries one of the AUTH header kinds (the test puts the real token in)."""

    def with_auth(kind: str) -> Any:
        case.headers = {**(case.headers or {}), "Authorization": AUTH[kind]}
        return case

    return st.sampled_from(list(AUTH)).map(with_auth)


# ------------------------------------------------------------------ the invariant
def check_moving(q: np.ndarray, features: list[Any], ans: dict[str, Any]) -> None:
    """A moving answer to a fuzzed measurement obeys the safety invariant: velocity and joint
    limits, q_ref = q_start + dt·qdot (q_start: the measured q, unclipped, extrapolated over
    the latency), q, q_start and q_ref inside the certified boxes, a motion q → q_start →
    q_ref that dense FCL sampling (at most 1 mm of point motion apart) finds collision-free,
    tracked features predicted in view."""
    qdot = np.asarray(ans["qdot"], dtype=float)
    q_ref = np.asarray(ans["q_ref"], dtype=float)
    assert np.all(np.abs(qdot) <= ROBOT.velocity_limit * (1 + 1e-9)), ans
    if ans["status"] == "moving":  # a retreat from past a limit may still end outside it
        assert np.all(q_ref >= ROBOT.lower - 1e-12) and np.all(q_ref <= ROBOT.upper + 1e-12), ans
    q0 = np.asarray(ans["q_start"], dtype=float)
    np.testing.assert_allclose(q_ref, q0 + TASK.dt * qdot, atol=1e-9)
    lo, hi = np.array([b["lo"] for b in ans["boxes"]]), np.array([b["hi"] for b in ans["boxes"]])
    for p in (q, q0, q_ref):
        assert np.any(np.all((lo <= p) & (p <= hi), axis=1)), ("the certified boxes miss q, q_start or q_ref", ans)
    for a, b in ((q, q0), (q0, q_ref)):
        n = max(10, int(np.ceil(float(DCC.motion(b - a).max()) / 1e-3)))
        Q = a + np.linspace(0.0, 1.0, n + 1)[:, None] * (b - a)
        assert not np.any(WORLD.collides(Q)), ("the commanded motion collides", ans)
    if ans["status"] == "recovering":  # a retreat serves safety first: the image is not checked
        return
    f = np.array([[np.nan, np.nan] if p is None else p for p in features], dtype=float)
    tracked = np.all(np.isfinite(f), axis=1)
    model = TASK.model
    with np.errstate(all="ignore"):
        uv = model.features(q_ref) + np.where(tracked[:, None], f - model.features(q0), 0.0)
    umin, umax, vmin, vmax = TASK.camera.bounds
    inside = (uv[:, 0] >= umin) & (uv[:, 0] <= umax) & (uv[:, 1] >= vmin) & (uv[:, 1] <= vmax) & (model.depths(q_ref) > 0)
    assert np.all(inside[tracked]), ("a tracked feature is predicted outside the image", ans)


# -------------------------------------------------------------------------- tests
@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # overflow inside numpy on 1e308-pixel inputs: answered, not an error
# the live recording stream follows an active session until it ends, so it is not fuzzed here (tests/test_live.py checks its refusals)
@schema.exclude(path_regex=r"/recording/live$").parametrize()
@settings(max_examples=MAX_EXAMPLES, derandomize=True, deadline=None, database=None, suppress_health_check=list(HealthCheck))
def test_api_fuzz(case: Any, live: Live) -> None:
    pp = case.path_parameters
    if pp and "session_id" in pp:
        coverage_positive = case.meta is not None and case.meta.phase.name.value != "fuzzing" and not case.meta.is_negative_at(ParameterLocation.PATH)
        if pp["session_id"] == LIVE or coverage_positive:
            pp["session_id"] = live.ensure()
    if isinstance(case.body, dict) and case.body.get("t", 0) is None:
        if live.t_last > 1e9 and pp.get("session_id") == live.sid:  # an earlier case sent t near the 9e9 bound: a fresh session
            pp["session_id"] = live.renew()
        case.body = {**case.body, "t": live.t_last + 0.1}
    headers = dict(case.headers or {})
    sent = headers.pop("Authorization", AUTH["right"])  # cases the hooks did not see (coverage phase): the right token
    auth = next((k for k, v in AUTH.items() if v == sent), "right")
    if auth == "right" and live.token:
        headers["Authorization"] = f"Bearer {live.token}"
    elif auth in ("wrong", "malformed"):
        headers["Authorization"] = sent
    case.headers = headers

    response = case.call_and_validate(base_url=live.url, timeout=30, checks=CHECKS)

    live.requests += 1
    live.auth[auth] = live.auth.get(auth, 0) + 1
    live.statuses[response.status_code] = live.statuses.get(response.status_code, 0) + 1
    if live.token and case.path.startswith("/v1") and auth != "right":
        assert response.status_code == 401, (auth, response.status_code, response.text)
    if case.method.upper() == "DELETE" and response.status_code == 200 and pp["session_id"] == live.sid:
        live.sid = None
    if response.status_code >= 400:
        body = response.json()
        assert isinstance(body, dict) and set(body) >= {"error", "message"} and body["message"], response.text
    elif case.path.endswith("/step"):
        ans = response.json()
        if pp["session_id"] == live.sid:
            live.t_last = max(live.t_last, float(case.body["t"]))
        key = f"{ans['status']}:{ans['reason']}"
        live.outcomes[key] = live.outcomes.get(key, 0) + 1
        assert ans["reason"] != "internal_error", ans
        if ans["status"] in ("moving", "recovering"):
            check_moving(np.asarray(case.body["q"], dtype=float), case.body["features"], ans)
            live.moving += 1
        else:
            assert all(v == 0 for v in ans["qdot"]) and ans["reason"], ans


def test_served_schema_is_the_fuzzed_one(live: Live) -> None:
    served = httpx.get(live.url + "/openapi.json", timeout=10).json()
    assert served["paths"] == SPEC["paths"] and served["components"] == SPEC["components"]


def test_unauthenticated_bodies_are_not_read(live: Live) -> None:
    """Regression (found by the fuzzer): with a token set, a /v1 request without it is a 401
    even when its body is malformed JSON, not UTF-8 or over the size limit."""
    path = f"{live.url}/v1/sessions/{live.sid}/step"
    bodies = [b"{not json", b"\xff\xfe\x00", b"x" * (300 * 1024)]
    for raw in bodies:
        r = httpx.post(path, content=raw, headers={"Content-Type": "application/json"}, timeout=10)
        if live.token:
            assert r.status_code == 401 and r.json()["error"] == "unauthorized", r.text
        else:
            assert r.status_code in (413, 422) and r.json()["error"] in ("too_large", "validation"), r.text
            if raw.startswith(b"\xff"):  # not UTF-8: the same 422 as malformed JSON (was an undeclared 400)
                assert r.status_code == 422 and "not valid JSON" in r.json()["message"], r.text
