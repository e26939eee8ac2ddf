"""``servoplan demo``: the main job on the bundled ``paper-experiment`` cell.

1. build the cell's roadmap, or reuse the cached one (keyed by the cell's content hash);
2. start the service on 127.0.0.1 on a free port, with that roadmap and a recordings
   directory;
3. drive the simulated cell (actual target and camera, not the controller's estimates)
   through a servo session over REST until it converges or gives up;
4. fetch the session's recording, stop the service, print a summary.

Exit 0 only when the task converged with no violation of any kind.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.table import Table

CELL = "paper-experiment"


def cache_dir() -> Path:
    return Path(os.environ.get("SERVOPLAN_CACHE", Path.home() / ".cache" / "servoplan"))


def cached_roadmap(cell: Any, milestones: int = 2000, seed: int = 0, console: Console | None = None, directory: Path | None = None):  # noqa: ANN201
    """The cell's roadmap from the cache (keyed by its content hash), built if missing:
    (roadmap, path, reused)."""
    from planner.roadmap import Roadmap, RoadmapError, build_roadmap

    directory = directory or cache_dir() / "roadmaps"
    path = directory / f"{cell.name}-{cell.content_hash()[:16]}-{milestones}-{seed}.npz"
    if path.is_file():
        try:
            return Roadmap.load(path, cell), path, True
        except RoadmapError as exc:
            if console:
                console.print(f"[yellow]cached roadmap unusable, rebuilding:[/] {exc}")
    if console:
        console.print(f"building the roadmap of {cell.name} ({milestones} milestones, once; cached in {directory}) ...")
    rm = build_roadmap(cell, milestones=milestones, seed=seed)
    rm.save(path)
    return rm, path, False


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def start_service(port: int, roadmaps: Path, recordings: Path | None, log: Path) -> subprocess.Popen:
    exe = Path(sys.executable).parent / "servoplan"
    cmd = [str(exe), "serve", "--host", "127.0.0.1", "--port", str(port), "--roadmaps", str(roadmaps)]
    if recordings is not None:
        cmd += ["--recordings", str(recordings)]
    env = {k: v for k, v in os.environ.items() if k not in ("SERVOPLAN_TOKEN", "SERVOPLAN_RECORDINGS")}
    return subprocess.Popen(cmd, stdout=open(log, "w"), stderr=subprocess.STDOUT, start_new_session=True, env=env)


def stop_service(proc: subprocess.Popen) -> None:
    if proc.poll() is not None:
        return
    os.killpg(proc.pid, signal.SIGINT)
    try:
        proc.wait(timeout=15)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()


def wait_healthy(url: str, proc: subprocess.Popen, timeout: float = 90.0) -> bool:
    import httpx

    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if proc.poll() is not None:
            return False
        try:
            if httpx.get(f"{url}/healthz", timeout=1.0).status_code == 200:
                return True
        except httpx.HTTPError:
            pass
        time.sleep(0.25)
    return False


def run_demo(console: Console, out_dir: Path | None = None, max_steps: int = 2500) -> int:
    from clients.client import RemoteServo, ServiceError, ServoClient
    from clients.plant import Plant
    from clients.sim import episode_ok, run_episode
    from planner.cell import load_cell

    out_dir = out_dir or Path("out") / "demo"
    out_dir.mkdir(parents=True, exist_ok=True)
    cell = load_cell(CELL)
    console.print(f"[bold]servoplan demo[/]: {cell.name}: {cell.description}")
    t0 = time.perf_counter()
    rm, rm_path, reused = cached_roadmap(cell, console=console)
    s = rm.summary()
    console.print(f"roadmap {'reused' if reused else 'built'} in {time.perf_counter() - t0:.1f} s: {s['milestones']} milestones, {s['edges']} edges, {s['boxes']} certified boxes")

    port = free_port()
    url = f"http://127.0.0.1:{port}"
    recordings = out_dir / "recordings"
    log = out_dir / "service.log"
    proc = start_service(port, rm_path.parent, recordings, log)
    try:
        if not wait_healthy(url, proc):
            console.print(f"[red]the service did not start; see {log}[/]")
            return 1
        console.print(f"service up at {url} (log {log})")
        client = ServoClient(url)
        roadmap_id = next((r["id"] for r in client.roadmaps() if r.get("cell_hash") == cell.content_hash()), None)
        if roadmap_id is None:
            console.print("[red]the service did not load the roadmap[/]")
            return 1
        remote = RemoteServo(client, CELL, roadmap=roadmap_id)
        plant = Plant.from_cell(cell)
        t1 = time.perf_counter()
        try:
            res = run_episode(remote, plant, max_steps=max_steps)
        except ServiceError as exc:
            console.print(f"[red]the service failed the episode:[/] {exc}")
            return 1
        wall = time.perf_counter() - t1
        session = remote.session_id
        remote.close()
        rec_path = out_dir / f"{session}.rrd"
        try:
            client.recording(session, rec_path)
        except ServiceError as exc:
            console.print(f"[yellow]no recording:[/] {exc}")
            rec_path = None
        client.close()
    finally:
        stop_service(proc)

    ok = episode_ok(res)
    v = res["violations"]
    table = Table(title=f"demo: {cell.name} over REST, session {session}", show_header=False)
    table.add_row("result", "[green]converged, no violation[/]" if ok else f"[red]not a clean success ({res['reason']})[/]")
    table.add_row("steps", f"{res['steps']} ({res['time_s']:.1f} s simulated, {wall:.1f} s wall, {1e3 * wall / max(res['steps'], 1):.1f} ms per REST step)")
    table.add_row("final pixel error", f"{res['final_error_px']:.2f} px (true, noise-free)")
    table.add_row("smallest clearance", f"{1e3 * res['min_clearance_m']:.1f} mm (dense FCL along the executed motion; margin {1e3 * cell.collision.margin:.0f} mm)")
    table.add_row("violations", f"joint {v['joint']}, velocity {v['velocity']}, field of view {v['fov']}, collision {v['collision']}")
    table.add_row("roadmap", f"{rm_path}")
    if rec_path is not None:
        table.add_row("recording", f"{rec_path}")
        table.add_row("replay", f"servoplan replay {rec_path} --web")
    console.print(table)
    return 0 if ok else 1
