"""Fault tests against a real service on 127.0.0.1: what a cell controller sees when things go
wrong, and that every command the service still answers is safe.

(a) the cell controller stops calling: the watchdog halts the session; the next step is
    answered ``stopped``/``halted`` with a detail, and so is every later one (sticky);
    sending only rejected requests does not keep a session alive either;
(b) features vanish mid-run (all lost, then only 2, then 3, then flickering) and come back:
    fewer than 3 tracked points is a ``lost_features`` stop, 3 or more is not; never a 5xx;
    the episode still converges;
(c) measurements jump or go stale:
    - q jumps by 0.3 rad between steps (within the limits): the answer is certified from the
      *new* q (q_ref = q_new + dt·q̇, the segment from q_new is collision-free);
    - q jumps outside the limits (beyond the tolerance): 422, the session is unchanged;
    - the same measurement again (same t, a re-sent frame): answered like any step;
    - t going backwards (a stale or reordered frame): 422 "t must not decrease", the
      session unchanged, the next newer step answered normally;
    - a frozen camera (the same features while q moves): every answer still safe;
(d) the service is killed (SIGKILL) mid-session and restarted on the same port with the
    same roadmap and recording directories: while it is down the client gets a clear
    "cannot reach", afterwards a 404 that says sessions do not survive a restart; the killed
    session's recording is still readable (``rerun rrd print``), ``service.recording.snapshot``
    of it passes ``rerun rrd verify``; a new session from the robot's current q works;
(e) every ``moving`` answer in all of these obeys the safety invariant: |q̇| <= velocity
    limit, q_ref within the joint limits and equal to q + dt·q̇, the segment q -> q_ref
    collision-free under dense FCL sampling (at most 1 mm of point motion between samples,
    from ``Dcc.motion``), q_ref not touching an obstacle, the tracked features predicted in
    view; a stop has q̇ = 0 and a reason.
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from clients.client import RemoteServo, ServiceError, ServoClient
from sim.plant import Plant
from sim.episode import episode_ok, run_episode
from controller.task import ServoTask
from planner.cell import load_cell
from planner.dcc import Dcc
from clients.local_service import free_port
from serving import running
from service.settings import Settings

CELL = load_cell("paper-experiment")
TASK = ServoTask.from_cell(CELL)
ROBOT, WORLD, MODEL = TASK.robot, TASK.world, TASK.model
DCC = Dcc(WORLD)
RERUN = Path(sys.executable).parent / "rerun"
MIN_FEATURES = 3  # the controller's minimum of tracked points


# ------------------------------------------------------------------------- servers
def _free_port() -> int:
    return free_port()


def serve(settings: Settings | None = None, recorder_factory: Any = None) -> contextlib.AbstractContextManager[str]:
    """A real uvicorn serving ``create_app(settings)`` on 127.0.0.1 in a thread; yields its URL."""
    return running(settings, recorder_factory)


def _wait_up(url: str, proc: subprocess.Popen[bytes] | None = None, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while True:
        try:
            if httpx.get(url + "/healthz", timeout=1).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"the service exited with {proc.returncode}: {proc.stderr.read().decode(errors='replace') if proc.stderr else ''}")
        assert time.monotonic() < deadline, "server did not come up"
        time.sleep(0.05)


def _serve_process(port: int, roadmaps: Path, recordings: Path, env_extra: dict[str, str] | None = None) -> subprocess.Popen[bytes]:
    """``servoplan serve`` (the real entry point) as its own process."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("SERVOPLAN_")} | (env_extra or {})
    exe = Path(sys.executable).parent / "servoplan"
    cmd = [str(exe), "serve", "--host", "127.0.0.1", "--port", str(port), "--roadmaps", str(roadmaps), "--recordings", str(recordings),
           "--watchdog", "30", "--log-level", "warning"]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        _wait_up(f"http://127.0.0.1:{port}", proc)
    except AssertionError:
        proc.kill()  # never leave a service that did not come up running past the test
        proc.wait(10)
        raise
    return proc


def _children(pid: int) -> list[int]:
    """Process ids whose parent is ``pid`` (the service's worker processes, if any)."""
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(entry.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def _recorded_steps(rrd_print: str) -> int:
    """Steps in a recording: rows of its ``series/joints/q`` scalar chunks in ``rerun rrd print``."""
    rows = re.findall(r"with (\d+) rows .* - /series/joints/q - data columns: \[Scalars", rrd_print)
    return sum(int(n) for n in rows)


# -------------------------------------------------------------------- the invariant
class Tally:
    """Counts what the fault runs were answered, and re-checks every answer (e)."""

    def __init__(self) -> None:
        self.moving = 0
        self.stops: dict[str, int] = {}

    def check(self, q: Any, features: Any, status: str, reason: str, qdot: Any, q_ref: Any, q_start: Any = None, boxes: Any = None) -> None:
        q = np.asarray(q, dtype=float)
        features = np.asarray(features, dtype=float)
        qdot = np.asarray(qdot, dtype=float)
        q_ref = np.asarray(q_ref, dtype=float)
        assert reason != "internal_error", "the controller raised on this input"
        if status not in ("moving", "recovering"):
            assert np.all(qdot == 0.0), (status, reason, qdot)
            assert reason, status
            self.stops[reason] = self.stops.get(reason, 0) + 1
            return
        self.moving += 1
        assert np.all(np.abs(qdot) <= ROBOT.velocity_limit * (1 + 1e-9)), "velocity limit"
        if status == "moving":
            assert np.all(q_ref >= ROBOT.lower - 1e-12) and np.all(q_ref <= ROBOT.upper + 1e-12), "joint limits"
        q0 = np.asarray(q_start, dtype=float)  # the measured q (unclipped) extrapolated over the latency
        np.testing.assert_allclose(q_ref, q0 + TASK.dt * qdot, atol=1e-9, err_msg="q_ref is not q_start + dt·qdot")
        lo, hi = boxes
        for p in (q, q0, q_ref):
            assert np.any(np.all((lo <= p) & (p <= hi), axis=1)), "the certified boxes miss q, q_start or q_ref"
        # dense FCL sampling of q -> q_start -> q_ref: consecutive samples at most 1 mm of motion apart for any point of the robot
        for a, b in ((q, q0), (q0, q_ref)):
            n = max(2, int(np.ceil(float(DCC.motion(b - a).max()) / 1e-3)))
            Q = a + np.linspace(0.0, 1.0, n + 1)[:, None] * (b - a)
            assert not np.any(WORLD.collides(Q)), "the commanded motion collides"
        assert WORLD.distance(q_ref) > 0.0, "q_ref touches an obstacle"
        if status == "recovering":  # a retreat serves safety first: the image is not checked
            return
        tracked = np.all(np.isfinite(features), axis=1)
        uv = MODEL.features(q_ref) + np.where(tracked[:, None], features - MODEL.features(q0), 0.0)
        umin, umax, vmin, vmax = TASK.camera.bounds
        inside = (uv[:, 0] >= umin) & (uv[:, 0] <= umax) & (uv[:, 1] >= vmin) & (uv[:, 1] <= vmax) & (MODEL.depths(q_ref) > 0)
        assert np.all(inside[tracked]), "a tracked feature is predicted outside the image"

    def answer(self, q: Any, features: Any, ans: dict[str, Any]) -> dict[str, Any]:
        boxes = None if not ans.get("boxes") else (np.array([b["lo"] for b in ans["boxes"]]), np.array([b["hi"] for b in ans["boxes"]]))
        self.check(q, features, ans["status"], ans["reason"], ans["qdot"], ans["q_ref"], ans.get("q_start"), boxes)
        return ans


def _in_view(q: np.ndarray, border: float = 30.0) -> bool:
    uv = MODEL.features(q)
    umin, umax, vmin, vmax = TASK.camera.bounds
    return bool(np.all((uv[:, 0] > umin + border) & (uv[:, 0] < umax - border) & (uv[:, 1] > vmin + border) & (uv[:, 1] < vmax - border))
                and np.all(MODEL.depths(q) > 0.05))


@pytest.fixture(scope="module")
def url() -> Iterator[str]:
    with serve(Settings(watchdog_s=30.0)) as u:
        yield u


# ===================================================================== (a) watchdog
def test_watchdog_halts_a_silent_cell_controller(tmp_path: Path) -> None:
    tally = Tally()
    with serve(Settings(watchdog_s=0.3, recordings_dir=tmp_path / "rec"), recorder_factory="default") as u, ServoClient(u) as c:
        sid = c.create_session(CELL.name)
        plant = Plant.from_cell(CELL)
        for _ in range(5):
            q, f, t = plant.measure()
            ans = tally.answer(q, f, c.step(sid, q, f, t))
            assert ans["status"] == "moving", ans
            plant.apply(ans["qdot"])
        time.sleep(0.9)  # the cell controller goes silent for three watchdog periods
        state = c.state(sid)
        assert state["state"] == "halted" and "watchdog" in state["halted_detail"], state  # halted by the sweep, without a step
        q, f, t = plant.measure()
        ans = tally.answer(q, f, c.step(sid, q, f, t))
        assert ans["status"] == "stopped" and ans["reason"] == "halted", ans
        assert "no step for" in ans["detail"] and "watchdog 0.3 s" in ans["detail"] and "create a new session" in ans["detail"], ans
        assert ans["q_ref"] == [float(x) for x in q] and ans["region"] is None
        ans = tally.answer(q, f, c.step(sid, q, f, t + 1.0))
        assert ans["reason"] == "halted"  # sticky: contact was lost, the robot must stop
        # the halt closed the recording: a complete file rerun verifies as it is
        rec = c.recording(sid, tmp_path / "halted.rrd")
        r = subprocess.run([str(RERUN), "rrd", "verify", str(rec)], capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stderr

        # a controller that only sends requests the service rejects does not keep its session alive
        sid2 = c.create_session(CELL.name)
        q, f, t = plant.measure()
        t_end = time.monotonic() + 0.9
        while time.monotonic() < t_end:
            with pytest.raises(ServiceError) as exc:
                c.step(sid2, q[:5], f, t)
            assert exc.value.status == 422
            time.sleep(0.05)
        ans = tally.answer(q, f, c.step(sid2, q, f, t))
        assert ans["status"] == "stopped" and ans["reason"] == "halted", ans
    assert tally.moving == 5 and tally.stops == {"halted": 3}


# ========================================================== (b) features vanish
class FlakyCamera(Plant):
    """The plant, with a camera that loses points on a schedule: ``keep(step)`` is how many
    points (the first ones) are still tracked at that step, None for all that are visible."""

    keep: Any = staticmethod(lambda k: None)
    sent: tuple[np.ndarray, np.ndarray] | None = None

    def measure(self) -> tuple[np.ndarray, np.ndarray, float]:
        q, f, t = super().measure()
        n = self.keep(self.steps)
        if n is not None:
            f[n:] = np.nan
        self.sent = (q, f)
        return q, f, t


def _vanishing(k: int) -> int | None:
    if 8 <= k < 16:
        return 0  # the target is gone (occluded)
    if 16 <= k < 20:
        return 2  # two points: too few
    if 20 <= k < 28:
        return 3  # three points: enough
    if 28 <= k < 36:
        return 0 if k % 2 else None  # flickering
    return None


def test_features_vanish_mid_run_and_come_back(url: str) -> None:
    tally = Tally()
    by_kept: dict[str, dict[str, int]] = {}
    with ServoClient(url) as c:
        remote = RemoteServo(c, CELL.name)
        plant = FlakyCamera.from_cell(CELL, noise_px=0.3, seed=3)
        plant.keep = _vanishing

        def on_step(k: int, r: Any, p: FlakyCamera) -> None:
            assert p.sent is not None
            q, f = p.sent
            tally.check(q, f, r.status, r.reason, r.qdot, r.q_ref, r.q_start, r.boxes)
            tracked = int(np.all(np.isfinite(f), axis=1).sum())
            key = f"{r.status}:{r.reason}"
            bucket = by_kept.setdefault("<3" if tracked < MIN_FEATURES else ">=3", {})
            bucket[key] = bucket.get(key, 0) + 1
            if tracked < MIN_FEATURES:
                assert r.status == "stopped" and r.reason == "lost_features", (k, tracked, key)
                assert f"{tracked} features tracked" in r.extra["detail"]
            else:
                assert r.reason != "lost_features", (k, tracked, key)
            if 20 <= k < 28:  # three points steer on: the service keeps moving with them
                assert r.status == "moving", (k, key)

        res = run_episode(remote, plant, max_steps=1200, on_step=on_step)
        remote.close()
    summary = {k: v for k, v in res.items() if k != "history"}
    print(f"features vanish: {summary['steps']} steps, answers by tracked points {by_kept}, "
          f"converged {summary['converged']} at {summary['final_error_px']:.2f} px, violations {summary['violations']}")
    assert episode_ok(summary), summary
    assert by_kept["<3"].get("stopped:lost_features", 0) == 8 + 4 + 4
    assert tally.moving > 100


# ============================================================ (c) jumps and stale
def _jump(q: np.ndarray, exclude: set[int], size: float = 0.3) -> tuple[np.ndarray, int]:
    """A jump of ``size`` rad of one joint (not in ``exclude``) from q that stays within the
    limits, keeps the target in view and the robot clear of obstacles (what a glitching
    encoder, or a push, could report)."""
    for j in range(ROBOT.dof):
        if j in exclude:
            continue
        for sign in (1.0, -1.0):
            q1 = q.copy()
            q1[j] += sign * size
            if np.all(q1 >= ROBOT.lower) and np.all(q1 <= ROBOT.upper) and _in_view(q1, 15.0) and WORLD.distance(q1) > 0.02:
                return q1, j
    raise AssertionError("no admissible jump found")


def test_measurements_jump_or_go_stale(url: str) -> None:
    tally = Tally()
    dt = TASK.dt
    with ServoClient(url) as c:
        sid = c.create_session(CELL.name)
        q = CELL.q0.copy()
        t = 0.0
        # warm up: a normal run, then a 0.3 rad jump of the measured joints between two steps
        for _ in range(8):
            f = MODEL.features(q)
            ans = tally.answer(q, f, c.step(sid, q, f, t))
            q, t = np.asarray(ans["q_ref"]), t + dt
        jumped: list[int] = []
        for _ in range(2):
            q_new, j = _jump(q, set(jumped))
            f = MODEL.features(q_new)
            ans = tally.answer(q_new, f, c.step(sid, q_new, f, t))  # certified from the NEW q (q_ref = q_new + dt·qdot)
            assert ans["status"] == "moving", ans
            assert np.abs(np.asarray(ans["q_ref"]) - q_new).max() < 0.3  # a step from q_new, not from where the robot was
            jumped.append(j)
            q, t = np.asarray(ans["q_ref"]), t + dt
            for _ in range(3):
                f = MODEL.features(q)
                ans = tally.answer(q, f, c.step(sid, q, f, t))
                q, t = np.asarray(ans["q_ref"]), t + dt

        # a jump outside the limits by more than the tolerance: rejected, the session unchanged
        before = c.state(sid)
        q_bad = q.copy()
        q_bad[0] = ROBOT.upper[0] + 0.3
        with pytest.raises(ServiceError) as exc:
            c.step(sid, q_bad, MODEL.features(q), t)
        assert exc.value.status == 422 and "joint 1" in exc.value.message
        assert c.state(sid)["steps"] == before["steps"] and c.state(sid)["last"] == before["last"]

        # the same measurement twice (a re-sent frame, same t): answered like any step, from the q it carries
        f = MODEL.features(q)
        a1 = tally.answer(q, f, c.step(sid, q, f, t))
        a2 = tally.answer(q, f, c.step(sid, q, f, t))
        assert a2["step"] == a1["step"] + 1 and a1["status"] == a2["status"] == "moving"
        q_last, t_last = q, t
        q, t = np.asarray(a2["q_ref"]), t + dt

        # t going backwards (a stale or reordered frame): 422, the session unchanged
        before = c.state(sid)
        for t_old in (t_last - dt, t_last - 1e-6, -1.0):
            with pytest.raises(ServiceError) as exc:
                c.step(sid, q_last, MODEL.features(q_last), t_old)
            assert exc.value.status == 422 and exc.value.code == "validation", exc.value
            assert "t must not decrease" in exc.value.message and "earlier than the last step's t" in exc.value.message, exc.value.message
        after = c.state(sid)
        assert after["steps"] == before["steps"] and after["last"] == before["last"] and after["state"] == "active"
        ans = tally.answer(q, MODEL.features(q), c.step(sid, q, MODEL.features(q), t))  # the newer frame is fine
        assert ans["status"] == "moving", ans
        q, t = np.asarray(ans["q_ref"]), t + dt

        # a frozen camera: the same features while the robot moves on
        frozen = MODEL.features(q)
        for _ in range(6):
            ans = tally.answer(q, frozen, c.step(sid, q, frozen, t))
            if ans["status"] == "moving":
                q = np.asarray(ans["q_ref"])
            t += dt
        # and the camera recovers: servoing goes on
        for _ in range(5):
            f = MODEL.features(q)
            ans = tally.answer(q, f, c.step(sid, q, f, t))
            q, t = np.asarray(ans["q_ref"]), t + dt
        assert ans["status"] == "moving", ans
        c.delete(sid)
    print(f"jumps/stale: {tally.moving} moving answers re-checked, stops {tally.stops}")
    assert len(jumped) == 2 and tally.moving >= 30


# ====================================================== (d) restart mid-session
RESTARTS = {
    # a crash of a service with two worker processes (`--workers 2`): the HTTP process is
    # killed, its workers must not outlive it
    "crash": (signal.SIGKILL, {"SERVOPLAN_WORKERS": "2"}, 2),
    # the same crash of the service as `servoplan serve` starts it by default (one process:
    # sessions in the HTTP process)
    "crash-single": (signal.SIGKILL, {"SERVOPLAN_WORKERS": "1"}, 0),
    # a graceful restart of the default service (SIGTERM: every recording is closed, so the
    # file verifies as it is)
    "graceful": (signal.SIGTERM, {}, 0),
}


@pytest.mark.parametrize("how", list(RESTARTS))
def test_service_restarted_mid_session(tmp_path: Path, how: str) -> None:
    sig, env_extra, n_workers = RESTARTS[how]
    from planner.roadmap import build_roadmap
    from service.recording import snapshot

    roadmaps, recordings = tmp_path / "roadmaps", tmp_path / "recordings"
    build_roadmap(CELL, milestones=30, seed=1).save(roadmaps / "exp30.npz")
    recordings.mkdir()
    port = _free_port()
    url = f"http://127.0.0.1:{port}"
    tally = Tally()
    procs: list[subprocess.Popen[bytes]] = []
    workers: list[int] = []
    try:
        first = _serve_process(port, roadmaps, recordings, env_extra)
        procs.append(first)
        with ServoClient(url) as c:
            listing = c.roadmaps()
            assert [r["id"] for r in listing] == ["exp30"]
            sid = c.create_session(CELL.name, roadmap="exp30")
            plant = Plant.from_cell(CELL)

            def step_plant(session: str) -> dict[str, Any]:
                q, f, t = plant.measure()
                ans = tally.answer(q, f, c.step(session, q, f, t))
                plant.apply(ans["qdot"])
                return ans

            for _ in range(20):
                assert step_plant(sid)["status"] == "moving"
            time.sleep(0.6)  # past the recorder's batch period: the 20 steps so far are written and flushed
            for _ in range(3):
                step_plant(sid)

            # the service goes down: killed (no shutdown, no recording closed) or stopped gracefully
            workers = _children(first.pid)
            # the worker processes are there to outlive (or not): at least n_workers children
            assert len(workers) >= n_workers, f"expected {n_workers} worker processes of the service, found {workers}"
            first.send_signal(sig)
            first.wait(30)
            deadline = time.monotonic() + 15
            while any(_alive(w) for w in workers) and time.monotonic() < deadline:
                time.sleep(0.1)
            assert not any(_alive(w) for w in workers), f"worker processes {workers} outlived the service"

            # while it is down: a clear "cannot reach", not a hang
            q, f, t = plant.measure()
            with pytest.raises(ServiceError) as exc:
                c.step(sid, q, f, t)
            assert exc.value.status == 0 and "cannot reach" in exc.value.message

            # restarted on the same port with the same directories
            procs.append(_serve_process(port, roadmaps, recordings, env_extra))
            with pytest.raises(ServiceError) as exc:
                c.step(sid, q, f, t)
            assert exc.value.status == 404 and exc.value.code == "not_found", exc.value
            assert "no session" in exc.value.message and "do not survive a restart" in exc.value.message, exc.value.message
            with pytest.raises(ServiceError) as exc:
                c.state(sid)
            assert exc.value.status == 404
            assert c.roadmaps() == listing  # the same roadmaps, verified and served again
            # the lost session's recording is still served by its id, from the recordings directory
            served = c.recording(sid, tmp_path / "served-after-restart.rrd")
            assert served.read_bytes() == (recordings / f"{sid}.rrd").read_bytes()

            # the cell controller starts over from where the robot is: a new session, certified commands
            sid2 = c.create_session(CELL.name, roadmap="exp30", q0=plant.q)
            for _ in range(10):
                assert step_plant(sid2)["status"] == "moving"
            c.delete(sid2)

        # the lost session's recording: rerun reads it as it is, and a snapshot of it verifies
        rec = recordings / f"{sid}.rrd"
        assert rec.is_file() and rec.stat().st_size > 1000
        r = subprocess.run([str(RERUN), "rrd", "print", str(rec)], capture_output=True, text=True, timeout=60)
        assert r.returncode == 0 and r.stdout.strip(), r.stderr
        recorded = _recorded_steps(r.stdout)
        # a crash loses at most the steps answered in its last half second (service/record_worker.py:
        # the 3 steps after the pause, here); a graceful shutdown loses nothing
        assert recorded == 23 if sig == signal.SIGTERM else 20 <= recorded <= 23, recorded
        r = subprocess.run([str(RERUN), "rrd", "verify", str(rec)], capture_output=True, text=True, timeout=60)
        raw_verifies = r.returncode == 0
        # a graceful shutdown closed the recording; after a crash the restarted service repaired it
        assert raw_verifies, r.stderr
        snap = snapshot(rec, tmp_path / "killed-snapshot.rrd")
        r = subprocess.run([str(RERUN), "rrd", "verify", str(snap)], capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stderr
        r = subprocess.run([str(RERUN), "rrd", "stats", str(snap)], capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stderr
        print(f"restart ({how}): {len(workers)} child process(es) of the service, recording {rec.stat().st_size} bytes readable "
              f"with {recorded} of 23 steps "
              f"(raw file verifies: {raw_verifies}), snapshot verified; {tally.moving} moving answers re-checked")
    finally:
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
                try:
                    p.wait(20)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait(5)
        for w in workers:  # never leave an orphan behind, even when the test failed
            if _alive(w):
                os.kill(w, signal.SIGKILL)
    assert tally.moving >= 30
