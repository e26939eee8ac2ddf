"""Hostile or careless clients against a real uvicorn on 127.0.0.1: one session flooding its own
steps, slow sockets, the loopback and token rules, recordings by id after a restart, worker
processes dying or freezing (``servoplan serve --workers 2``), and a soak of recorded sessions.

Each test failed on the service before these guarantees existed (see each docstring)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from clients.client import ServiceError, ServoClient
from clients.local_service import free_port, stop_service, wait_healthy
from controller.task import ServoTask
from planner.cell import Cell, load_cell
from service.settings import Settings, SettingsError, check_bind

from serving import running  # noqa: E402

os.environ.setdefault("RERUN_ANALYTICS", "0")


@pytest.fixture(scope="module")
def cell() -> Cell:
    return load_cell("paper-experiment")


@pytest.fixture(scope="module")
def task(cell: Cell) -> ServoTask:
    return ServoTask.from_cell(cell)


def _threads() -> int:
    return len(os.listdir("/proc/self/task"))


def _rss_mib(pid: int | str = "self") -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no VmRSS")


# ================================================================ one session, many steps
def test_a_flood_of_steps_on_one_session_is_refused_not_queued(cell: Cell, task: ServoTask) -> None:
    """30 steps of one session sent at once: one runs, the others get 409 busy at once (before
    taking a thread), and another session keeps being served. Before: all 30 queued on the
    session's lock, each holding a thread of the shared pool (the victim's steps waited seconds)."""
    q, f = cell.q0, task.model.features(cell.q0)
    with running(watchdog_s=30) as url, ServoClient(url) as c:
        flooded, victim = c.create_session("paper-experiment"), c.create_session("paper-experiment")
        clients = [ServoClient(url) for _ in range(30)]
        for cc in clients:
            cc.health()  # connected before the barrier
        barrier = threading.Barrier(len(clients) + 1)
        got: list[Any] = []
        victim_answers: list[dict[str, Any]] = []

        def flood(cc: ServoClient) -> None:
            barrier.wait()
            try:
                got.append(cc.step(flooded, q, f, 0.0))
            except ServiceError as exc:
                got.append((exc.status, exc.code, exc.message))

        def steady() -> None:
            with ServoClient(url) as vc:
                barrier.wait()
                for k in range(10):
                    victim_answers.append(vc.step(victim, q, f, 0.01 * k))

        ths = [threading.Thread(target=flood, args=(cc,)) for cc in clients] + [threading.Thread(target=steady)]
        for th in ths:
            th.start()
        for th in ths:
            th.join(60)
        for cc in clients:
            cc.close()
        refused = [a for a in got if not isinstance(a, dict)]
        answered = [a for a in got if isinstance(a, dict)]
        assert len(got) == 30 and answered and refused, f"{len(answered)} answered, {len(refused)} refused"
        assert all(r[0] == 409 and r[1] == "busy" and "one step at a time" in r[2] for r in refused), refused[:3]
        assert sorted(a["step"] for a in answered) == list(range(len(answered)))  # nothing ran twice, nothing queued
        assert [a["status"] for a in victim_answers] == ["moving"] * 10
        assert c.state(flooded)["steps"] == len(answered)


# ============================================================================ slow clients
def _read_all(s: socket.socket) -> bytes:
    data = b""
    while True:
        chunk = s.recv(4096)
        if not chunk:
            return data
        data += chunk


def test_slow_and_silent_sockets_are_closed_and_the_service_keeps_serving() -> None:
    """Sockets that send nothing, half a header or half a declared body are answered 408 and
    closed once the read deadline passes; oversized headers get 431. Before: never closed
    (uvicorn times out only idle keep-alive connections), 300 of them held the service."""
    with running(read_timeout_s=1.0) as url:
        port = int(url.rsplit(":", 1)[1])
        partial = {
            "silent": b"",
            "half a request line": b"POST /v1/sess",
            "half the headers": b"POST /v1/sessions HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Le",
            "half the body": b"POST /v1/sessions HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\nContent-Length: 100\r\n\r\n{\"cell\": ",
        }
        socks: list[tuple[str, socket.socket]] = []
        for kind, data in partial.items():
            for _ in range(10):
                s = socket.create_connection(("127.0.0.1", port), timeout=20)
                if data:
                    s.sendall(data)
                socks.append((kind, s))
        assert httpx.get(url + "/healthz", timeout=10).status_code == 200  # served meanwhile
        for kind, s in socks:
            try:
                answer = _read_all(s)  # EOF: the server closed it (the 20 s socket timeout bounds the test)
            except socket.timeout:
                pytest.fail(f"a socket sending {kind} was still open after 20 s")
            finally:
                s.close()
            assert answer.startswith(b"HTTP/1.1 408") and b"request_timeout" in answer, (kind, answer[:200])
        big = socket.create_connection(("127.0.0.1", port), timeout=20)
        big.sendall(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n" + b"X-Pad: " + b"a" * 70_000 + b"\r\n\r\n")
        assert _read_all(big).startswith(b"HTTP/1.1 431")
        big.close()
        with ServoClient(url) as c:
            sid = c.create_session("paper-experiment")
            c.delete(sid)


# ================================================================= tokens, loopback, HEAD
@pytest.mark.parametrize("name", ["watchdog_s", "lock_timeout_s", "halted_ttl_s", "q_tolerance", "sweep_interval_s"])
@pytest.mark.parametrize("value", [float("inf"), float("nan"), -1.0, 1e12])
def test_settings_refuse_times_that_are_not_finite_and_in_range(name: str, value: float) -> None:
    """``serve --watchdog inf`` was accepted: every create then answered 500 and left its
    session live, never halted. Each time setting must be a finite number in its range."""
    with pytest.raises(SettingsError, match=f"{name} must be a finite number in"):
        Settings(**{name: value})


def test_serve_refuses_an_infinite_watchdog_with_a_message() -> None:
    import os
    import sys

    out = subprocess.run([sys.executable, "-m", "clients.cli", "serve", "--watchdog", "inf", "--port", "1"], capture_output=True, text=True, timeout=120,
                         env={**os.environ, "SERVOPLAN_WATCHDOG_S": ""})
    assert out.returncode != 0 and "watchdog_s must be a finite number in (0, 3600]" in out.stderr + out.stdout, out.stderr
    assert "Traceback" not in out.stderr
    env = {**os.environ, "SERVOPLAN_WATCHDOG_S": "inf"}
    out = subprocess.run([sys.executable, "-m", "clients.cli", "serve", "--port", "1"], capture_output=True, text=True, timeout=120, env=env)
    assert out.returncode != 0 and "SERVOPLAN_WATCHDOG_S: watchdog_s must be a finite number" in out.stderr + out.stdout, out.stderr  # names the variable
    assert "Traceback" not in out.stderr


def test_serve_refuses_a_recordings_path_it_cannot_write(tmp_path: Path) -> None:
    """``serve --recordings`` naming a file, or a place no directory can be made, printed a
    FileExistsError or FileNotFoundError traceback."""
    import os
    import sys

    (tmp_path / "a-file").write_text("x")
    for bad in (tmp_path / "a-file", Path("/proc/servoplan-no-such-dir")):
        out = subprocess.run([sys.executable, "-m", "clients.cli", "serve", "--recordings", str(bad), "--port", "1"], capture_output=True, text=True,
                             timeout=120, env={**os.environ, "SERVOPLAN_RECORDINGS": ""})
        assert out.returncode == 2 and f"--recordings: {bad} cannot hold recordings" in out.stderr and "Traceback" not in out.stderr, out.stderr
    # given by the environment (as in the container image): the variable is named, not an option the user never gave
    env = {**os.environ, "SERVOPLAN_RECORDINGS": str(tmp_path / "a-file"), "SERVOPLAN_ROADMAPS": ""}
    out = subprocess.run([sys.executable, "-m", "clients.cli", "serve", "--port", "1"], capture_output=True, text=True, timeout=120, env=env)
    assert out.returncode == 2 and "$SERVOPLAN_RECORDINGS: " in out.stderr and "--recordings" not in out.stderr, out.stderr
    env = {**os.environ, "SERVOPLAN_ROADMAPS": str(tmp_path / "no-such-dir"), "SERVOPLAN_RECORDINGS": ""}
    out = subprocess.run([sys.executable, "-m", "clients.cli", "serve", "--port", "1"], capture_output=True, text=True, timeout=120, env=env)
    assert out.returncode == 2 and "$SERVOPLAN_ROADMAPS: " in out.stderr and "is not a directory" in out.stderr, out.stderr


def test_an_unexpected_exception_is_a_json_500_naming_no_server_detail() -> None:
    """The handlers ``service.http_errors.install`` registers, on an app with a route that
    fails in a way no handler expects: the answer is JSON, not Starlette's plain text, and
    carries the exception's type but not its message (which may hold server paths)."""
    from fastapi import FastAPI
    from fastapi.testclient import TestClient

    from service.http_errors import install

    seen: list[int] = []
    app = FastAPI()
    install(app, seen.append)

    @app.get("/boom")
    def boom() -> None:
        raise FileExistsError("/srv/secret/recordings")

    r = TestClient(app, raise_server_exceptions=False).get("/boom")
    assert r.status_code == 500 and r.headers["content-type"].startswith("application/json"), r.text
    assert r.json()["error"] == "internal_error" and "FileExistsError" in r.json()["message"] and "/srv/secret" not in r.text
    assert seen == [500]


def test_short_tokens_are_refused_beyond_loopback_and_head_healthz_answers(monkeypatch: pytest.MonkeyPatch) -> None:
    """A 1-character token was accepted for --host 0.0.0.0, and HEAD /healthz answered 405."""
    from typer.testing import CliRunner

    from clients.cli import app

    with pytest.raises(SettingsError, match="at least 16 characters"):
        check_bind("0.0.0.0", "x")
    check_bind("0.0.0.0", "x" * 16)
    check_bind("127.0.0.1", "x")  # loopback: any token, or none
    monkeypatch.setenv("SERVOPLAN_TOKEN", "abc")
    r = CliRunner().invoke(app, ["serve", "--host", "0.0.0.0", "--port", str(free_port())])
    assert r.exit_code == 2 and "16 characters" in r.output
    with running() as url:
        h = httpx.head(url + "/healthz", timeout=10)
        assert h.status_code == 200 and h.content == b""


def test_the_app_itself_answers_only_on_loopback_without_a_long_token() -> None:
    """``create_app`` run by any ASGI server on a public address: without a token (or with a short
    one) a request that arrived on a non-loopback address gets 403. The ASGI scope's ``server``
    is the connection's local address; httpx's ASGI transport sets it from the URL, so no
    socket beyond loopback is opened. Before: the rule lived only in ``servoplan serve``."""
    import asyncio

    from service.app import create_app

    async def probe(app: Any, base: str) -> httpx.Response:
        async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url=base) as h:
            return await h.get("/healthz")

    for token, public_ok in ((None, False), ("short", False), ("t" * 20, True)):
        app = create_app(Settings(token=token), recorder_factory=None)
        r = asyncio.run(probe(app, "http://10.1.2.3:8000"))
        assert (r.status_code == 200) == public_ok, (token, r.status_code, r.text)
        if not public_ok:
            assert r.status_code == 403 and r.json()["error"] == "loopback_only" and "SERVOPLAN_TOKEN" in r.json()["message"]
        assert asyncio.run(probe(app, "http://127.0.0.1:8000")).status_code == 200


def test_the_lifespan_refuses_a_public_bind_without_a_token() -> None:
    """Settings that bind beyond loopback without a token stop the app's start-up (lifespan), not only the CLI."""
    import uvicorn

    from service.app import create_app
    from service.server import config

    app = create_app(Settings(host="0.0.0.0", port=free_port()), recorder_factory=None)
    server = uvicorn.Server(config(app, Settings(host="127.0.0.1", port=free_port()), log_level="critical"))
    def run() -> None:
        try:
            server.run()
        except SystemExit:  # uvicorn's "startup failed"
            pass

    th = threading.Thread(target=run, daemon=True)
    th.start()
    th.join(30)
    assert not th.is_alive() and not server.started


# ================================================================ recordings of past sessions
def test_recordings_of_past_sessions_are_served_by_strict_id(tmp_path: Path, cell: Cell, task: ServoTask) -> None:
    """After a restart the old session's .rrd is served from the recordings directory (was 404);
    only a 16-hex-digit id names a file (no traversal, no other file)."""
    rec = tmp_path / "rec"
    with running(recordings_dir=rec, recorder_factory="default") as url, ServoClient(url) as c:
        sid = c.create_session("paper-experiment")
        c.step(sid, cell.q0, task.model.features(cell.q0), 0.0)
        c.delete(sid)
    (rec / "secret.rrd").write_bytes(b"not a session")
    (tmp_path / "outside.rrd").write_bytes(b"outside")
    with running(recordings_dir=rec, recorder_factory="default") as url, ServoClient(url) as c:
        got = c.recording(sid, tmp_path / "again.rrd")
        assert got.read_bytes() == (rec / f"{sid}.rrd").read_bytes() and got.stat().st_size > 1000
        for bad in ("secret", "..%2Foutside", "..%2F..%2Frec%2F" + sid, sid.upper(), sid + "0", "0" * 16):
            r = httpx.get(f"{url}/v1/sessions/{bad}/recording", timeout=10)
            assert r.status_code == 404, (bad, r.status_code)
            assert str(tmp_path) not in r.text


# ======================================================================= worker processes
def _serve(tmp: Path, *args: str, env_extra: dict[str, str] | None = None) -> tuple[subprocess.Popen[bytes], str]:
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("SERVOPLAN_")} | (env_extra or {})
    exe = Path(sys.executable).parent / "servoplan"
    log = open(tmp / f"serve-{port}.log", "w")
    proc = subprocess.Popen([str(exe), "serve", "--host", "127.0.0.1", "--port", str(port), "--log-level", "warning", *args],
                            env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    url = f"http://127.0.0.1:{port}"
    if not wait_healthy(url, proc):
        stop_service(proc)  # never leave a service that did not come up running past the test
        raise AssertionError((tmp / f"serve-{port}.log").read_text()[-3000:])
    return proc, url


def _workers(pid: int) -> list[int]:
    """The service's worker processes: its children running multiprocessing's spawn entry point."""
    out = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            cmd = (entry / "cmdline").read_bytes()
        except OSError:
            continue
        if ppid == pid and b"spawn_main" in cmd:
            out.append(int(entry.name))
    return sorted(out)


@pytest.fixture
def sharded(tmp_path: Path) -> Iterator[tuple[subprocess.Popen[bytes], str, Path]]:
    rec = tmp_path / "rec"
    proc, url = _serve(tmp_path, "--workers", "2", "--max-sessions", "3", "--watchdog", "2", "--recordings", str(rec),
                       env_extra={"SERVOPLAN_WORKER_TIMEOUT_S": "3"})
    try:
        yield proc, url, rec
    finally:
        kids = _workers(proc.pid)
        for pid in kids:
            with _suppress():
                os.kill(pid, signal.SIGCONT)
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGINT)
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(5)
        for pid in kids:
            with _suppress():
                os.kill(pid, signal.SIGKILL)


class _suppress:
    def __enter__(self) -> None:
        return None

    def __exit__(self, *exc: object) -> bool:
        return exc[0] is not None and issubclass(exc[0], ProcessLookupError)  # type: ignore[arg-type]


def test_workers_cap_halts_death_and_freeze(sharded: tuple[subprocess.Popen[bytes], str, Path], cell: Cell, task: ServoTask) -> None:
    """``--workers 2``. Before: the session cap was checked, then created, per worker (more than
    max_sessions got through, and its 429 differed from one process's); watchdog halts were
    not in the HTTP process's metrics; a killed worker left /healthz, every create and its
    sessions answering 500 forever; a frozen one made /healthz and every create hang."""
    proc, url, rec = sharded
    q, f = cell.q0, task.model.features(cell.q0)

    # the cap holds across workers: 6 creates at once, 3 allowed
    barrier = threading.Barrier(6)
    created: list[httpx.Response] = []

    def create() -> None:
        with httpx.Client(base_url=url, timeout=60) as h:
            h.get("/healthz")
            barrier.wait()
            created.append(h.post("/v1/sessions", json={"cell": "paper-experiment"}))

    ths = [threading.Thread(target=create) for _ in range(6)]
    for th in ths:
        th.start()
    for th in ths:
        th.join(90)
    assert sorted(r.status_code for r in created) == [201] * 3 + [429] * 3, [r.text for r in created]
    for r in created:
        if r.status_code == 429:
            assert r.headers["retry-after"] == "1" and r.json()["message"] == "the service already runs 3 live sessions (its limit); DELETE finished sessions or retry later"

    # the workers' watchdogs halt the 3 idle sessions: counted here, and they no longer count against the cap
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:
        metrics = httpx.get(url + "/metrics", timeout=10).text
        if "servoplan_sessions_halted_total 3.0" in metrics and httpx.get(url + "/healthz", timeout=10).json()["sessions"] == 0:
            break
        time.sleep(0.3)
    else:
        pytest.fail(f"halts not counted in the HTTP process: {[ln for ln in metrics.splitlines() if 'halted' in ln]}")

    # a worker killed: its session answers 410, the other session and the service go on
    with ServoClient(url, timeout=30) as c:
        a, b = c.create_session("paper-experiment"), c.create_session("paper-experiment")
        workers = _workers(proc.pid)
        assert len(workers) == 2, workers
        os.kill(workers[0], signal.SIGKILL)
        outcomes = _step_each(c, (a, b), q, f, 0.0)
        lost = [o for o in outcomes.values() if isinstance(o, tuple)]
        assert list(outcomes.values()).count("answered") == 1 and len(lost) == 1, outcomes
        assert lost[0][0] == 410 and lost[0][1] == "session_lost" and "died" in lost[0][2] and "create a new session" in lost[0][2]
        assert c.health()["status"] == "ok"
        survivor = next(s for s, o in outcomes.items() if o == "answered")
        lost_sid = next(s for s, o in outcomes.items() if o != "answered")
        with pytest.raises(ServiceError) as exc:
            c.state(lost_sid)
        assert exc.value.status == 410
        fresh = c.create_session("paper-experiment")  # lands on the replacement (the least loaded)
        assert c.step(fresh, q, f, 0.0)["status"] == "moving"
        c.step(survivor, q, f, 0.01)  # answered (moving, or halted: the watchdog is 2 s on a loaded machine)
        assert len(_workers(proc.pid)) == 2
        # its recording is still there by id (repaired in the background: verified by the restart test)
        deadline = time.monotonic() + 30
        while not (rec / f"{lost_sid}.rrd").is_file() and time.monotonic() < deadline:
            time.sleep(0.2)
        assert c.recording(lost_sid, rec.parent / "lost.rrd").stat().st_size > 1000

        # a worker frozen (SIGSTOP): /healthz answers meanwhile, its session's call gets 503 within
        # the worker timeout (3 s), then 410; the worker is replaced
        for sid in (survivor, fresh):
            c.step(sid, q, f, 0.02)
        frozen = _workers(proc.pid)[0]
        os.kill(frozen, signal.SIGSTOP)
        with httpx.Client(base_url=url, timeout=2.5) as quick:
            assert quick.get("/healthz").status_code == 200  # never waits on a worker's pipe
        outcomes = _step_each(c, (survivor, fresh), q, f, 0.03)
        stuck = [s for s, o in outcomes.items() if isinstance(o, tuple)]
        # 503 when this call found the freeze, 410 when the service's own sweep found it first
        assert len(stuck) == 1 and outcomes[stuck[0]][0] in (503, 410) and "did not answer within 3 s" in outcomes[stuck[0]][2], outcomes
        with pytest.raises(ServiceError) as exc:
            c.step(stuck[0], q, f, 0.04)
        assert exc.value.status == 410 and "did not answer" in exc.value.message
        assert frozen not in _workers(proc.pid) and len(_workers(proc.pid)) == 2
        assert c.create_session("paper-experiment")


def _step_each(c: ServoClient, sids: tuple[str, ...], q: Any, f: Any, t: float) -> dict[str, Any]:
    """Each session stepped once: "answered" (200), or (status, code, message)."""
    out: dict[str, Any] = {}
    for sid in sids:
        try:
            c.step(sid, q, f, t)
            out[sid] = "answered"
        except ServiceError as exc:
            out[sid] = (exc.status, exc.code, exc.message)
    return out


# ==================================================================================== soak
SOAK_CYCLES = 150  # the old code grew by 4 threads and ~2.2 MiB per cycle: +600 threads, +330 MiB here
SOAK_THREADS = 10  # OS threads the process may gain over the cycles (was 4 per recorded session)
SOAK_RSS_MIB = 60.0  # RSS growth allowed over the cycles (was ~2.2 MiB per recorded session)


def test_soak_recorded_sessions_keep_threads_and_memory_flat(tmp_path: Path, cell: Cell, task: ServoTask) -> None:
    """SOAK_CYCLES recorded create/step/delete cycles against a real uvicorn (in this process): the
    process's OS threads grow by at most SOAK_THREADS and its RSS by at most SOAK_RSS_MIB.
    Before: every recorded session left 4 OS threads (its rerun stream and the blueprint
    stream, never dropped by rerun) and ~2.2 MiB behind, even after DELETE: +600 threads here."""
    q, f = cell.q0, task.model.features(cell.q0)
    with running(recordings_dir=tmp_path / "rec", recorder_factory="default", max_sessions=4, watchdog_s=60) as url, ServoClient(url, timeout=60) as c:

        def cycle(k: int) -> None:
            sid = c.create_session("paper-experiment")
            c.step(sid, q, f, 0.0)
            c.delete(sid)
            (tmp_path / "rec" / f"{sid}.rrd").unlink()  # the disk is not what is measured

        for k in range(10):  # warm-up: imports, pools, allocator arenas
            cycle(k)
        threads0, rss0 = _threads(), _rss_mib()
        for k in range(SOAK_CYCLES):
            cycle(k)
        threads1, rss1 = _threads(), _rss_mib()
    print(f"soak: {SOAK_CYCLES} recorded sessions: threads {threads0} -> {threads1}, RSS {rss0:.0f} -> {rss1:.0f} MiB")
    assert threads1 - threads0 <= SOAK_THREADS, (threads0, threads1)
    assert rss1 - rss0 <= SOAK_RSS_MIB, (rss0, rss1)
