"""Recordings read back with rerun's own tools: entities, one entry per step, crash safety, isolation."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time
import urllib.request
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

from sim.plant import Plant
from clients.replay import rerun_executable, start_viewer, stop_viewer, wait_for_port
from sim.episode import run_episode
from controller.mpc_servo import MpcServo
from controller.task import ServoTask
from planner.cell import load_cell
from service.recording import SessionRecorder, snapshot

CHUNK = re.compile(r"with (\d+) rows .* - (/\S+) - data columns")
os.environ.setdefault("RERUN_ANALYTICS", "0")


def rows_per_entity(path: Path) -> tuple[dict[str, int], set[str]]:
    """Rows per entity path and the recording ids, from ``rerun rrd print``."""
    out = subprocess.run([rerun_executable(), "rrd", "print", str(path)], capture_output=True, text=True, check=True).stdout
    rows: dict[str, int] = defaultdict(int)
    for m in CHUNK.finditer(out):
        rows[m.group(2)] += int(m.group(1))
    ids = set(re.findall(r'Recording,\s*"servoplan",\s*"([^"]+)"', out))
    return rows, ids


def verify(path: Path) -> None:
    r = subprocess.run([rerun_executable(), "rrd", "verify", str(path)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


@pytest.fixture(scope="module")
def task() -> ServoTask:
    return ServoTask.from_cell(load_cell("paper-experiment"))


def record(task: ServoTask, path: Path, session_id: str, steps: int) -> SessionRecorder:
    rec = SessionRecorder(path, task, session_id)
    plant = Plant.from_cell(task.cell, world=task.world)
    last: dict[str, np.ndarray] = {}

    def on_step(k, r, p):  # noqa: ANN001, ANN202
        rec.log_step(k, last["t"], last["q"], last["f"], r)

    class Recording(MpcServo):
        def step(self, q, features, t=0.0, features_t=None):  # noqa: ANN001, ANN201
            last.update(q=q, f=features, t=t)
            return super().step(q, features, t, features_t)

    run_episode(Recording(task), plant, max_steps=steps, on_step=on_step)
    return rec


def test_recording_contents(task: ServoTask, tmp_path: Path) -> None:
    path = tmp_path / "a.rrd"
    rec = record(task, path, "session-a", 30)
    rec.close()
    verify(path)
    rows, ids = rows_per_entity(path)
    assert ids == {"session-a"}
    expected = ["/image/bounds", "/image/desired", "/image/features", "/image/prediction", "/world/obstacles/box", "/world/target",
                "/world/robot", "/world/camera", "/world/camera/image", "/world/prediction", "/series/servo/error_px",
                "/series/servo/cost", "/series/servo/solve_ms", "/series/servo/clearance_m", "/series/servo/iterations", "/log"]
    expected += ["/series/joints/q", "/series/joints/limits", "/series/joints/box_lo", "/series/joints/box_hi", "/series/velocity/qd", "/series/velocity/limits"]
    missing = [e for e in expected if e not in rows]
    assert not missing, missing
    steps = 31  # 30 commands executed plus the final measurement's step
    for series in ("/series/servo/error_px", "/world/robot", "/image/features"):
        assert rows[series] == steps, (series, rows[series])
    for series in ("/series/joints/q", "/series/velocity/qd"):  # plus one static row of line names
        assert rows[series] == steps + 1, (series, rows[series])


def test_killed_writer_leaves_a_readable_file(tmp_path: Path) -> None:
    path = tmp_path / "killed.rrd"
    script = f"""
import sys, time
sys.path.insert(0, {str(Path(__file__).parent)!r})
from test_recording import record
from controller.task import ServoTask
from planner.cell import load_cell
task = ServoTask.from_cell(load_cell("paper-experiment"))
print("ready", flush=True)
record(task, __import__("pathlib").Path({str(path)!r}), "killed", 100000)
"""
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "ready"
    time.sleep(4.0)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    rows, _ = rows_per_entity(path)  # readable as it is (no footer: the writer died)
    assert rows["/series/servo/error_px"] > 10
    fixed = snapshot(path, tmp_path / "snapshot.rrd")
    verify(fixed)
    assert rows_per_entity(fixed)[0]["/series/servo/error_px"] == rows["/series/servo/error_px"]


def test_concurrent_recordings_do_not_mix(task: ServoTask, tmp_path: Path) -> None:
    paths = {sid: tmp_path / f"{sid}.rrd" for sid in ("left", "right")}
    lengths = {"left": 12, "right": 20}
    recs: dict[str, SessionRecorder] = {}

    def go(sid: str) -> None:
        recs[sid] = record(task, paths[sid], sid, lengths[sid])

    threads = [threading.Thread(target=go, args=(sid,)) for sid in paths]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for sid, rec in recs.items():
        rec.close()
        verify(paths[sid])
        rows, ids = rows_per_entity(paths[sid])
        assert ids == {sid}
        assert rows["/series/servo/error_px"] == lengths[sid] + 1


def test_web_replay_serves_on_loopback(task: ServoTask, tmp_path: Path) -> None:
    path = tmp_path / "web.rrd"
    record(task, path, "web", 5).close()
    import socket

    ports = []
    for _ in range(2):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            ports.append(s.getsockname()[1])
    proc = start_viewer(path, web=True, web_port=ports[0], grpc_port=ports[1])
    try:
        assert wait_for_port(ports[0]), "web viewer did not start"
        with urllib.request.urlopen(f"http://127.0.0.1:{ports[0]}/", timeout=5) as r:
            assert r.status == 200
        out = subprocess.run(["ss", "-ltn"], capture_output=True, text=True).stdout
        listening = [line for line in out.splitlines() if f":{ports[0]} " in line]
        assert listening and all("127.0.0.1" in line for line in listening)
    finally:
        stop_viewer(proc)


def test_every_obstacle_kind_is_drawn(tmp_path: Path) -> None:
    import tomllib
    from importlib import resources

    import rerun as rr

    from planner.cell import parse_cell
    from service.recording import log_obstacles

    data = tomllib.loads(resources.files("planner.cells").joinpath("paper_experiment.toml").read_text())
    data["obstacles"] += [
        {"name": "ball", "shape": "sphere", "size": [0.05], "pose": {"xyz": [0.3, 0.3, 0.3], "rot": ""}},
        {"name": "post", "shape": "cylinder", "size": [0.03, 0.2], "pose": {"xyz": [0.3, -0.3, 0.3], "rot": "Rx(30)"}},
        {"name": "bar", "shape": "capsule", "size": [0.02, 0.3], "pose": {"xyz": [-0.3, 0.3, 0.3], "rot": "Ry(90)"}},
    ]
    cell = parse_cell(data, "kinds")
    path = tmp_path / "kinds.rrd"
    rec = rr.RecordingStream("servoplan", recording_id="kinds")
    rec.save(str(path))
    log_obstacles(rec, cell.obstacles)
    rec.flush()
    rec.disconnect()
    verify(path)
    rows, _ = rows_per_entity(path)
    assert {"/world/obstacles/box", "/world/obstacles/sphere", "/world/obstacles/cylinder", "/world/obstacles/capsule"} <= set(rows)


# ------------------------------------------------------------- the recorder queue


def recorded_steps(path: Path, entity: str = "/series/servo/error_px") -> list[int]:
    """The ``step`` timeline values of ``entity``'s rows in a recording, read with rerun."""
    import warnings

    from rerun.chunk import RrdReader

    steps: list[int] = []
    with warnings.catch_warnings():  # a live file has no footer yet: rerun reads it whole
        warnings.simplefilter("ignore")
        chunks = RrdReader(path).stream().to_chunks()
    for chunk in chunks:
        if chunk.entity_path == entity and not chunk.is_static:
            steps += chunk.to_record_batch().column("step").to_pylist()
    return sorted(steps)


def test_served_recordings_hold_every_step_after_a_clean_shutdown(tmp_path: Path) -> None:
    """Through a real service: a session deleted after 40 steps and one still live when the
    service shuts down (lifespan) each have a finished file with every answered step, in
    order, none dropped; the session state says how many were dropped (0)."""
    sys.path.insert(0, str(Path(__file__).parent))
    from serving import running

    from clients.client import ServoClient

    cell = load_cell("paper-experiment")
    task = ServoTask.from_cell(cell)
    n = {"deleted": 40, "live": 25}
    ids: dict[str, str] = {}
    with running(recordings_dir=tmp_path / "rec", recorder_factory="default", watchdog_s=60) as url, ServoClient(url) as c:
        for name, steps in n.items():
            ids[name] = c.create_session("paper-experiment")
            q = cell.q0.copy()
            for k in range(steps):
                ans = c.step(ids[name], q, task.model.features(q), 0.05 * k)
                q = np.asarray(ans["q_ref"])
        for name in n:
            assert c.state(ids[name])["recording_dropped"] == 0
        c.delete(ids["deleted"])  # the other one is closed by the shutdown
    for name, steps in n.items():
        path = tmp_path / "rec" / f"{ids[name]}.rrd"
        verify(path)  # footer written: closed, not cut off
        for entity in ("/series/servo/error_px", "/series/joints/q", "/world/robot", "/image/features"):
            assert recorded_steps(path, entity) == list(range(steps)), (name, entity)


def test_a_live_sessions_recording_is_served_finished_and_verifiable(tmp_path: Path) -> None:
    """``GET /v1/sessions/{id}/recording`` while the session still steps: a snapshot with a
    footer (``rerun rrd verify`` passes) holding every step answered so far, and the session
    goes on recording after it."""
    sys.path.insert(0, str(Path(__file__).parent))
    from serving import running

    from clients.client import ServoClient

    cell = load_cell("paper-experiment")
    task = ServoTask.from_cell(cell)
    with running(recordings_dir=tmp_path / "rec", recorder_factory="default", watchdog_s=60) as url, ServoClient(url) as c:
        sid = c.create_session("paper-experiment")
        q = cell.q0.copy()
        for k in range(12):
            if k == 8:
                snap = c.recording(sid, tmp_path / "live.rrd")
                verify(snap)
                assert recorded_steps(snap) == list(range(8))
            q = np.asarray(c.step(sid, q, task.model.features(q), 0.05 * k)["q_ref"])
        c.delete(sid)
    path = tmp_path / "rec" / f"{sid}.rrd"
    verify(path)
    assert recorded_steps(path) == list(range(12))


def _rows(task: ServoTask, steps: int) -> list[tuple]:
    rows: list[tuple] = []

    class Keep:
        def log_step(self, *row) -> None:  # noqa: ANN002
            rows.append(row)

    plant = Plant.from_cell(task.cell, world=task.world)
    last: dict[str, np.ndarray] = {}

    class Recording(MpcServo):
        def step(self, q, features, t=0.0, features_t=None):  # noqa: ANN001, ANN201
            last.update(q=np.copy(q), f=np.copy(features), t=t)
            return super().step(q, features, t, features_t)

    keep = Keep()
    run_episode(Recording(task), plant, max_steps=steps, on_step=lambda k, r, p: keep.log_step(k, last["t"], last["q"], last["f"], r))
    return rows


def test_a_full_queue_drops_the_newest_steps_counts_them_and_never_blocks(task: ServoTask, tmp_path: Path) -> None:
    """Overflow policy: with room for 5 rows and a writer that has not woken yet, steps 5-11
    are refused at once (counted), 0-4 are written on close, in order."""
    from service.record_worker import RecorderWorker

    rows = _rows(task, 11)
    assert len(rows) == 12
    path = tmp_path / "full.rrd"
    drops: list[int] = []
    worker = RecorderWorker(SessionRecorder(path, task, "full"), "full", path, maxsize=5, period_s=60.0, on_drop=lambda: drops.append(1))
    t0 = time.monotonic()
    taken = [worker.log_step(*row) for row in rows]
    assert time.monotonic() - t0 < 5.0  # never waits for the writer (generous: not a timing test)
    assert taken == [True] * 5 + [False] * 7 and worker.dropped == 7 and len(drops) == 7
    worker.close()
    verify(path)
    assert recorded_steps(path) == [0, 1, 2, 3, 4]
    assert worker.log_step(*rows[0]) is False  # closed: refused, not queued


def test_the_writer_batches_and_a_failed_row_still_finishes_the_file(task: ServoTask, tmp_path: Path) -> None:
    """The writer takes what was queued as one batch; a row rerun cannot take (a result of
    the wrong type) stops the recording's further steps but close() still writes the footer."""
    from service.record_worker import RecorderWorker

    rows = _rows(task, 9)
    path = tmp_path / "batch.rrd"
    rec = SessionRecorder(path, task, "batch")
    worker = RecorderWorker(rec, "batch", path, period_s=60.0)
    for row in rows[:6]:
        worker.log_step(*row)
    with worker.pause() as ok:  # wakes the writer: everything queued is written, flushed
        assert ok and worker.written == 6
        assert recorded_steps(path) == list(range(6))  # on disk while the session is live
    worker.log_step(6, 0.6, rows[6][2], rows[6][3], "not a StepResult")
    worker.close()
    assert worker.failed is not None and "AttributeError" in worker.failed
    verify(path)
    assert recorded_steps(path) == list(range(6))


def test_a_recorder_of_five_row_elements_still_gets_every_step(tmp_path: Path) -> None:
    """A recorder whose ``log_step`` predates the capture time (five parameters, no
    ``log_steps``) gets rows of five and records every step; one that takes ``features_t``
    gets it."""
    from service.record_worker import RecorderWorker

    class Five:
        def __init__(self) -> None:
            self.rows: list[tuple] = []

        def log_step(self, step_index, t, q, features, result) -> None:  # noqa: ANN001
            self.rows.append((step_index, t))

        def close(self) -> None:
            pass

    class Six(Five):
        def log_step(self, step_index, t, q, features, result, features_t=None) -> None:  # noqa: ANN001
            self.rows.append((step_index, features_t))

    for recorder, want in ((Five(), [(k, 0.1 * k) for k in range(4)]), (Six(), [(k, 0.1 * k - 0.03) for k in range(4)])):
        worker = RecorderWorker(recorder, "old", tmp_path / "x.rrd", period_s=60.0)
        for k in range(4):
            worker.log_step(k, 0.1 * k, None, None, None, 0.1 * k - 0.03)
        worker.close()
        assert worker.failed is None and recorder.rows == want


def test_a_roadmap_session_records_its_corridor(tmp_path: Path) -> None:
    """A corridor planned at creation (as the service does) is in the recording: its
    waypoints as tool positions (``world/corridor/waypoints``, equal to the forward
    kinematics of the joint waypoints), the joint waypoints in the log, and the box in use
    at every step that names one (``series/corridor/box``), read back with rerun."""
    import warnings

    import pyarrow as pa
    from rerun.chunk import RrdReader

    from controller.step import MOVING
    from planner.dcc import Dcc
    from planner.ik import goal_configuration
    from planner.regions import Regions
    from planner.roadmap import Roadmap
    from sim.plant import controller_cell, make_plant

    cell = controller_cell(load_cell("a465-post"), "ideal")
    task = ServoTask.from_cell(cell)
    rm = Roadmap.load(Path(__file__).parent / "data" / "roadmaps" / "a465-post-corridor.npz", cell)
    servo = MpcServo(task, Regions(Dcc(task.world), rm), goal_q=goal_configuration(cell, robot=task.robot, world=task.world).q)
    corridor = servo.plan(cell.q0)
    assert corridor is not None and corridor.milestones
    path = tmp_path / "corridor.rrd"
    rec = SessionRecorder(path, task, "corridor")
    plant = make_plant(cell, "ideal", world=task.world)
    boxes = []
    for k in range(12):
        q, f, t = plant.measure()
        r = servo.step(q, f, t)
        rec.log_step(k, t, q, f, r)
        if "corridor_box" in r.extra:
            boxes.append((k, r.extra["corridor_box"]))
        plant.apply(r.qdot, plant.dt, q_ref=r.q_ref if r.status in MOVING else None)
    rec.close()
    verify(path)
    assert boxes, "the first steps follow the corridor"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        chunks = RrdReader(path).stream().to_chunks()
    got: dict[str, list] = defaultdict(list)
    for chunk in chunks:
        if chunk.is_static:
            continue
        batch = chunk.to_record_batch()
        for field in batch.schema:
            if not pa.types.is_timestamp(field.type):
                got[f"{chunk.entity_path}:{field.name}"] += batch.column(field.name).to_pylist()
    key = next(k for k in got if k.startswith("/world/corridor/waypoints:") and k.endswith("positions"))
    tool = np.array(got[key][0])
    np.testing.assert_allclose(tool, task.robot.fk(corridor.waypoints)[:, :3, 3], atol=1e-6)
    key = next(k for k in got if k.startswith("/series/corridor/box:") and "scalars" in k.lower())
    steps = got["/series/corridor/box:step"]
    recorded = sorted(zip(steps, [float(np.ravel(v)[0]) for v in got[key]]))
    assert recorded == [(k, float(b)) for k, b in boxes]
    texts = [str(x) for k, v in got.items() if k.startswith("/log:") and "text" in k.lower() for x in v]
    assert any(f"corridor of {len(corridor.waypoints)} waypoints" in x for x in texts), texts[:5]


def test_a_step_s_image_capture_time_is_recorded(tmp_path: Path) -> None:
    """Through a real service: the steps that send ``features_t`` have it in the recording
    (``inputs/features_t``, on those steps only, the exact value); the others have none."""
    import warnings

    from rerun.chunk import RrdReader

    sys.path.insert(0, str(Path(__file__).parent))
    from serving import running

    from clients.client import ServoClient

    cell = load_cell("paper-experiment")
    task = ServoTask.from_cell(cell)
    sent: dict[int, float] = {}
    with running(recordings_dir=tmp_path / "rec", recorder_factory="default", watchdog_s=60) as url, ServoClient(url) as c:
        sid = c.create_session("paper-experiment")
        q = cell.q0.copy()
        for k in range(12):
            t = 0.1 * k
            features_t = t - 0.0333 * (k % 3) if k % 2 == 0 else None
            if features_t is not None:
                sent[k] = features_t
            ans = c.step(sid, q, task.model.features(q), t, features_t)
            q = np.asarray(ans["q_ref"])
        c.delete(sid)
    path = tmp_path / "rec" / f"{sid}.rrd"
    got: dict[int, float] = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        chunks = RrdReader(path).stream().to_chunks()
    for chunk in chunks:
        if chunk.entity_path == "/inputs/features_t" and not chunk.is_static:
            batch = chunk.to_record_batch()
            scalars = [c for c in batch.schema.names if "Scalars" in c or "scalars" in c]
            for step, value in zip(batch.column("step").to_pylist(), batch.column(scalars[0]).to_pylist()):
                got[int(step)] = float(value[0] if isinstance(value, list) else value)
    assert got == sent


@pytest.mark.parametrize("content", [b"", b"garbage\n", b"RRF", "header"])
def test_replay_refuses_a_file_that_is_not_a_recording_with_its_name(tmp_path: Path, content: bytes | str) -> None:
    """``servoplan replay FILE`` on an empty file, on text, on a cut header: exit 2 and a
    message naming the file, no viewer started (rerun's ``rrd verify`` passes all but the first: "0 files verified")."""
    from typer.testing import CliRunner

    from clients.cli import app

    bad = tmp_path / "bad.rrd"
    if content == "header":  # a real recording's first 100 bytes
        whole = tmp_path / "whole.rrd"
        rec = SessionRecorder(whole, ServoTask.from_cell(load_cell("paper-experiment")), "whole")
        rec.close()
        content = whole.read_bytes()[:100]
    bad.write_bytes(content)
    r = CliRunner().invoke(app, ["replay", str(bad), "--web", "--web-port", "1", "--grpc-port", "1"])
    assert r.exit_code == 2, r.output
    assert "bad.rrd" in r.output and ("not a rerun recording" in r.output or "not a readable rerun recording" in r.output), r.output


def test_check_recording_names_a_missing_footer_so_replay_opens_a_live_copy(tmp_path: Path) -> None:
    """A recording still being written has no footer: rerun's verify fails on it with a summary
    line that names nothing; ``check_recording`` returns the line that says "footer", which
    ``servoplan replay`` lets through (the viewer reads such a file)."""
    from clients.replay import check_recording

    path = tmp_path / "live.rrd"
    rec = SessionRecorder(path, ServoTask.from_cell(load_cell("paper-experiment")), "live")
    try:
        rec.flush()
        copy = tmp_path / "copy.rrd"
        copy.write_bytes(path.read_bytes())
    finally:
        rec.close()
    problem = check_recording(copy)
    assert problem is not None and "footer" in problem.lower(), problem
    assert check_recording(path) is None  # closed: verified
