"""``servoplan replay FILE.rrd [--web]``: open a session recording in the rerun viewer.

The native viewer needs a display. ``--web`` serves rerun's web viewer and its gRPC proxy
on 127.0.0.1 only and prints the URL. The ``rerun`` on PATH is a Python wrapper around
the real binary, so the viewer runs in its own process group and is stopped as a group.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path


def rerun_executable() -> str:
    here = Path(sys.executable).parent / "rerun"
    if here.exists():
        return str(here)
    found = shutil.which("rerun")
    if not found:
        raise FileNotFoundError("the rerun viewer is not installed (pip install rerun-sdk)")
    return found


def viewer_command(path: Path, web: bool, web_port: int = 9090, grpc_port: int = 9876) -> list[str]:
    cmd = [rerun_executable()]
    if web:
        cmd += ["--serve-web", "--bind", "127.0.0.1", "--web-viewer-port", str(web_port), "--port", str(grpc_port)]
    return [*cmd, str(path)]


def check_recording(path: Path) -> str | None:
    """None if rerun can read the file, else its complaint."""
    r = subprocess.run([rerun_executable(), "rrd", "verify", str(path)], capture_output=True, text=True)
    return None if r.returncode == 0 else (r.stderr.strip().splitlines() or ["unreadable"])[-1]


def start_viewer(path: Path, web: bool, web_port: int = 9090, grpc_port: int = 9876) -> subprocess.Popen:
    env = {**os.environ, "RERUN_ANALYTICS": "0"}
    subprocess.run([rerun_executable(), "analytics", "disable"], capture_output=True, env=env)
    return subprocess.Popen(viewer_command(path, web, web_port, grpc_port), start_new_session=True, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE if web else None)


def stop_viewer(proc: subprocess.Popen) -> None:
    try:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(timeout=5)
    except (ProcessLookupError, subprocess.TimeoutExpired):
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


def web_url(web_port: int, grpc_port: int) -> str:
    return f"http://127.0.0.1:{web_port}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc_port}%2Fproxy"


def wait_for_port(port: int, timeout: float = 15.0) -> bool:
    import socket

    end = time.monotonic() + timeout
    while time.monotonic() < end:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return True
        time.sleep(0.2)
    return False
