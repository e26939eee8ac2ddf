"""``servoplan replay FILE.rrd [--web]``: open a session recording in the rerun viewer.

The native viewer needs a display. ``--web`` serves rerun's web viewer and its gRPC proxy
on 127.0.0.1 only and prints the URL. The ``rerun`` on PATH is a Python wrapper around
the real binary, so the viewer runs in its own process group and is stopped as a group,
on Ctrl-C and on SIGTERM alike. ``--follow URL SESSION_ID`` feeds the viewer's stdin
(``rerun -``) with a running session's live recording (``clients.follow``).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from clients.follow import LiveRecording


def rerun_executable() -> str:
    here = Path(sys.executable).parent / "rerun"
    if here.exists():
        return str(here)
    found = shutil.which("rerun")
    if not found:
        raise FileNotFoundError("the rerun viewer is not installed (pip install rerun-sdk)")
    return found


def viewer_command(path: Path | None, web: bool, web_port: int = 9090, grpc_port: int = 9876) -> list[str]:
    """The rerun command line; ``path`` None: read the recording from stdin (``rerun -``)."""
    cmd = [rerun_executable()]
    if web:
        cmd += ["--serve-web", "--bind", "127.0.0.1", "--web-viewer-port", str(web_port), "--port", str(grpc_port)]
    return [*cmd, "-" if path is None else str(path)]


#: how every .rrd file begins (rerun's file header); ``rrd verify`` passes a file without one as "0 files"
RRD_MAGIC = b"RRF"


def check_recording(path: Path) -> str | None:
    """None if the file is a recording rerun can read, else what is wrong with it."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(4)
    except OSError as exc:
        return f"cannot read it ({exc.strerror or exc})"
    if len(head) < 4 or not head.startswith(RRD_MAGIC):
        return "not a rerun recording: the file is empty" if not head else f"not a rerun recording: an .rrd file starts with {RRD_MAGIC!r} and a version byte, this one with {head!r}"
    r = subprocess.run([rerun_executable(), "rrd", "verify", str(path)], capture_output=True, text=True)
    if r.returncode == 0 and "0 files verified" in r.stdout + r.stderr:  # a header and nothing rerun can read after it
        return "not a rerun recording: rerun finds nothing in it after the header (cut short?)"
    if r.returncode == 0:
        return None
    lines = [line.strip() for line in r.stderr.splitlines() if line.strip()]
    named = [line for line in lines if not line.startswith("Error: Verification failed")]  # rerun's summary line names nothing
    return (named or lines or ["unreadable"])[-1]


def start_viewer(path: Path | None, web: bool, web_port: int = 9090, grpc_port: int = 9876) -> subprocess.Popen:
    """The viewer on ``path``, or (None) on what is written to the returned process's stdin."""
    env = {**os.environ, "RERUN_ANALYTICS": "0"}
    subprocess.run([rerun_executable(), "analytics", "disable"], capture_output=True, env=env)
    return subprocess.Popen(viewer_command(path, web, web_port, grpc_port), start_new_session=True, env=env,
                            stdin=subprocess.PIPE if path is None else subprocess.DEVNULL,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL if web else None)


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


class _Terminated(Exception):
    """SIGTERM arrived: stop like Ctrl-C."""


def _on_sigterm(signum: int, frame: object) -> None:
    raise _Terminated()


def run_viewer(file: Path | None, web: bool, web_port: int, grpc_port: int, say: Callable[[str], None],
               follow: LiveRecording | None = None) -> int:
    """Run the viewer on ``file``, or on ``follow``'s live stream, until the viewer exits or
    Ctrl-C / SIGTERM; the viewer's whole process group is stopped either way. 0 on a clean
    stop, 1 when the live stream failed (the viewer keeps what it got until stopped)."""
    previous = signal.signal(signal.SIGTERM, _on_sigterm)
    # "Ctrl-C to stop" holds even when started with SIGINT ignored (a shell's background job)
    previous_int = signal.signal(signal.SIGINT, signal.default_int_handler)
    proc = start_viewer(file, web, web_port, grpc_port)
    copier: threading.Thread | None = None
    failed: list[str] = []
    try:
        if follow is not None:  # fed first: rerun reads stdin before it serves the web viewer
            assert proc.stdin is not None
            stdin = proc.stdin

            def sink(chunk: bytes) -> None:
                stdin.write(chunk)
                stdin.flush()

            def copy() -> None:
                try:
                    follow.copy_to(sink)
                    say(f"session {follow.session_id} is no longer active ({follow.received} bytes received); the viewer keeps its recording until Ctrl-C")
                except BrokenPipeError:
                    pass  # the viewer was closed
                except Exception as exc:  # noqa: BLE001 - reported, the viewer stays up
                    failed.append(str(exc))
                    say(f"error: {exc}")
                finally:
                    with contextlib.suppress(OSError):
                        stdin.close()

            copier = threading.Thread(target=copy, name="follow", daemon=True)
            copier.start()
        if web:
            if not wait_for_port(web_port):
                say(f"error: the web viewer did not start on 127.0.0.1:{web_port}")
                return 2
            say(f"web viewer: {web_url(web_port, grpc_port)}  (Ctrl-C to stop)")
        proc.wait()
    except (KeyboardInterrupt, _Terminated):
        pass
    finally:
        if follow is not None:
            follow.stop()
        stop_viewer(proc)
        if follow is not None:
            follow.close()
        if copier is not None:
            copier.join(timeout=5)
        signal.signal(signal.SIGTERM, previous)
        signal.signal(signal.SIGINT, previous_int)
    return 1 if failed else 0
