"""The rerun web viewer as a user sees it: ``servoplan replay FILE --web`` (a session
recording, a roadmap view) and ``servoplan replay --follow URL ID --web`` (a running
session), opened in headless Chromium (tests/browser.py says how the page is read).

Each test checks that the page loads without unexplained console errors, that the viewer
holds this recording (its id and entity paths, read back from the viewer's memory), that
a screenshot is not blank (kept in test-artifacts/), and that servoplan stops its viewer
(process group and ports) on SIGINT or SIGTERM."""

from __future__ import annotations

import signal
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from controller.task import ServoTask
from planner.cell import load_cell
from service.settings import Settings
from sim.plant import Plant
from tests.browser import Cli, ViewerPage, iter_free_ports, launch, rrd_contents, wait_gone
from tests.serving import running

SESSION_ENTITIES = {"/image/bounds", "/image/desired", "/image/features", "/world/obstacles/box", "/world/robot", "/world/camera",
                    "/series/joints/q", "/series/velocity/qd", "/series/servo/error_px"}


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = launch(p)
        try:
            yield b
        finally:
            b.close()


@pytest.fixture
def page(browser: Any) -> Iterator[ViewerPage]:
    ctx = browser.new_context(viewport={"width": 960, "height": 600})
    try:
        yield ViewerPage(ctx.new_page())
    finally:
        ctx.close()


def _open_replay(args: list[str], page: ViewerPage) -> tuple[Cli, list[int]]:
    web, grpc = iter_free_ports(2)
    cli = Cli(["replay", *args, "--web", "--web-port", str(web), "--grpc-port", str(grpc)])
    url = cli.wait_line(r"web viewer: (http://127\.0\.0\.1:\d+/\S+)").group(1)
    assert url.startswith(f"http://127.0.0.1:{web}/") and f"127.0.0.1%3A{grpc}" in url
    page.open(url)
    return cli, [web, grpc]


def _check_page(page: ViewerPage, name: str, tmp_path: Path) -> None:
    time.sleep(2)  # a few frames after the data arrived
    grey = page.screenshot(name, tmp_path)
    assert grey.std() > 20, f"{name}: the screenshot is nearly uniform (std {grey.std():.1f} grey levels)"
    assert len(np.unique(grey)) > 32, f"{name}: the screenshot has only {len(np.unique(grey))} grey levels"
    page.check_alive()
    assert page.unexplained_errors() == [], page.unexplained_errors()


def _stop(cli: Cli, sig: int, ports: list[int]) -> None:
    viewer = cli.descendants()
    assert viewer, "servoplan replay started no viewer process"
    rc = cli.stop(sig)
    assert rc == 0, f"exit {rc} after signal {sig}: {cli.output()}"
    wait_gone(viewer, ports)


def data_rows(data: bytes) -> dict[str, int]:
    """Rows per entity of a recording's data (not its blueprint's views and containers)."""
    return {e: n for e, n in rrd_contents(data)[0].items() if e.split("/")[1] in ("image", "world", "series", "log", "info")}


def _record_session(path: Path, session_id: str, steps: int) -> None:
    from tests.test_recording import record

    record(ServoTask.from_cell(load_cell("paper-experiment")), path, session_id, steps).close()


def test_replay_of_a_session_in_the_browser(page: ViewerPage, tmp_path: Path) -> None:
    path = tmp_path / "session.rrd"
    _record_session(path, "browser-replay", 12)
    cli, ports = _open_replay([str(path)], page)
    try:
        in_file = data_rows(path.read_bytes())
        assert SESSION_ENTITIES <= set(in_file)
        t0 = time.monotonic()
        rows, ids = page.wait_rows(in_file, "every row of the recording")
        print(f"viewer had the recording {time.monotonic() - t0:.1f} s after the page started")
        assert ids == {"browser-replay"}
        _check_page(page, "replay-session", tmp_path)
    except BaseException:
        cli.kill()
        raise
    _stop(cli, signal.SIGTERM, ports)


def test_roadmap_view_in_the_browser(page: ViewerPage, tmp_path: Path) -> None:
    rm, rrd = tmp_path / "rm.npz", tmp_path / "roadmap.rrd"
    build = Cli(["roadmap", "build", "paper-experiment", "--milestones", "40", "--out", str(rm)])
    assert build.proc.wait(timeout=300) == 0, build.output()
    info = Cli(["roadmap", "info", str(rm), "--cell", "paper-experiment", "--rerun", str(rrd)])
    assert info.proc.wait(timeout=120) == 0, info.output()
    info.wait_line(rf"servoplan replay {rrd}")
    cli, ports = _open_replay([str(rrd)], page)
    try:
        rows, ids = page.wait_for(lambda rows, ids: {"/world/milestones", "/world/edges", "/world/obstacles/box", "/info"} <= set(rows), "the roadmap's entities")
        assert len(ids) == 1 and next(iter(ids)).startswith("roadmap-")
        _check_page(page, "replay-roadmap", tmp_path)
    except BaseException:
        cli.kill()
        raise
    _stop(cli, signal.SIGINT, ports)


class SimulatedCell(threading.Thread):
    """A cell controller stepping a service session about once a second until stopped
    (bounded). Slow on purpose: the viewer renders in software here and ingests a few steps
    of this recording (about 15 kB each) per second on a busy machine; a faster cell would
    test how far the browser lags, not the live view."""

    def __init__(self, url: str, sid: str, max_steps: int = 600, period_s: float = 1.0) -> None:
        super().__init__(daemon=True)
        self.url, self.sid, self.max_steps, self.period_s = url, sid, max_steps, period_s
        self.plant = Plant.from_cell(load_cell("paper-experiment"))
        self.halt = threading.Event()
        self.steps = 0
        self.error: str | None = None

    def run(self) -> None:
        with httpx.Client(base_url=self.url, timeout=20) as http:
            while not self.halt.is_set() and self.steps < self.max_steps:
                q, f, t = self.plant.measure()
                body = {"q": q.tolist(), "features": [r.tolist() if np.all(np.isfinite(r)) else None for r in f], "t": t}
                r = http.post(f"/v1/sessions/{self.sid}/step", json=body)
                if r.status_code != 200:
                    self.error = f"{r.status_code} {r.text}"
                    return
                self.plant.apply(r.json()["qdot"])
                self.steps += 1
                self.halt.wait(self.period_s)


def test_live_view_of_a_running_session(page: ViewerPage, tmp_path: Path) -> None:
    settings = Settings(recordings_dir=tmp_path / "recordings", watchdog_s=120.0)
    with running(settings, recorder_factory="default") as url:
        sid = httpx.post(url + "/v1/sessions", json={"cell": "paper-experiment"}, timeout=60).json()["id"]
        cell = SimulatedCell(url, sid)
        cli = None
        try:
            cli, ports = _open_replay(["--follow", url, sid], page)
            rows, ids = page.wait_for(lambda rows, ids: {"/image/bounds", "/image/desired", "/world/obstacles/box"} <= set(rows), "the new session's static entities")
            assert ids == {sid} and "/series/servo/error_px" not in rows
            cell.start()  # the cell starts stepping while the viewer watches
            rows, _ = page.wait_for(lambda rows, ids: SESSION_ENTITIES <= set(rows), "the running session's entities")
            first, stepped = rows["/series/servo/error_px"], cell.steps
            rows, _ = page.wait_for(lambda rows, ids: rows.get("/series/servo/error_px", 0) >= first + 3, "new steps arriving", timeout=90)
            assert cell.steps > stepped and cell.error is None, cell.error
            _check_page(page, "replay-follow", tmp_path)

            cell.halt.set()
            cell.join(30)
            assert httpx.delete(f"{url}/v1/sessions/{sid}", timeout=20).status_code == 200
            cli.wait_line(rf"session {sid} is no longer active", timeout=60)
            in_file = data_rows((settings.recordings_dir / f"{sid}.rrd").read_bytes())  # the finished recording on the service
            assert in_file["/series/servo/error_px"] == cell.steps
            page.wait_rows(in_file, "every row of the finished recording", timeout=90)
        except BaseException:
            if cli is not None:
                cli.kill()
            raise
        finally:
            cell.halt.set()
        _stop(cli, signal.SIGTERM, ports)


def test_follow_refuses_an_unknown_session_before_starting_a_viewer(tmp_path: Path) -> None:
    with running(Settings(recordings_dir=tmp_path / "recordings"), recorder_factory="default") as url:
        cli = Cli(["replay", "--follow", url, "0123456789abcdef", "--web"])
        assert cli.proc.wait(timeout=60) == 2
        cli.wait_line(r"error: --follow: 404: no session '0123456789abcdef'")
