"""The service against a real uvicorn on 127.0.0.1: episodes, auth, validation, watchdog,
concurrency, roadmap directory restarts, recording, metrics and the safety invariant of
every answer, re-checked independently of the controller."""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from clients.client import RemoteServo, ServiceError, ServoClient, step_result_from_json
from sim.plant import Plant
from sim.episode import episode_ok, run_episode
from controller.mpc_servo import MpcServo
from controller.task import ServoTask
from planner.cell import Cell, load_cell
from clients.local_service import free_port
from service.schemas import StepResponse
from service.settings import Settings

TOKEN = "test-token-0123456789abcdef"


# --------------------------------------------------------------------------- servers
from serving import running  # noqa: E402

_free_port = free_port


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


@pytest.fixture
def client(url: str) -> Iterator[ServoClient]:
    with ServoClient(url) as c:
        yield c


def _post(url: str, path: str, raw: bytes | str, headers: dict[str, str] | None = None) -> httpx.Response:
    h = {"Content-Type": "application/json", **(headers or {})}
    return httpx.post(url + path, content=raw if isinstance(raw, bytes) else raw.encode(), headers=h, timeout=10)


def _features(task: ServoTask, q: np.ndarray) -> list[list[float]]:
    return task.model.features(q).tolist()


# ------------------------------------------------------------------ the invariant
def check_invariant(task: ServoTask, q: np.ndarray, features: np.ndarray, ans: dict[str, Any]) -> None:
    """Independent re-check of one answer (docs/certificate.md, the invariant)."""
    robot, world = task.robot, task.world
    qdot = np.asarray(ans["qdot"], dtype=float)
    if ans["status"] not in ("moving", "recovering"):
        assert np.all(qdot == 0.0), ans
        assert ans["reason"], ans
        assert np.array_equal(np.asarray(ans["q_ref"]), q), "a stop answers the measured q"
        return
    q1 = np.asarray(ans["q_ref"], dtype=float)
    qs = np.asarray(ans["q_start"], dtype=float)  # q extrapolated over the latency with the command in force
    assert np.all(np.abs(qdot) <= robot.velocity_limit * (1 + 1e-9)), "velocity limit"
    np.testing.assert_allclose(q1, qs + task.dt * qdot, atol=1e-9)
    assert np.all(q1 >= robot.lower - 1e-12) and np.all(q1 <= robot.upper + 1e-12), "joint limits"
    lo, hi = np.array([b["lo"] for b in ans["boxes"]]), np.array([b["hi"] for b in ans["boxes"]])
    for p in (q, qs, q1):
        assert np.any(np.all((lo <= p) & (p <= hi), axis=1)), "the certified boxes miss q, q_start or q_ref"
    # dense FCL sampling of q -> q_start -> q1: 2e-4 rad apart at most (with a 1.5 m reach, under 0.3 mm of motion)
    for a, b in ((q, qs), (qs, q1)):
        n = max(20, int(np.ceil(np.abs(b - a).max() / 2e-4)))
        Q = a + np.linspace(0.0, 1.0, n + 1)[:, None] * (b - a)
        assert not np.any(world.collides(Q)), "the commanded motion collides"
    assert world.distance(q1) > 0.0, "q_ref touches an obstacle"
    tracked = np.all(np.isfinite(features), axis=1)
    uv = task.model.features(q1) + np.where(tracked[:, None], features - task.model.features(q), 0.0)
    umin, umax, vmin, vmax = task.camera.bounds
    inside = (uv[:, 0] >= umin) & (uv[:, 0] <= umax) & (uv[:, 1] >= vmin) & (uv[:, 1] <= vmax) & (task.model.depths(q1) > 0)
    assert np.all(inside[tracked]), "a tracked feature is predicted outside the image"


def _in_view(task: ServoTask, q: np.ndarray, border: float = 30.0) -> bool:
    uv = task.model.features(q)
    umin, umax, vmin, vmax = task.camera.bounds
    return bool(np.all((uv[:, 0] > umin + border) & (uv[:, 0] < umax - border) & (uv[:, 1] > vmin + border) & (uv[:, 1] < vmax - border)) and np.all(task.model.depths(q) > 0.05))


# ======================================================================= episode
def test_whole_episode_over_rest_converges(url: str, cell: Cell, task: ServoTask) -> None:
    """The simulated cell (actual camera and target, ground truth) through a real session."""
    with ServoClient(url) as c:
        ctrl = RemoteServo(c, "paper-experiment", q0=cell.q0)
        plant = Plant.from_cell(cell)
        lat: list[float] = []

        def on_step(k: int, r: Any, p: Plant) -> None:
            lat.append(r.timings.get("service_ms", np.nan))

        t0 = time.perf_counter()
        res = run_episode(ctrl, plant, max_steps=1200, on_step=on_step)
        wall = time.perf_counter() - t0
        sid = ctrl.session_id
        state = c.state(sid)
        ctrl.close()
    summary = {k: v for k, v in res.items() if k != "history"}
    print(f"REST episode: {summary['steps']} steps in {wall:.2f} s ({1e3 * wall / max(summary['steps'], 1):.2f} ms/step incl. plant), "
          f"service p50 {np.nanpercentile(lat, 50):.2f} ms, violations {summary['violations']}, min clearance {summary['min_clearance_m']:.4f} m")
    assert episode_ok(summary), summary
    assert state["steps"] == summary["steps"] + 1  # the converged answer is a step too
    assert state["last"]["status"] == "converged"


def test_step_answer_matches_schema_and_inprocess(client: ServoClient, task: ServoTask, cell: Cell) -> None:
    sid = client.create_session("paper-experiment")
    ref = MpcServo(task, settings=None)
    q = cell.q0.copy()
    for k in range(5):
        f = task.model.features(q)
        ans = client.step(sid, q, f, 0.1 * k)
        StepResponse.model_validate(ans)
        local = ref.step(q, f, 0.1 * k)
        assert ans["status"] == local.status == "moving"
        np.testing.assert_allclose(ans["qdot"], local.qdot, atol=1e-9)
        r = step_result_from_json(ans)
        assert r.region is not None and r.prediction_q is not None and r.prediction_uv.shape[1:] == (task.n_points, 2)
        assert ans["step"] == k and ans["region"]["source"]
        q = np.asarray(ans["q_ref"])
    client.delete(sid)


def test_step_with_the_image_capture_time(client: ServoClient, task: ServoTask, cell: Cell) -> None:
    """``features_t`` reaches the servo (the same answers as ``MpcServo.step(..., features_t)``,
    which differ from those without it once the arm moves), and one after ``t`` is a 422 that
    names it, leaving the session as it was."""
    sid = client.create_session("paper-experiment")
    ref, plain = MpcServo(task, settings=None), MpcServo(task, settings=None)
    q = cell.q0.copy()
    differs = False
    for k in range(5):
        f = task.model.features(q)
        t, ft = 0.1 * k, 0.1 * k - 0.06
        ans = client.step(sid, q, f, t, features_t=ft)
        local = ref.step(q, f, t, ft)
        assert ans["status"] == local.status == "moving"
        np.testing.assert_allclose(ans["qdot"], local.qdot, atol=1e-9)
        differs |= not np.allclose(plain.step(q, f, t).qdot, local.qdot, atol=1e-9)
        q = np.asarray(ans["q_ref"])
    assert differs, "the capture time changes the answer once the arm moves"
    with pytest.raises(ServiceError) as err:
        client.step(sid, q, task.model.features(q), 0.5, features_t=0.6)
    assert err.value.status == 422 and "features_t" in str(err.value) and "after t" in str(err.value)
    assert client.state(sid)["steps"] == 5
    client.delete(sid)


# ========================================================================== auth
def test_auth(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SERVOPLAN_TOKEN", TOKEN)
    with running(Settings.from_env()) as u:
        assert httpx.get(u + "/healthz").status_code == 200  # liveness stays open
        r = httpx.get(u + "/v1/roadmaps")
        assert r.status_code == 401 and "Authorization" in r.json()["message"] and r.headers["www-authenticate"].startswith("Bearer")
        r = httpx.get(u + "/v1/roadmaps", headers={"Authorization": "Bearer nope"})
        assert r.status_code == 401 and r.json() == {"error": "unauthorized", "message": "invalid bearer token"}
        r = httpx.get(u + "/v1/roadmaps", headers={"Authorization": f"Basic {TOKEN}"})
        assert r.status_code == 401
        r = _post(u, "/v1/sessions", json.dumps({"cell": "paper-experiment"}))
        assert r.status_code == 401
        with pytest.raises(ServiceError) as exc:
            ServoClient(u, token="wrong").create_session("paper-experiment")
        assert exc.value.status == 401 and "invalid bearer token" in exc.value.message
        with ServoClient(u, token=TOKEN) as c:
            assert c.roadmaps() == []
            sid = c.create_session("paper-experiment")
            assert httpx.get(f"{u}/v1/sessions/{sid}").status_code == 401
            assert c.state(sid)["id"] == sid
            c.delete(sid)


# ================================================================== bad input
def test_every_bad_step_is_a_4xx_and_leaves_the_session_alone(url: str, client: ServoClient, task: ServoTask, cell: Cell) -> None:
    sid = client.create_session("paper-experiment")
    q = cell.q0.copy()
    f = _features(task, q)
    first = client.step(sid, q, np.asarray(f), 0.0)
    assert first["status"] == "moving"
    before = client.state(sid)
    path = f"/v1/sessions/{sid}/step"
    qs = json.dumps(q.tolist())
    fs = json.dumps(f)
    q_far = q.copy()
    q_far[2] = task.robot.upper[2] + 0.2
    raw_cases = [
        ("q too short", json.dumps({"q": q.tolist()[:5], "features": f, "t": 0.1}), 422, "q: expected 6 joint values"),
        ("q too long", json.dumps({"q": q.tolist() + [0.0], "features": f, "t": 0.1}), 422, "q: expected 6"),
        ("q inf (1e999)", '{"q": [1e999, 0, 0, 0, 0, 0], "features": ' + fs + ', "t": 0.1}', 422, "q.0: must be a finite number"),
        ("q NaN literal", '{"q": [NaN, 0, 0, 0, 0, 0], "features": ' + fs + ', "t": 0.1}', 422, "finite number"),
        ("q as strings", json.dumps({"q": [str(x) for x in q], "features": f, "t": 0.1}), 422, "q.0"),
        ("q outside limits", json.dumps({"q": q_far.tolist(), "features": f, "t": 0.1}), 422, "joint 3"),
        ("too few features", json.dumps({"q": q.tolist(), "features": f[:9], "t": 0.1}), 422, "features: expected 10 entries"),
        ("too many features", json.dumps({"q": q.tolist(), "features": f + [None], "t": 0.1}), 422, "features: expected 10"),
        ("feature with 3 numbers", json.dumps({"q": q.tolist(), "features": [f[0] + [1.0]] + f[1:], "t": 0.1}), 422, "features.0"),
        ("feature inf", '{"q": ' + qs + ', "features": [[1e999, 3]' + fs[fs.index("]") + 1 : -1] + '], "t": 0.1}', 422, "features.0"),
        ("t inf", '{"q": ' + qs + ', "features": ' + fs + ', "t": -1e999}', 422, "t: must be a finite number"),
        ("t missing", json.dumps({"q": q.tolist(), "features": f}), 422, "t: required field missing"),
        ("unknown field", json.dumps({"q": q.tolist(), "features": f, "t": 0.1, "qq": 1}), 422, "qq: unknown field"),
        ("malformed JSON", '{"q": [0.1, ', 422, "not valid JSON"),
        ("not an object", "[1, 2, 3]", 422, "(body)"),
        ("oversized body", json.dumps({"q": q.tolist(), "features": f, "t": 0.1, "pad": "x" * 300_000}), 413, "larger than"),
    ]
    for name, raw, status, needle in raw_cases:
        r = _post(url, path, raw)
        assert r.status_code == status, (name, r.status_code, r.text)
        body = r.json()
        assert set(body) >= {"error", "message"}, name
        assert needle in body["message"], (name, body["message"])
    r = _post(url, "/v1/sessions/doesnotexist/step", json.dumps({"q": q.tolist(), "features": f, "t": 0.1}))
    assert r.status_code == 404 and "no session" in r.json()["message"]
    after = client.state(sid)
    assert after["steps"] == before["steps"] and after["last"] == before["last"]
    # within the tolerance but outside the limits: an answer, a certified retreat or a stop with its reason
    q_edge = q.copy()
    q_edge[1] = task.robot.upper[1] + 0.03
    ans = client.step(sid, q_edge, np.asarray(f), 0.1)
    if ans["status"] == "recovering":
        assert ans["reason"] == "joint_limits" and ans["qdot"][1] < 0 and ans["boxes"] and ans["valid_until"] is not None
    else:
        assert ans["status"] == "stopped" and ans["reason"] == "out_of_limits" and all(v == 0 for v in ans["qdot"])
        assert ans["q_ref"] == q_edge.tolist()  # the measured q, not clipped
    # and the session still steps fine; a lost point is null
    lost = np.asarray(f)
    lost[3] = np.nan
    ans = client.step(sid, q, lost, 0.2)
    assert ans["status"] == "moving", ans
    client.delete(sid)
    with pytest.raises(ServiceError) as exc:
        client.step(sid, q, np.asarray(f), 0.3)
    assert exc.value.status == 404 and "ended" in exc.value.message


def test_bad_session_requests(url: str, client: ServoClient, cell: Cell) -> None:
    import tomllib
    from importlib import resources

    data = tomllib.loads(resources.files("planner.cells").joinpath("paper_experiment.toml").read_text())

    def create(body: Any) -> httpx.Response:
        return _post(url, "/v1/sessions", json.dumps(body))

    r = create({"cell": "no-such-cell"})
    assert r.status_code == 422 and "not a bundled cell" in r.json()["message"] and "paper-experiment" in r.json()["message"]
    bad = json.loads(json.dumps(data))
    bad["camera"]["f"] = -1.0
    r = create({"cell": bad})
    assert r.status_code == 422 and "camera.f" in r.json()["message"], r.text
    bad = json.loads(json.dumps(data))
    bad["target"]["pointz"] = bad["target"].pop("points")
    r = create({"cell": bad})
    assert r.status_code == 422 and "target.pointz" in r.json()["message"] and "target.points" in r.json()["message"]
    bad = json.loads(json.dumps(data))
    bad["robot"]["urdf"] = "/etc/passwd"
    r = create({"cell": bad})
    assert r.status_code == 422 and "bundled robot" in r.json()["message"]
    r = create({"cell": "paper-experiment", "roadmap": "nope"})
    assert r.status_code == 422 and "roadmap: 'nope' is not loaded" in r.json()["message"]
    r = create({"cell": "paper-experiment", "q0": [0.0] * 5})
    assert r.status_code == 422 and "q0: expected 6" in r.json()["message"]
    r = create({"cell": "paper-experiment", "mpc": {"Np": 1000}})
    assert r.status_code == 422 and "mpc.Np" in r.json()["message"]
    r = create({"cell": "paper-experiment", "mpc": {"Np": 3, "Nc": 4}})
    assert r.status_code == 422 and "Nc=4" in r.json()["message"]
    for fixed in ({"dt": 0.05}, {"converged_px": 3.0}, {"dt": 0.05, "Np": 5}):  # the cell's own: named as such, not "misspelt"
        r = create({"cell": "paper-experiment", "mpc": fixed})
        assert r.status_code == 422 and "cannot be overridden per session" in r.json()["message"] and "misspelt" not in r.json()["message"], r.text
    for ctype in (None, "text/plain", "application/x-www-form-urlencoded"):  # a JSON body sent without saying so
        r = httpx.post(f"{url}/v1/sessions", content=json.dumps({"cell": "paper-experiment"}), headers={} if ctype is None else {"Content-Type": ctype}, timeout=10)
        assert r.status_code == 422 and "send it with Content-Type: application/json" in r.json()["message"], (ctype, r.text)
    r = httpx.post(f"{url}/v1/sessions", content=b"[1]", headers={"Content-Type": "application/merge-patch+json"}, timeout=10)
    assert r.status_code == 422 and "not read as JSON" not in r.json()["message"], r.text  # it was read as JSON (a +json type)
    r = httpx.post(f"{url}/v1/sessions", content=b"", timeout=10)
    assert r.status_code == 422 and "the request body is empty" in r.json()["message"], r.text
    r = create({"cell": "paper-experiment", "controller": "ibvs"})
    assert r.status_code == 422 and "controller" in r.json()["message"]
    r = create({"cell": "paper-experiment", "execution": {"q_latency_s": 2.0}})
    assert r.status_code == 422 and "execution.q_latency_s" in r.json()["message"], r.text
    r = create({"cell": "paper-experiment", "execution": {"tracking_tolerance_rad": [0.001, 0.001]}})
    assert r.status_code == 422 and "execution.tracking_tolerance_rad" in r.json()["message"] and "6 joints" in r.json()["message"], r.text
    r = create({"cell": "paper-experiment", "execution": {"inner_loop": "magic"}})
    assert r.status_code == 422 and "execution.inner_loop" in r.json()["message"], r.text
    for tol in (-0.001, -1e9, 0.6, 1e300):  # one number for all joints had no range: a negative one shrank every certificate
        r = create({"cell": "paper-experiment", "execution": {"tracking_tolerance_rad": tol}})
        assert r.status_code == 422 and "execution.tracking_tolerance_rad" in r.json()["message"], (tol, r.text)
        assert "valid list" not in r.json()["message"] and "constrained" not in r.json()["message"], r.text  # the number's problem only
    for tiny in (1e-6, 1e-9):  # a stop planned over millions of periods took seconds and half a GB per step
        r = create({"cell": "paper-experiment", "execution": {"accel_limit_rad_s2": [tiny] * 6}})
        assert r.status_code == 422 and "execution.accel_limit_rad_s2: joint 1 would take" in r.json()["message"] and "at most 10 s" in r.json()["message"], r.text
    r = create({"cel": "paper-experiment"})
    assert r.status_code == 422 and "cel: unknown field" in r.json()["message"] and "cell: required field missing" in r.json()["message"]
    # a good inline cell works, and MPC overrides are applied
    ok = client.create_session_full(data, mpc={"Np": 8, "W": 20000.0})
    assert ok["cell"] == "paper-experiment" and ok["mpc"]["Np"] == 8 and ok["mpc"]["W"] == 20000.0 and ok["goal_q"] is not None
    client.delete(ok["id"])
    for path in ("/v1/sessions/nope", "/v1/sessions/nope/recording"):
        r = httpx.get(url + path)
        assert r.status_code == 404 and r.json()["error"] == "not_found"
    assert httpx.delete(url + "/v1/sessions/nope").status_code == 404
    r = httpx.get(url + "/v1/nothing-here")
    assert r.status_code == 404 and r.json()["error"] == "not_found"


# ===================================================================== watchdog
def test_watchdog_halts_an_idle_session(cell: Cell, task: ServoTask, caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.INFO, logger="servoplan.events")
    with running(watchdog_s=0.4) as u, ServoClient(u) as c:
        sid = c.create_session("paper-experiment")
        other = c.create_session("paper-experiment")
        q = cell.q0
        f = task.model.features(q)
        for k in range(3):
            assert c.step(sid, q, f, 0.1 * k)["status"] == "moving"
        t_end = time.monotonic() + 1.0
        while time.monotonic() < t_end:  # keep the other session alive meanwhile
            assert c.step(other, q, f, 0.0)["status"] == "moving"
            time.sleep(0.05)
        assert c.state(sid)["state"] == "halted"  # the sweep halted it without a step
        ans = c.step(sid, q, f, 1.0)
        assert ans["status"] == "stopped" and ans["reason"] == "halted" and "watchdog" in ans["detail"], ans
        assert all(v == 0 for v in ans["qdot"])
        assert c.step(sid, q, f, 1.1)["reason"] == "halted"  # sticky
        assert c.state(other)["state"] == "active" and c.step(other, q, f, 0.0)["status"] == "moving"
        assert c.health()["sessions"] == 1
        m = c.metrics()
        assert "servoplan_sessions_halted_total 1.0" in m and 'servoplan_stops_total{reason="halted"} 2.0' in m
        c.delete(sid)
    events = [json.loads(r.getMessage())["event"] for r in caplog.records if r.name == "servoplan.events"]
    assert "session.halted" in events and "session.created" in events and "session.deleted" in events


# ================================================================== concurrency
def test_concurrent_sessions_do_not_interfere(url: str, task: ServoTask, cell: Cell) -> None:
    """Two threads step two sessions at once; each answer equals the in-process controller's
    answer to the same inputs (no shared state leaks between sessions)."""
    rng = np.random.default_rng(7)
    starts = [cell.q0.copy(), cell.q0 + rng.normal(0, 0.05, 6)]
    out: dict[int, Any] = {}

    def worker(i: int) -> None:
        try:
            with ServoClient(url) as c:
                sid = c.create_session("paper-experiment", q0=starts[i])
                q = starts[i].copy()
                seq = []
                for k in range(60):
                    f = task.model.features(q)
                    ans = c.step(sid, q, f, 0.1 * k)
                    seq.append((q.copy(), f, ans))
                    if ans["status"] != "moving":
                        break
                    q = np.asarray(ans["q_ref"])
                c.delete(sid)
                out[i] = seq
        except Exception as exc:  # noqa: BLE001
            out[i] = exc

    threads = [threading.Thread(target=worker, args=(i,)) for i in range(2)]
    for th in threads:
        th.start()
    for th in threads:
        th.join(60)
    from planner.ik import goal_configuration

    for i in range(2):
        assert not isinstance(out[i], Exception), out[i]
        goal = goal_configuration(cell, task.robot, task.world, prefer=starts[i])
        ref = MpcServo(ServoTask.from_cell(cell), goal_q=goal.q)
        for k, (q, f, ans) in enumerate(out[i]):
            local = ref.step(q, f, 0.1 * k)
            assert local.status == ans["status"]
            np.testing.assert_allclose(ans["qdot"], local.qdot, atol=1e-9)
        assert len(out[i]) >= 30


def test_steps_of_one_session_sent_at_once_are_answered_in_order_or_refused(url: str, task: ServoTask, cell: Cell) -> None:
    """At most one step per session in flight: the others get 409 busy at once (never queued)."""
    with ServoClient(url) as c:
        sid = c.create_session("paper-experiment")
    q = cell.q0
    f = task.model.features(q)
    barrier = threading.Barrier(4)
    got: list[Any] = []

    def go() -> None:
        with ServoClient(url) as cc:
            cc.health()  # connected before the barrier
            barrier.wait()
            try:
                got.append(cc.step(sid, q, f, 0.0))
            except ServiceError as exc:
                got.append((exc.status, exc.code))

    ths = [threading.Thread(target=go) for _ in range(4)]
    for th in ths:
        th.start()
    for th in ths:
        th.join(30)
    answered = [a for a in got if isinstance(a, dict)]
    assert len(got) == 4 and answered
    assert all(a == (409, "busy") for a in got if not isinstance(a, dict)), got
    assert sorted(a["step"] for a in answered) == list(range(len(answered)))
    assert all(a["status"] == "moving" for a in answered)
    with ServoClient(url) as c:
        c.delete(sid)


def test_session_cap() -> None:
    with running(max_sessions=2) as u, ServoClient(u) as c:
        a = c.create_session("paper-experiment")
        c.create_session("paper-experiment")
        with pytest.raises(ServiceError) as exc:
            c.create_session("paper-experiment")
        assert exc.value.status == 429 and "2 live sessions" in exc.value.message
        c.delete(a)
        c.create_session("paper-experiment")


# ======================================================== roadmap directory restarts
def test_restart_with_the_same_roadmap_directory(tmp_path: Path, cell: Cell) -> None:
    from planner.roadmap import build_roadmap

    rdir = tmp_path / "roadmaps"
    rm = build_roadmap(cell, milestones=60)
    rm.save(rdir / "exp60.npz")
    other = build_roadmap(load_cell("paper-simulation"), milestones=20)
    other.save(rdir / "sim20.npz")
    (rdir / "corrupt.npz").write_bytes(b"PK\x03\x04 this is not a roadmap" * 10)
    good = (rdir / "exp60.npz").read_bytes()
    (rdir / "truncated.npz").write_bytes(good[: len(good) // 2])
    (rdir / "notes.txt").write_text("ignored")
    listings = []
    for _ in range(2):
        with running(roadmaps_dir=rdir) as u, ServoClient(u) as c:
            listing = httpx.get(u + "/v1/roadmaps").json()
            ids = {r["id"]: r for r in listing["roadmaps"]}
            assert set(ids) == {"exp60", "sim20"}
            assert ids["exp60"]["cell"] == "paper-experiment" and ids["exp60"]["milestones"] == len(rm.milestones)
            assert ids["exp60"]["boxes"] == len(rm.boxes_lo) and ids["exp60"]["cell_hash"] == cell.content_hash()
            assert {s["file"] for s in listing["skipped"]} == {"corrupt.npz", "truncated.npz"}
            assert c.health()["roadmaps"] == 2
            info = c.create_session_full("paper-experiment", roadmap="exp60")
            assert info["roadmap"] == "exp60"
            with pytest.raises(ServiceError) as exc:
                c.create_session("paper-experiment", roadmap="sim20")
            assert exc.value.status == 409 and "does not match" in exc.value.message
            listings.append(listing["roadmaps"])
    assert listings[0] == listings[1]


def test_service_refuses_stale_certificates(tmp_path: Path, cell: Cell) -> None:
    """A roadmap certified by older DCC code is skipped at start-up, one whose certificate
    version does not match the cell is refused at session creation (409); both messages say
    how to rebuild, and name no server path."""
    from planner.dcc import DCC_VERSION
    from planner.roadmap import Roadmap, build_roadmap

    rdir = tmp_path / "roadmaps"
    rm = build_roadmap(cell, milestones=30)
    rm.save(rdir / "good.npz")
    for name, meta in (("old", {"dcc_version": DCC_VERSION - 1}), ("recert", {"certificate_version": "f" * 64})):
        Roadmap(rm.milestones, rm.clearance, rm.edges, rm.boxes_lo, rm.boxes_hi, rm.box_edge, {**rm.meta, **meta}).save(rdir / f"{name}.npz")
    with running(roadmaps_dir=rdir) as u, ServoClient(u) as c:
        listing = httpx.get(u + "/v1/roadmaps").json()
        assert {r["id"] for r in listing["roadmaps"]} == {"good", "recert"}
        (skipped,) = listing["skipped"]
        assert skipped["file"] == "old.npz" and "rebuild it: servoplan roadmap build paper-experiment --out old.npz" in skipped["reason"]
        assert str(tmp_path) not in json.dumps(listing)
        c.create_session("paper-experiment", roadmap="good")
        with pytest.raises(ServiceError) as exc:
            c.create_session("paper-experiment", roadmap="recert")
        assert exc.value.status == 409 and "rebuild it: servoplan roadmap build paper-experiment" in exc.value.message


# ================================================================ the invariant
def _hard_starts(task: ServoTask, cell: Cell, n: int, lo: float = 0.01, hi: float = 0.04) -> list[np.ndarray]:
    rng = np.random.default_rng(2024)
    robot, world = task.robot, task.world
    found: list[np.ndarray] = []
    for _ in range(20000):
        q = np.clip(cell.q0 + rng.normal(0, 0.3, robot.dof), robot.lower, robot.upper)
        if _in_view(task, q) and lo < world.distance(q) < hi:
            found.append(q)
            if len(found) == n:
                break
    assert len(found) == n, "no near-obstacle starts found"
    return found


def _limit_start(task: ServoTask, cell: Cell) -> np.ndarray:
    robot = task.robot
    for j in range(robot.dof):
        for bound in (robot.lower[j], robot.upper[j]):
            q = cell.q0.copy()
            q[j] = bound
            if _in_view(task, q, 10.0) and task.world.distance(q) > 0.02:
                return q
    # closest limit reachable with the target in view
    j = int(np.argmin(np.minimum(cell.q0 - robot.lower, robot.upper - cell.q0)))
    q = cell.q0.copy()
    q[j] = robot.lower[j] if cell.q0[j] - robot.lower[j] < robot.upper[j] - cell.q0[j] else robot.upper[j]
    return q


def test_safety_invariant_on_hundreds_of_rest_steps(tmp_path: Path, cell: Cell, task: ServoTask) -> None:
    """Sessions that start near obstacles (clearance 1-4 cm, features in view) and at a joint
    limit, with and without a roadmap; every answer is re-checked independently: velocity,
    joint limits, dense FCL sampling of q -> q_ref, predicted features inside the image."""
    from planner.roadmap import build_roadmap

    rdir = tmp_path / "rm"
    build_roadmap(cell, milestones=60).save(rdir / "exp.npz")
    # four starts 1-4 cm from an obstacle, one inside the 1 cm safety margin, one at a joint limit
    starts = _hard_starts(task, cell, 4) + _hard_starts(task, cell, 1, 0.002, 0.009) + [_limit_start(task, cell)]
    robot = task.robot
    on_limit = int(np.sum(np.isclose(starts[-1], robot.lower) | np.isclose(starts[-1], robot.upper)))
    steps = moving = 0
    reasons: dict[str, int] = {}
    with running(roadmaps_dir=rdir) as u, ServoClient(u) as c:
        for i, q0 in enumerate(starts):
            sid = c.create_session("paper-experiment", q0=q0, roadmap="exp" if i % 2 else None)
            q = q0.copy()
            for k in range(70):
                f = task.model.features(q)
                if k % 9 == 4:
                    f[k % task.n_points] = np.nan  # a lost point now and then
                ans = c.step(sid, q, f, 0.1 * k)
                check_invariant(task, q, f, ans)
                steps += 1
                if ans["status"] not in ("moving", "recovering"):
                    reasons[ans["reason"]] = reasons.get(ans["reason"], 0) + 1
                    break
                moving += 1
                q = np.asarray(ans["q_ref"])
            c.delete(sid)
    print(f"REST invariant: {steps} steps ({moving} moving) from {len(starts)} hard starts "
          f"(clearances {[round(task.world.distance(s), 4) for s in starts]}, {on_limit} joint(s) at a limit), stops {reasons}, 0 violations")
    assert on_limit >= 1
    # with self-collision on (paper-experiment's default) DCC certifies less near obstacles:
    # most hard starts stop with not_certified within a few steps (measured: 70 of 75 answers
    # moving; 280 of 282 with self-collision off). Every answer is still checked above.
    assert moving >= 60


# ==================================================================== recording
class FakeRecorder:
    instances: list[FakeRecorder] = []

    def __init__(self, path: Path, task: ServoTask, session_id: str) -> None:
        self.path = path
        self.task = task
        self.session_id = session_id
        self.steps: list[int] = []
        self.events: list[str] = []
        self.closed = False
        self._fh = open(path, "w")
        FakeRecorder.instances.append(self)

    def log_step(self, step_index: int, t: float, q: np.ndarray, features: np.ndarray, result: Any, features_t: float | None = None) -> None:
        assert not self.closed
        self.steps.append(step_index)
        self._fh.write(f"step {step_index} {result.status}\n")

    def log_event(self, text: str, level: str = "info") -> None:
        self.events.append(text)
        self._fh.write(f"event {level} {text}\n")

    def flush(self) -> None:
        self._fh.flush()

    def close(self) -> None:
        self._fh.close()
        self.closed = True


def test_recording_plumbing(tmp_path: Path, cell: Cell, task: ServoTask) -> None:
    FakeRecorder.instances.clear()
    rec_dir = tmp_path / "rec"
    q = cell.q0
    f = task.model.features(q)
    with running(recordings_dir=rec_dir, recorder_factory=FakeRecorder, watchdog_s=30) as u, ServoClient(u) as c:
        a = c.create_session_full("paper-experiment")
        assert a["recording"] is True
        for k in range(5):
            c.step(a["id"], q, f, 0.1 * k)
        live = c.recording(a["id"], tmp_path / "live.rrd").read_text()
        assert [ln for ln in live.splitlines() if ln.startswith("step")] == [f"step {k} moving" for k in range(5)]
        assert FakeRecorder.instances[0].task.cell.name == "paper-experiment" and FakeRecorder.instances[0].session_id == a["id"]
        c.delete(a["id"])
        assert FakeRecorder.instances[0].closed and "session deleted" in FakeRecorder.instances[0].events
        assert (rec_dir / f"{a['id']}.rrd").is_file()  # ended sessions keep their recording
        done = c.recording(a["id"], tmp_path / "done.rrd").read_text()
        assert "session deleted" in done
        b = c.create_session("paper-experiment")
        c.step(b, q, f, 0.0)
        assert not FakeRecorder.instances[1].closed
    assert FakeRecorder.instances[1].closed and "session shutdown" in FakeRecorder.instances[1].events  # graceful shutdown
    with running() as u:  # no recordings directory
        with ServoClient(u) as c:
            sid = c.create_session("paper-experiment")
            with pytest.raises(ServiceError) as exc:
                c.recording(sid, tmp_path / "x.rrd")
            assert exc.value.status == 404 and "recording is disabled" in exc.value.message


def test_real_recording_is_a_readable_rrd(tmp_path: Path, cell: Cell, task: ServoTask) -> None:
    recording = pytest.importorskip("service.recording")
    with running(recordings_dir=tmp_path / "rec", recorder_factory="default") as u, ServoClient(u) as c:
        sid = c.create_session("paper-experiment")
        q = cell.q0.copy()
        for k in range(15):
            ans = c.step(sid, q, task.model.features(q), 0.1 * k)
            q = np.asarray(ans["q_ref"])
        live = c.recording(sid, tmp_path / "live.rrd")
        assert live.stat().st_size > 1000
        c.delete(sid)
        done = c.recording(sid, tmp_path / "done.rrd")
        assert done.stat().st_size >= live.stat().st_size
    snap = getattr(recording, "snapshot", None)
    if snap is not None:  # rerun itself can read both
        snap(live, tmp_path / "live-check.rrd")
        snap(done, tmp_path / "done-check.rrd")


# ===================================================================== operations
def test_metrics_openapi_and_health(url: str, client: ServoClient, task: ServoTask, cell: Cell) -> None:
    sid = client.create_session("paper-experiment")
    client.step(sid, cell.q0, task.model.features(cell.q0), 0.0)
    client.step(sid, cell.q0, task.desired, 0.1)  # converged
    m = client.metrics()
    for name in ("servoplan_steps_total", "servoplan_step_latency_seconds_bucket", "servoplan_solve_seconds_count",
                 'servoplan_stops_total{reason="converged"}', "servoplan_live_sessions", "servoplan_rejected_requests_total"):
        assert name in m, name
    client.delete(sid)
    spec = httpx.get(url + "/openapi.json").json()
    for p in ("/healthz", "/metrics", "/v1/roadmaps", "/v1/sessions", "/v1/sessions/{session_id}/step", "/v1/sessions/{session_id}", "/v1/sessions/{session_id}/recording"):
        assert p in spec["paths"], p
    assert spec["components"]["schemas"]["StepRequest"]["examples"]
    assert spec["components"]["schemas"]["SessionCreate"]["examples"]
    h = client.health()
    assert h["status"] == "ok"


def test_serve_refuses_public_bind_without_token(monkeypatch: pytest.MonkeyPatch) -> None:
    from typer.testing import CliRunner

    from clients.cli import app
    from service.settings import check_bind, is_loopback

    monkeypatch.delenv("SERVOPLAN_TOKEN", raising=False)
    r = CliRunner().invoke(app, ["serve", "--host", "0.0.0.0", "--port", str(_free_port())])
    assert r.exit_code == 2 and "SERVOPLAN_TOKEN" in r.output
    assert is_loopback("127.0.0.1") and is_loopback("localhost") and is_loopback("::1") and is_loopback("127.1.2.3")
    assert not is_loopback("0.0.0.0") and not is_loopback("10.0.0.1") and not is_loopback("example.org")
    check_bind("0.0.0.0", "t" * 16)  # with a token it may (of at least 16 characters: tests/test_hostile_clients.py)


def test_sim_cli_over_rest(url: str, tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from clients.cli import app

    out = tmp_path / "sim.json"
    r = CliRunner().invoke(app, ["sim", "paper-experiment", "--url", url, "--max-steps", "20", "--json", str(out)])
    assert r.exit_code == 1, r.output  # not converged in 20 steps: not a success, but no usage error
    summary = json.loads(out.read_text())
    assert summary["steps"] == 20 and summary["session_id"] and not any(summary["violations"].values())
    with ServoClient(url) as c:
        with pytest.raises(ServiceError):
            c.state(summary["session_id"])  # the sim deleted its session
    r = CliRunner().invoke(app, ["sim", "paper-experiment", "--url", url, "--controller", "ibvs"])
    assert r.exit_code == 2 and "only the DCC-certified MPC" in r.output
    r = CliRunner().invoke(app, ["sim", "paper-experiment", "--url", f"http://127.0.0.1:{_free_port()}"])
    assert r.exit_code == 2 and "cannot reach" in r.output


def test_recorder_never_shares_the_controllers_collision_world(tmp_path: Path) -> None:
    """The recorder runs in its own thread; FCL objects must not be shared with the servo."""
    from service.metrics import Metrics
    from service.roadmaps import RoadmapRegistry
    from service.schemas import SessionCreate
    from service.sessions import SessionManager

    FakeRecorder.instances.clear()
    mgr = SessionManager(Settings(recordings_dir=tmp_path), RoadmapRegistry(None), Metrics(), FakeRecorder)
    s = mgr.create(SessionCreate(cell="paper-experiment"))
    rec = FakeRecorder.instances[-1]
    assert rec.task is not s.task and rec.task.world is not s.task.world and rec.task.robot is not s.task.robot
    mgr.close_all()
    assert rec.closed


def test_step_answer_carries_the_execution_certificate(client: ServoClient, task: ServoTask) -> None:
    """boxes, valid_until and q_start in the answer; a session's [execution] override is used."""
    created = client.create_session_full("paper-experiment", execution={"command_latency_s": 0.02, "tracking_tolerance_rad": 0.001})
    assert created["execution"]["command_latency_s"] == 0.02 and created["execution"]["tracking_tolerance_rad"] == 0.001
    sid = created["id"]
    q = task.cell.q0
    ans = client.step(sid, q, np.asarray(_features(task, q)), 1.0)
    StepResponse.model_validate(ans)
    assert ans["status"] == "moving"
    assert ans["valid_until"] == pytest.approx(1.0 + 0.02 + created["dt"])
    lo, hi = np.array([b["lo"] for b in ans["boxes"]]), np.array([b["hi"] for b in ans["boxes"]])
    q_start, q_ref, qdot = np.array(ans["q_start"]), np.array(ans["q_ref"]), np.array(ans["qdot"])
    assert np.allclose(q_ref, q_start + created["dt"] * qdot, atol=1e-12)
    for p in (q, q_ref):
        assert np.any(np.all((lo <= p) & (p <= hi), axis=1))
    r = step_result_from_json(ans)
    assert r.boxes is not None and r.valid_until == ans["valid_until"] and r.q_start is not None
    client.delete(sid)


def test_body_limit_counts_a_body_whose_length_is_not_only_declared() -> None:
    """``BodyLimit`` passes a body straight through only when Content-Length is declared
    within the limit and no Transfer-Encoding is there (a parser that lets the encoding win
    would deliver more than declared): a declared 10 bytes with chunked framing and 5,000
    bytes is refused 413, and a plain declared body reaches the app."""
    import asyncio

    from service.app import BodyLimit

    seen: list[bytes] = []

    async def inner(scope, receive, send):  # noqa: ANN001, ANN202
        seen.append((await receive())["body"])
        await send({"type": "http.response.start", "status": 200, "headers": []})
        await send({"type": "http.response.body", "body": b""})

    def run(headers: list[tuple[bytes, bytes]], body: bytes) -> int:
        sent: list[dict] = []

        async def receive() -> dict:
            return {"type": "http.request", "body": body, "more_body": False}

        async def send(msg: dict) -> None:
            sent.append(msg)

        asyncio.run(BodyLimit(inner, limit=100)({"type": "http", "method": "POST", "headers": headers}, receive, send))
        return int(sent[0]["status"])

    assert run([(b"content-length", b"10"), (b"transfer-encoding", b"chunked")], b"x" * 5000) == 413
    assert run([(b"content-length", b"10")], b"x" * 10) == 200 and seen[-1] == b"x" * 10
    assert run([(b"transfer-encoding", b"chunked")], b"x" * 5000) == 413
