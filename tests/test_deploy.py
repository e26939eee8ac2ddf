"""The multi-replica deployment run for real: deploy/haproxy.cfg with a real haproxy in front
of two ``servoplan serve --replica`` processes on 127.0.0.1.

Only the bind address and the replicas' addresses of the committed config are replaced
(with this test's ports); everything else (routing rules, health checks, error answers)
is the file as deployed. Docker compose is not run (no Docker daemon here)."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest

from clients.local_service import free_port, wait_healthy
from planner.cell import load_cell
from service.ids import SESSION_ID_RE, replica_of
from sim.plant import Plant
from tests.system import require

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "deploy" / "haproxy.cfg"
REPLICAS = ("r1", "r2")


def config_for(ports: dict[str, int], lb_port: int) -> str:
    """deploy/haproxy.cfg with this test's addresses; each replacement must hit, so the
    test fails when the file's layout drifts from what it checks."""
    text = CONFIG.read_text()
    text, n = re.subn(r"^(\s*bind )\*:8080$", rf"\g<1>127.0.0.1:{lb_port}", text, flags=re.M)
    assert n == 1, "deploy/haproxy.cfg: expected one `bind *:8080` line"
    text = text.replace("resolvers docker", "resolvers docker_unused", 1).replace(" resolvers docker\n", "\n")
    for name, port in ports.items():
        text, n = re.subn(rf"(server {name}) {name}:8000", rf"\1 127.0.0.1:{port}", text)
        assert n == 2, f"deploy/haproxy.cfg: replica {name} should have a server line in any_replica and in replica_{name}"
    return text


def test_config_routes_every_server_by_its_prefix() -> None:
    """Every replica in the pool has a routing rule for its ids and its own backend."""
    text = CONFIG.read_text()
    pool = text.split("\nbackend any_replica\n", 1)[1].split("\nbackend ", 1)[0]
    names = re.findall(r"^\s*server (\S+) ", pool, flags=re.M)
    assert sorted(names) == sorted(REPLICAS)
    for name in names:
        assert SESSION_ID_RE.fullmatch(f"{name}-0123456789abcdef"), f"{name} is not a valid replica name"
        assert re.search(rf"use_backend replica_{name} if \{{ path_beg /v1/sessions/{name}- \}}", text)
        block = text.split(f"backend replica_{name}\n", 1)[1].split("\nbackend ", 1)[0]
        assert f"track any_replica/{name}" in block and "http-error status 503" in block


def _start_replica(name: str, port: int, log: Path) -> subprocess.Popen:
    exe = Path(sys.executable).parent / "servoplan"
    env = {k: v for k, v in os.environ.items() if not k.startswith("SERVOPLAN_")} | {"SERVOPLAN_REPLICA": name, "SERVOPLAN_WATCHDOG_S": "60"}
    return subprocess.Popen([str(exe), "serve", "--host", "127.0.0.1", "--port", str(port), "--log-level", "warning"],
                            stdout=open(log, "w"), stderr=subprocess.STDOUT, start_new_session=True, env=env)


def _kill(proc: subprocess.Popen, sig: int = signal.SIGKILL) -> None:
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            pass
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


@pytest.fixture
def cluster(tmp_path: Path) -> Iterator[dict]:
    haproxy = require("haproxy")
    ports = {name: free_port() for name in REPLICAS}
    lb_port = free_port()
    procs = {name: _start_replica(name, port, tmp_path / f"{name}.log") for name, port in ports.items()}
    cfg = tmp_path / "haproxy.cfg"
    cfg.write_text(config_for(ports, lb_port))
    check = subprocess.run([haproxy, "-c", "-f", str(cfg)], capture_output=True, text=True)
    assert check.returncode == 0, check.stdout + check.stderr
    lb = subprocess.Popen([haproxy, "-db", "-f", str(cfg)], stdout=open(tmp_path / "haproxy.log", "w"), stderr=subprocess.STDOUT, start_new_session=True)
    try:
        for name, port in ports.items():
            assert wait_healthy(f"http://127.0.0.1:{port}", procs[name]), (tmp_path / f"{name}.log").read_text()[-2000:]
        url = f"http://127.0.0.1:{lb_port}"
        assert wait_healthy(url, lb, timeout=20), (tmp_path / "haproxy.log").read_text()[-2000:]
        seen: set[str] = set()
        deadline = time.monotonic() + 30
        while seen != set(REPLICAS):  # the replicas came up after haproxy: wait for its health checks to pass
            assert time.monotonic() < deadline, f"haproxy never saw every replica healthy (saw {seen}): {(tmp_path / 'haproxy.log').read_text()[-2000:]}"
            seen.add(httpx.get(url + "/healthz", timeout=5).headers.get("X-Servoplan-Replica", ""))
            seen &= set(REPLICAS)
            time.sleep(0.1)
        yield {"url": url, "ports": ports, "procs": procs}
    finally:
        _kill(lb, signal.SIGTERM)
        for p in procs.values():
            _kill(p, signal.SIGINT)


class Cell:
    """One simulated cell controller stepping its session through the balancer."""

    def __init__(self, http: httpx.Client, sid: str, plant: Plant) -> None:
        self.http, self.sid, self.plant = http, sid, plant

    def step(self) -> httpx.Response:
        q, f, t = self.plant.measure()
        body = {"q": q.tolist(), "features": [r.tolist() if np.all(np.isfinite(r)) else None for r in f], "t": t}
        r = self.http.post(f"/v1/sessions/{self.sid}/step", json=body)
        if r.status_code == 200:
            self.plant.apply(r.json()["qdot"])
        return r


def test_sessions_stick_to_their_replica_and_survive_the_other_ones_death(cluster: dict) -> None:
    cell = load_cell("paper-experiment")
    with httpx.Client(base_url=cluster["url"], timeout=20) as http:
        created = []
        for _ in range(4):
            r = http.post("/v1/sessions", json={"cell": "paper-experiment"})
            assert r.status_code == 201, r.text
            created.append(r.json()["id"])
        owners = Counter(replica_of(sid) for sid in created)
        assert owners == {"r1": 2, "r2": 2}, f"new sessions not spread over the replicas: {created}"
        cells = [Cell(http, sid, Plant.from_cell(cell)) for sid in created]

        steps = 6
        for _ in range(steps):
            for c in cells:
                r = c.step()
                assert r.status_code == 200, r.text
                assert r.headers.get("X-Servoplan-Replica") == replica_of(c.sid), "a step was answered by another replica"

        for sid in created:  # each replica, asked directly, counted every step of its own sessions only
            for name, port in cluster["ports"].items():
                r = httpx.get(f"http://127.0.0.1:{port}/v1/sessions/{sid}", timeout=10)
                if name == replica_of(sid):
                    assert r.status_code == 200 and r.json()["steps"] == steps
                else:
                    assert r.status_code == 404

        dead = cluster["procs"]["r1"]
        os.killpg(dead.pid, signal.SIGKILL)
        dead.wait(timeout=15)

        for round_ in range(3):
            for c in cells:
                r = c.step()  # bounded by the client timeout: an answer, not a hang
                if replica_of(c.sid) == "r1":
                    assert r.status_code == 503, f"round {round_}: {r.status_code} {r.text}"
                    body = r.json()
                    assert body["error"] == "replica_unavailable" and "r1" in body["message"] and "create a new session" in body["message"]
                else:
                    assert r.status_code == 200, r.text
                    assert r.headers.get("X-Servoplan-Replica") == "r2"
        for _ in range(2):  # new sessions go to the replica that is left
            r = http.post("/v1/sessions", json={"cell": "paper-experiment"})
            assert r.status_code == 201, r.text
            assert replica_of(r.json()["id"]) == "r2"
        assert http.get("/healthz").status_code == 200
