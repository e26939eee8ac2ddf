"""The rerun web viewer opened in headless Chromium (playwright, the system's chromium; no
browser download), for the viewer tests.

What the viewer shows is read from the page itself: rerun's page keeps its viewer handle
in ``window._handle``, and ``_handle.save_recording()`` encodes the recording the viewer
holds in memory as .rrd, which ``rerun rrd print`` lists (entity paths, rows per entity,
recording id). The viewer draws everything (streams and blueprint panels included) on one
canvas, so there is no DOM text to read; a screenshot shows it was drawn.

Network: only 127.0.0.1. Every other request the page makes is refused in the browser
(``blockedbyclient``); those are, in rerun 0.41: the page's Google font stylesheet, the
viewer's telemetry (tel.rerun.io), its update check (api.github.com) and its examples
manifest (app.rerun.io). The console errors they cause are the known-benign ones
(``BENIGN``); any other console error, uncaught page error or viewer panic fails.
"""

from __future__ import annotations

import base64
import os
import re
import signal
import subprocess
import tempfile
import threading
import time
from collections import defaultdict
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from clients.replay import rerun_executable
from tests.system import require

ARTIFACTS = Path(__file__).resolve().parent.parent / "test-artifacts"
LOAD_TIMEOUT_S = 120.0  # the viewer is ~30 MB of wasm, rendered in software on a busy machine

BENIGN = {
    # a refused non-loopback request, as Chromium reports it
    "blocked request": re.compile(r"^Failed to load resource: net::ERR_BLOCKED_BY_CLIENT(\.Inspector)?$"),
    # the viewer's own fetch() of a refused URL (telemetry, update check, examples), from its wasm
    "viewer fetch of a blocked URL": re.compile(r"^TypeError: Failed to fetch\s+at __wbg_fetch_\w+ \(http://127\.0\.0\.1:\d+/re_viewer\.js"),
}
_SAVE_RECORDING = """(() => {
  let bytes;
  try { bytes = window._handle.save_recording(); } catch (e) { return null; }  // no recording yet
  let s = "";
  for (let i = 0; i < bytes.length; i += 32768) s += String.fromCharCode.apply(null, bytes.subarray(i, i + 32768));
  return btoa(s);
})()"""
CHUNK = re.compile(r"with (\d+) rows .* - (/\S+) - data columns")


def rrd_contents(data: bytes) -> tuple[dict[str, int], set[str]]:
    """(rows per entity path, recording ids) of an encoded recording, from ``rerun rrd print``."""
    with tempfile.NamedTemporaryFile(suffix=".rrd") as fh:
        fh.write(data)
        fh.flush()
        out = subprocess.run([rerun_executable(), "rrd", "print", fh.name], capture_output=True, text=True, check=True).stdout
    rows: dict[str, int] = defaultdict(int)
    for m in CHUNK.finditer(out):
        rows[m.group(2)] += int(m.group(1))
    return dict(rows), set(re.findall(r'Recording,\s*"[^"]+",\s*"([^"]+)"', out))


@dataclass
class ViewerPage:
    page: Any
    console: list[tuple[str, str, str]] = field(default_factory=list)  # (type, text, url)
    page_errors: list[str] = field(default_factory=list)
    blocked: list[tuple[str, str]] = field(default_factory=list)  # (url, resource type)

    def open(self, url: str) -> None:
        def route(r: Any) -> None:
            if re.match(r"^(http|ws)://127\.0\.0\.1[:/]", r.request.url):
                r.continue_()
            else:
                self.blocked.append((r.request.url, r.request.resource_type))
                r.abort("blockedbyclient")

        self.page.on("console", lambda m: self.console.append((m.type, m.text, (m.location or {}).get("url", ""))))
        self.page.on("pageerror", lambda e: self.page_errors.append(str(e)))
        self.page.route("**/*", route)
        t0 = time.monotonic()
        self.page.goto(url, timeout=LOAD_TIMEOUT_S * 1000)
        self.page.wait_for_function("window._handle !== undefined", timeout=LOAD_TIMEOUT_S * 1000, polling=500)
        print(f"viewer page started in {time.monotonic() - t0:.1f} s")

    def recording(self) -> bytes | None:
        """The recording the viewer holds, encoded (None while it has none)."""
        data = self.page.evaluate(_SAVE_RECORDING)
        return None if data is None else base64.b64decode(data)

    def wait_for(self, predicate: Any, what: str, timeout: float = LOAD_TIMEOUT_S) -> tuple[dict[str, int], set[str]]:
        """Poll the viewer's recording until ``predicate(rows, ids)``; its contents."""
        deadline = time.monotonic() + timeout
        last: tuple[dict[str, int], set[str]] = ({}, set())
        while time.monotonic() < deadline:
            self.check_alive()
            data = self.recording()
            if data is not None:
                last = rrd_contents(data)
                if predicate(*last):
                    return last
            time.sleep(1.0)
        raise AssertionError(f"the viewer never showed {what}; it holds entities {sorted(last[0])}, recordings {last[1]}")

    def wait_rows(self, expected: dict[str, int], what: str, timeout: float = LOAD_TIMEOUT_S) -> tuple[dict[str, int], set[str]]:
        """Wait until the viewer holds exactly ``expected`` rows for each of its entities."""
        try:
            return self.wait_for(lambda rows, ids: {e: rows.get(e) for e in expected} == expected, what, timeout)
        except AssertionError:
            rows = rrd_contents(self.recording() or b"")[0] if self.recording() else {}
            diff = {e: f"viewer {rows.get(e)} != {n}" for e, n in expected.items() if rows.get(e) != n}
            raise AssertionError(f"the viewer never showed {what}: rows differ {diff}") from None

    def check_alive(self) -> None:
        panicked = self.page.evaluate("window._handle !== undefined && window._handle.has_panicked() ? (window._handle.panic_message() || 'panic') : null")
        assert panicked is None, f"the viewer crashed: {panicked}"

    def unexplained_errors(self) -> list[str]:
        """Console errors and page errors that are not in ``BENIGN`` (each benign one must be
        explained by a refused request of its own)."""
        blocked_urls = {u for u, _ in self.blocked}
        fetches = sum(1 for _, kind in self.blocked if kind == "fetch")
        out = [f"page error: {e}" for e in self.page_errors]
        for kind, text, url in self.console:
            if kind != "error":
                continue
            if BENIGN["blocked request"].match(text) and (url in blocked_urls or not url):
                continue
            if BENIGN["viewer fetch of a blocked URL"].match(text) and fetches > 0:
                fetches -= 1
                continue
            out.append(f"console error: {text[:500]}")
        return out

    def screenshot(self, name: str, tmp_path: Path) -> np.ndarray:
        """A screenshot (kept in ``tmp_path`` and copied to test-artifacts/), as a grey image."""
        from PIL import Image

        shot = tmp_path / f"{name}.png"
        self.page.screenshot(path=str(shot))
        ARTIFACTS.mkdir(exist_ok=True)
        (ARTIFACTS / shot.name).write_bytes(shot.read_bytes())
        return np.asarray(Image.open(shot).convert("L"), dtype=float)


def launch(playwright: Any) -> Any:
    exe = require("chromium")
    # software WebGL (SwiftShader) in headless mode: the viewer falls back to it from WebGPU
    return playwright.chromium.launch(executable_path=exe, headless=True, args=["--enable-unsafe-swiftshader", "--use-angle=swiftshader"], timeout=LOAD_TIMEOUT_S * 1000)


# ------------------------------------------------------------- the CLI as a user runs it
class Cli:
    """``servoplan ARGS`` in its own process group; its output read by a thread."""

    def __init__(self, args: list[str], env: dict[str, str] | None = None) -> None:
        import sys

        exe = str(Path(sys.executable).parent / "servoplan")
        base = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")} | {"RERUN_ANALYTICS": "0", "COLUMNS": "400"}
        self.proc = subprocess.Popen([exe, *args], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=base | (env or {}), start_new_session=True)
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))

    def wait_line(self, pattern: str, timeout: float = 90.0) -> re.Match[str]:
        deadline = time.monotonic() + timeout
        rx = re.compile(pattern)
        while time.monotonic() < deadline:
            for line in list(self.lines):
                m = rx.search(line)
                if m:
                    return m
            assert self.proc.poll() is None or self._reader.is_alive(), f"servoplan exited ({self.proc.returncode}): {self.output()}"
            time.sleep(0.1)
        raise AssertionError(f"servoplan never printed /{pattern}/: {self.output()}")

    def output(self) -> str:
        return "\n".join(self.lines)[-3000:]

    def descendants(self) -> set[int]:
        """Pids of the processes started by this one (the viewer and its wrapper)."""
        out: set[int] = set()
        todo = [self.proc.pid]
        while todo:
            pid = todo.pop()
            for task in Path(f"/proc/{pid}/task").glob("*"):
                try:
                    kids = [int(x) for x in (task / "children").read_text().split()]
                except OSError:
                    continue
                out.update(kids)
                todo.extend(kids)
        return out

    def stop(self, sig: int, timeout: float = 30.0) -> int:
        """Send ``sig`` to servoplan alone (as a terminal's Ctrl-C or a supervisor's SIGTERM
        reaches it) and wait for it; its exit code."""
        self.proc.send_signal(sig)
        try:
            return self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.kill()
            raise AssertionError(f"servoplan did not stop within {timeout} s of signal {sig}: {self.output()}") from None

    def kill(self) -> None:
        for pid in [self.proc.pid, *self.descendants()]:
            try:
                os.killpg(pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
        self.proc.wait(timeout=10)


def alive(pids: set[int]) -> set[int]:
    """Those of ``pids`` that still run (zombies count as gone)."""
    out = set()
    for pid in pids:
        try:
            state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if state != "Z":
            out.add(pid)
    return out


def port_open(port: int) -> bool:
    import socket

    with socket.socket() as s:
        return s.connect_ex(("127.0.0.1", port)) == 0


def wait_gone(pids: set[int], ports: list[int], timeout: float = 15.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if not alive(pids) and not any(port_open(p) for p in ports):
            return
        time.sleep(0.2)
    raise AssertionError(f"after servoplan stopped, still running: {alive(pids)}; still listening: {[p for p in ports if port_open(p)]}")


def iter_free_ports(n: int) -> Iterator[int]:
    from clients.local_service import free_port

    seen: set[int] = set()
    while len(seen) < n:
        p = free_port()
        if p not in seen:
            seen.add(p)
            yield p
