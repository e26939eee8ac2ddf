"""Sessions spread over worker processes (``servoplan serve --workers 2``): same answers."""

from __future__ import annotations

import os
import subprocess
import threading
import time
from pathlib import Path

import pytest

from clients.client import RemoteServo, ServiceError, ServoClient
from clients.local_service import free_port, stop_service, wait_healthy
from sim.plant import Plant
from sim.episode import episode_ok, run_episode
from planner.cell import load_cell


@pytest.fixture(scope="module")
def sharded(tmp_path_factory: pytest.TempPathFactory):  # noqa: ANN201
    tmp = tmp_path_factory.mktemp("shards")
    (tmp / "roadmaps").mkdir()
    port = free_port()
    exe = Path(os.environ.get("VIRTUAL_ENV", "")) / "bin" / "servoplan"
    if not exe.exists():
        import sys

        exe = Path(sys.executable).parent / "servoplan"
    env = {k: v for k, v in os.environ.items() if k != "SERVOPLAN_TOKEN"}
    proc = subprocess.Popen([str(exe), "serve", "--port", str(port), "--workers", "2", "--watchdog", "1.0", "--roadmaps", str(tmp / "roadmaps"),
                             "--recordings", str(tmp / "rec")], stdout=open(tmp / "log", "w"), stderr=subprocess.STDOUT, start_new_session=True, env=env)
    url = f"http://127.0.0.1:{port}"
    try:
        assert wait_healthy(url, proc), (tmp / "log").read_text()
        yield url, tmp
    finally:  # also when it never came up: a service left running outlives the test session
        stop_service(proc)
    assert proc.returncode == 0, (tmp / "log").read_text()[-3000:]


def test_two_episodes_in_parallel_converge(sharded) -> None:  # noqa: ANN001
    url, tmp = sharded
    cell = load_cell("paper-experiment")
    results: dict[int, dict] = {}

    def run(i: int) -> None:
        with ServoClient(url) as c:
            remote = RemoteServo(c, "paper-experiment")
            results[i] = run_episode(remote, Plant.from_cell(cell, seed=i), max_steps=900)
            results[i]["sid"] = remote.session_id
            path = c.recording(remote.session_id, tmp / f"{i}.rrd")
            assert path.stat().st_size > 1000
            remote.close()

    threads = [threading.Thread(target=run, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(results) == 2 and results[0]["sid"] != results[1]["sid"]
    for r in results.values():
        assert episode_ok(r), r["reason"]


def test_errors_and_watchdog_across_processes(sharded) -> None:  # noqa: ANN001
    url, _ = sharded
    cell = load_cell("paper-experiment")
    with ServoClient(url) as c:
        with pytest.raises(ServiceError) as e:
            c.step("nope", cell.q0, [[1.0, 1.0]] * 10, 0.0)
        assert e.value.status == 404
        sid = c.create_session("paper-experiment")
        with pytest.raises(ServiceError) as e:
            c.step(sid, [0.0] * 5, [[1.0, 1.0]] * 10, 0.0)
        assert e.value.status == 422 and "6 joint values" in str(e.value)
        assert c.state(sid)["id"] == sid
        time.sleep(2.5)
        answer = c.step(sid, cell.q0, [[500.0, 400.0]] * 10, 1.0)
        assert answer["status"] == "stopped" and answer["reason"] == "halted"
        c.delete(sid)
        metrics = c.metrics()
        assert "servoplan_steps_total" in metrics


def test_a_worker_refuses_a_call_it_reaches_too_late_and_answers_pipelined_calls_in_order(tmp_path: Path) -> None:
    """The worker end of ``--workers``, in a real spawned process: calls sent back to back
    (several in flight) are answered in order, each with its id; a call the worker reads after
    its ``take_by`` is answered ``expired`` and not run (the session's step count does not
    move), so the 503 the HTTP process gives for it never hides an executed step."""
    import multiprocessing as mp

    from service.schemas import StepRequest
    from service.settings import Settings
    from service.shards import _worker_main

    cell = load_cell("paper-experiment")
    plant = Plant.from_cell(cell, seed=0)
    features = plant.model.features(cell.q0)
    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe(duplex=True)
    settings = Settings(roadmaps_dir=tmp_path, watchdog_s=60.0)
    proc = ctx.Process(target=_worker_main, args=(child, settings), daemon=True)
    proc.start()
    child.close()
    try:
        later = time.monotonic() + 120.0
        parent.send((1, "ping", (), later))
        assert parent.poll(120) and parent.recv()[:2] == (1, "ok")
        parent.send((2, "create", ({"cell": "paper-experiment"},), time.monotonic() + 60))
        assert parent.poll(60)
        cid, status, created, live, halted = parent.recv()
        assert (cid, status, live, halted) == (2, "ok", 1, 0), created
        sid = created["id"]

        def req(t: float) -> StepRequest:
            return StepRequest.model_validate({"q": list(cell.q0), "features": features.tolist(), "t": t})

        parent.send((3, "step", (sid, req(0.0)), time.monotonic() - 1.0))  # already too late when read
        parent.send((4, "state", (sid,), time.monotonic() + 60))
        parent.send((5, "step", (sid, req(0.0)), time.monotonic() + 60))
        parent.send((6, "state", (sid,), time.monotonic() + 60))
        answers = []
        for _ in range(4):
            assert parent.poll(60)
            answers.append(parent.recv())
        assert [a[0] for a in answers] == [3, 4, 5, 6]
        assert answers[0][1:3] == ("expired", None)
        assert answers[1][1] == "ok" and answers[1][2]["steps"] == 0  # the refused step did not run
        body, status, reason, timings = answers[2][2]
        assert answers[2][1] == "ok" and status == "moving" and b'"qdot"' in body and timings["total_ms"] > 0
        assert answers[3][2]["steps"] == 1
        parent.send((7, "stop", (), time.monotonic() + 60))
        assert parent.poll(60) and parent.recv()[:2] == (7, "ok")
        proc.join(30)
        assert proc.exitcode == 0
    finally:
        if proc.is_alive():
            proc.kill()
            proc.join(5)
