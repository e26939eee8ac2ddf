"""Sessions spread over worker processes (``servoplan serve --workers 2``): same answers."""

from __future__ import annotations

import contextlib
import os
import subprocess
import threading
import time
from pathlib import Path
from collections.abc import AsyncIterator
from typing import Any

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
    (tmp / "roadmaps" / "broken.npz").write_bytes(b"not a roadmap")  # skipped, and said so once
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


def test_the_workers_log_their_warm_up_and_a_skipped_file_is_logged_once(sharded) -> None:  # noqa: ANN001
    """Each worker logs its events as the HTTP process does (its warm-up's milliseconds, which
    ``service.started`` cannot give with ``--workers``); a roadmap file every process reads
    and skips is logged by the HTTP process alone."""
    import json

    _, tmp = sharded
    events = [json.loads(line)["event"] for line in (tmp / "log").read_text().splitlines() if line.startswith("{")]
    assert events.count("worker.warmed_up") == 2, events
    assert events.count("roadmap.skipped") == 1, events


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
        assert parent.poll(120) and parent.recv() == (-1, "ready", None, 0, 0, 0)  # unasked, once started
        parent.send((1, "ping", (), later))
        assert parent.poll(120) and parent.recv()[:2] == (1, "ok")
        parent.send((2, "create", ({"cell": "paper-experiment"},), time.monotonic() + 60))
        assert parent.poll(60)
        cid, status, created, live, halted, dropped = parent.recv()
        assert (cid, status, live, halted, dropped) == (2, "ok", 1, 0, 0), created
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


def test_the_workers_dropped_recording_steps_reach_the_served_metric() -> None:
    """Every answer carries its worker's totals; the HTTP process's metrics count what each
    worker's totals grew by (its halts, and the steps its recorders dropped: the worker's own
    registry is never served), once per step a total moved, never again for the same total."""
    from service.metrics import Metrics
    from service.settings import Settings
    from service.shards import ShardedSessions, _Worker

    metrics = Metrics()
    shards = ShardedSessions(Settings(), metrics, workers=2)
    a, b = _Worker(proc=None, sock=None, generation=0), _Worker(proc=None, sock=None, generation=0)

    def served(name: str) -> float:
        return metrics.registry.get_sample_value(name) or 0.0

    shards._answered(a, (-1, "ready", None, 0, 0, 0))
    shards._answered(a, (7, "ok", None, 1, 0, 3))
    shards._answered(b, (8, "ok", None, 1, 1, 2))
    shards._answered(a, (9, "ok", None, 1, 0, 3))  # the same total again: nothing new
    assert served("servoplan_recording_dropped_steps_total") == 5.0
    assert served("servoplan_sessions_halted_total") == 1.0
    shards._answered(a, (10, "ok", None, 1, 0, 4))
    assert served("servoplan_recording_dropped_steps_total") == 6.0


def test_the_link_reads_connection_frames_however_they_are_split() -> None:
    """``_Link`` parses ``multiprocessing.Connection``'s framing: the real bytes of four
    messages (one of 300 kB, past the socket's buffer and Connection's 16 kB split point),
    fed one byte at a time and then all at once, give the four messages in order."""
    import multiprocessing.connection as mpc
    import socket

    from service.shards import _Link

    messages = [(1, "ok", None, 0, 0), (2, "ok", (b"x" * 300_000, "moving", "", {"total_ms": 1.0}), 1, 0), (3, "err", {"code": "x"}, 1, 2), (4, "expired", None, 1, 2)]
    a, b = socket.socketpair()
    conn = mpc.Connection(os.dup(a.fileno()))
    raw = bytearray()

    def read() -> None:  # until end of file: both descriptors of the other end closed
        while chunk := b.recv(1 << 16):
            raw.extend(chunk)

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    for m in messages:
        conn.send(m)
    conn.close()
    a.close()
    reader.join(10)
    assert not reader.is_alive() and len(raw) > 300_000
    for chunks in ([bytes([c]) for c in raw], [bytes(raw)]):
        got: list[tuple] = []
        link = _Link(got.append, lambda: None)
        for chunk in chunks:
            link.data_received(chunk)
        assert got == messages
    b.close()


def test_a_call_a_busy_worker_reaches_too_late_is_refused_and_not_run(tmp_path: Path) -> None:
    """``ShardedSessions`` with a real worker process: while the worker is stopped (SIGSTOP)
    for longer than ``worker_timeout_s`` but shorter than the timer of the call it is on (a
    create's is 4 times longer), a create and a step queue behind; resumed, the worker
    refuses both unrun: each caller gets 503 saying the call was not run, the session's step
    count does not move, no session is added, the worker is kept, and the next step is answered."""
    import asyncio
    import signal

    from service.errors import Unavailable
    from service.schemas import SessionCreate

    async def scenario() -> None:
        async with _one_worker(tmp_path, 1.0) as (ss, worker, sid, req):
            pid = worker.proc.pid
            os.kill(pid, signal.SIGSTOP)
            try:
                create = asyncio.ensure_future(ss._create(SessionCreate(cell="paper-experiment")))
                await _until(lambda: len(worker.calls) == 1)
                step = asyncio.ensure_future(ss.step_json(sid, req))
                await _until(lambda: len(worker.calls) == 2)
                await asyncio.sleep(1.5)
            finally:
                os.kill(pid, signal.SIGCONT)
            for refused in (create, step):
                with pytest.raises(Unavailable, match="did not take the call within 1 s .*the call was not run"):
                    await asyncio.wait_for(refused, 30)
            assert ss._workers[0] is worker and worker.retired is None
            assert (await ss._state(sid))["steps"] == 0 and ss.live_count() == 1
            assert b'"status":"moving"' in await ss.step_json(sid, req)
            assert (await ss._state(sid))["steps"] == 1

    asyncio.run(scenario())


async def _until(done: Any, limit_s: float = 10.0) -> None:
    import asyncio

    deadline = time.monotonic() + limit_s
    while not done():
        assert time.monotonic() < deadline, "condition not reached"
        await asyncio.sleep(0.005)


def test_a_cancelled_step_keeps_waiting_for_its_answer(tmp_path: Path) -> None:
    """A step whose caller is cancelled while the worker has it (here: stopped) does not give
    up until the answer is in: the caller's admission (one step per session in flight)
    stays held meanwhile. The step runs, and the worker has no call left afterwards."""
    import asyncio
    import signal

    async def scenario() -> None:
        async with _one_worker(tmp_path, 5.0) as (ss, worker, sid, req):
            os.kill(worker.proc.pid, signal.SIGSTOP)
            try:
                step = asyncio.ensure_future(ss.step_json(sid, req))
                await _until(lambda: len(worker.calls) == 1)
                step.cancel()
                await asyncio.sleep(0.5)
                assert not step.done()  # still waiting for the worker's answer
            finally:
                os.kill(worker.proc.pid, signal.SIGCONT)
            with pytest.raises(asyncio.CancelledError):
                await asyncio.wait_for(step, 30)
            assert not worker.calls and worker.retired is None
            assert (await ss._state(sid))["steps"] == 1

    asyncio.run(scenario())


def test_respawn_delay_grows_after_the_second_early_death_and_is_capped() -> None:
    from service.shards import RESPAWN_MAX_S, respawn_delay

    assert [respawn_delay(k) for k in range(6)] == [0.0, 0.0, 1.0, 2.0, 4.0, 8.0]
    assert respawn_delay(100) == RESPAWN_MAX_S


def test_a_slot_whose_workers_die_while_starting_waits_before_the_next(tmp_path: Path) -> None:
    """A worker that crashes while it starts (here: its recordings directory has become a
    file, so its ``SessionManager`` cannot start) is not respawned in a tight loop. The
    running worker is killed and replaced at once; its replacement dies before its first
    answer and is replaced at once too; the next one dies and the slot waits
    ``respawn_delay(2)`` = 1 s (a sweep before that starts nothing). With the directory
    back, a sweep after the pause starts a worker that answers, and a later death of that
    one is replaced at once again."""
    import asyncio
    import shutil
    import signal

    from service.metrics import Metrics
    from service.settings import Settings
    from service.shards import ShardedSessions

    rec = tmp_path / "recordings"

    async def scenario() -> None:
        ss = ShardedSessions(Settings(roadmaps_dir=tmp_path, recordings_dir=rec, watchdog_s=60.0, worker_timeout_s=5.0, workers=2), Metrics(), 1)
        try:
            await ss.start()
            first = ss._workers[0]
            shutil.rmtree(rec)
            rec.write_text("not a directory")
            os.kill(first.proc.pid, signal.SIGKILL)
            await _until(lambda: ss._workers[0].retired is not None and ss._workers[0].failures == 2, 60.0)
            waiting = ss._workers[0]
            assert waiting is not first and 0.0 < waiting.not_before - time.monotonic() <= 1.0
            waiting.not_before = time.monotonic() + 3600.0  # the pause, held still while the sweep runs (no timing assumed)
            await ss.sweep()
            assert ss._workers[0] is waiting, "restarted before its pause"
            rec.unlink()
            waiting.not_before = 0.0
            await ss.sweep()
            fresh = ss._workers[0]
            assert fresh is not waiting and fresh.failures == 2
            await _until(lambda: fresh.ready, 60.0)  # it says so unasked once started: a first call that kills it counts as a death, not a failed start
            assert await ss._exchange(fresh, "ping", (), 60.0) == ("ok", None)
            os.kill(fresh.proc.pid, signal.SIGKILL)
            await _until(lambda: fresh.retired is not None, 30.0)
            assert fresh.failures == 0 and ss._workers[0] is not fresh  # it had answered: replaced at once
        finally:
            await ss.close_all()

    asyncio.run(scenario())


@contextlib.asynccontextmanager
async def _one_worker(tmp_path: Path, worker_timeout_s: float) -> AsyncIterator[tuple[Any, Any, str, Any]]:
    """A started ``ShardedSessions`` with one real worker process and one paper-experiment
    session on it: (sessions, the worker, the session id, a step request at q0)."""
    from service.metrics import Metrics
    from service.schemas import SessionCreate, StepRequest
    from service.settings import Settings
    from service.shards import ShardedSessions

    cell = load_cell("paper-experiment")
    features = Plant.from_cell(cell, seed=0).model.features(cell.q0)
    req = StepRequest.model_validate({"q": list(cell.q0), "features": features.tolist(), "t": 0.0})
    ss = ShardedSessions(Settings(roadmaps_dir=tmp_path, watchdog_s=60.0, worker_timeout_s=worker_timeout_s, workers=2), Metrics(), 1)
    try:
        await ss.start()
        sid = (await ss._create(SessionCreate(cell="paper-experiment"))).id
        yield ss, ss._workers[0], sid, req
    finally:
        await ss.close_all()
