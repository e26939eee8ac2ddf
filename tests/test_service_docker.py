"""The Dockerfile cannot rot unnoticed: with no Docker daemon here, this test runs the
Dockerfile's own steps outside Docker.

1. Parse the Dockerfile: base image, COPY lines, the RUN line with ``pip install``, ENV,
   USER (not root), EXPOSE 8000, HEALTHCHECK and ENTRYPOINT.
2. Lay out the build context the COPY lines name (minus what .dockerignore drops) in a
   temporary /app.
3. Create a fresh virtual environment and run that RUN line in /app with the venv first
   on PATH, verbatim (``pip install . && python -c ...``). To stay fast and offline for
   the heavy wheels (OMPL, FCL, rerun...), the venv sees the project venv's
   site-packages through a ``.pth`` file, so pip finds the dependencies already
   satisfied; the project itself is built (PEP 517, isolated build with setuptools from
   the index) and installed into the fresh venv as a regular, non-editable package.
4. Start the ENTRYPOINT command from a directory outside the source tree (the port
   swapped for a free one, the Dockerfile's ENV applied, /data/* mapped to temp dirs):
   without SERVOPLAN_TOKEN it must exit 2 and say why; with it, /healthz must answer,
   the HEALTHCHECK command must pass, a bundled cell must serve a session (package data
   installed), and SIGTERM must shut it down cleanly.
"""

from __future__ import annotations

import json
import os
import shlex
import shutil
import signal
import site
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCKERFILE = ROOT / "Dockerfile"
TOKEN = "docker-test-token-0123456789"


def _logical_lines(text: str) -> list[str]:
    out, cur = [], ""
    for raw in text.splitlines():
        line = raw.strip()
        if not cur and (not line or line.startswith("#")):
            continue
        if line.endswith("\\"):
            cur += line[:-1] + " "
            continue
        out.append(cur + line)
        cur = ""
    return out


def parse_dockerfile(path: Path) -> dict:
    d: dict = {"from": None, "copy": [], "run": [], "env": {}, "user": None, "expose": [], "healthcheck": None, "entrypoint": None, "workdir": []}
    for line in _logical_lines(path.read_text()):
        instr, _, rest = line.partition(" ")
        instr = instr.upper()
        rest = rest.strip()
        if instr == "FROM":
            d["from"] = rest
        elif instr == "COPY":
            parts = shlex.split(rest)
            d["copy"].append((parts[:-1], parts[-1]))
        elif instr == "RUN":
            d["run"].append(rest)
        elif instr == "ENV":
            for kv in shlex.split(rest):
                k, _, v = kv.partition("=")
                d["env"][k] = v
        elif instr == "USER":
            d["user"] = rest
        elif instr == "EXPOSE":
            d["expose"] += rest.split()
        elif instr == "HEALTHCHECK":
            d["healthcheck"] = rest[rest.index("CMD") + 3 :].strip()
        elif instr == "ENTRYPOINT":
            d["entrypoint"] = json.loads(rest)
        elif instr == "WORKDIR":
            d["workdir"].append(rest)
    return d


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_dockerfile_declares_what_it_must() -> None:
    d = parse_dockerfile(DOCKERFILE)
    assert d["from"].startswith("python:3.11") and "slim" in d["from"]
    assert d["user"] and d["user"] not in ("root", "0")
    assert "8000" in d["expose"]
    assert d["healthcheck"] and "/healthz" in d["healthcheck"]
    assert d["entrypoint"][:2] == ["servoplan", "serve"] and "0.0.0.0" in d["entrypoint"]
    assert any("pip install" in r for r in d["run"])
    text = DOCKERFILE.read_text()
    assert "SERVOPLAN_TOKEN" in text  # documented
    ignore = (ROOT / ".dockerignore").read_text().split()
    assert ".venv" in ignore and ".git" in ignore


def test_dockerfile_install_and_start_in_a_fresh_venv(tmp_path: Path) -> None:
    d = parse_dockerfile(DOCKERFILE)
    t0 = time.perf_counter()
    # --- the build context, as COPY lays it out
    app = tmp_path / "app"
    app.mkdir()
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.rrd", "*.npz")
    for srcs, dest in d["copy"]:  # Docker's rules: a directory's contents go into dest
        to = app / dest
        for src in srcs:
            s = ROOT / src
            assert s.exists(), f"COPY {src}: not in the repository"
            if s.is_dir():
                shutil.copytree(s, to, ignore=ignore, dirs_exist_ok=True)
            else:
                target = to / s.name if (dest.endswith("/") or len(srcs) > 1) else to
                target.parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(s, target)
    # --- a fresh venv that borrows the project venv's installed dependencies
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    deps = [p for p in site.getsitepackages() if Path(p).is_dir()]
    vsite = next((venv / "lib").glob("python3.*/site-packages"))
    (vsite / "zz_servoplan_deps.pth").write_text("\n".join(deps) + "\n")
    env = {k: v for k, v in os.environ.items() if not k.startswith(("SERVOPLAN_", "PYTHON", "VIRTUAL_ENV"))}
    env.update(d["env"])
    env["PATH"] = f"{venv / 'bin'}{os.pathsep}{env.get('PATH', '')}"
    env["VIRTUAL_ENV"] = str(venv)
    env.pop("PIP_NO_CACHE_DIR", None)  # let the build backend come from pip's cache on reruns
    install = next(r for r in d["run"] if "pip install" in r)
    r = subprocess.run(["sh", "-c", install], cwd=app, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, f"RUN {install}\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    t_install = time.perf_counter() - t0
    home = tmp_path / "home"
    home.mkdir()
    where = subprocess.run([str(venv / "bin" / "python"), "-c", "import planner, service, clients; print(planner.__file__)"], cwd=home, env=env, capture_output=True, text=True, check=True).stdout.strip()
    assert where.startswith(str(vsite)), f"planner imported from {where}, not from the fresh venv"

    # --- start as the ENTRYPOINT says, data directories mapped into the temp dir
    port = _free_port()
    cmd = list(d["entrypoint"])
    cmd[cmd.index("--port") + 1] = str(port)
    for k, v in list(env.items()):
        if k.startswith("SERVOPLAN_") and v.startswith("/data/"):
            p = tmp_path / v.strip("/")
            p.mkdir(parents=True, exist_ok=True)
            env[k] = str(p)
    refused = subprocess.run(cmd, cwd=home, env=env, capture_output=True, text=True, timeout=60)
    assert refused.returncode == 2 and "SERVOPLAN_TOKEN" in refused.stdout + refused.stderr
    env["SERVOPLAN_TOKEN"] = TOKEN
    proc = subprocess.Popen(cmd, cwd=home, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        url = f"http://127.0.0.1:{port}"
        deadline = time.monotonic() + 60
        while True:
            assert proc.poll() is None, proc.communicate()[1][-3000:]
            try:
                if httpx.get(url + "/healthz", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            assert time.monotonic() < deadline, "the service did not come up"
            time.sleep(0.1)
        hc = d["healthcheck"].replace(":8000/", f":{port}/")
        r = subprocess.run(["sh", "-c", hc], cwd=home, env=env, capture_output=True, text=True, timeout=30)
        assert r.returncode == 0, r.stderr
        h = {"Authorization": f"Bearer {TOKEN}"}
        assert httpx.get(url + "/v1/roadmaps").status_code == 401
        s = httpx.post(url + "/v1/sessions", json={"cell": "paper-experiment"}, headers=h, timeout=30)
        assert s.status_code == 201, s.text
        assert httpx.delete(f"{url}/v1/sessions/{s.json()['id']}", headers=h).status_code == 200
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            out, err = proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:  # pragma: no cover
            proc.kill()
            out, err = proc.communicate()
    # uvicorn shuts down gracefully, then re-raises the signal it caught: -SIGTERM (143 in Docker)
    assert proc.returncode in (0, -signal.SIGTERM), err[-3000:]
    events = [json.loads(ln) for ln in err.splitlines() if ln.startswith("{")]
    assert [e["event"] for e in events][-1] == "service.stopped"
    print(f"Dockerfile steps in a fresh venv: install {t_install:.1f} s, total {time.perf_counter() - t0:.1f} s")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(pytest.main([__file__, "-q", "-s"]))
