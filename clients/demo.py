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

import time
from pathlib import Path

from rich.console import Console
from rich.table import Table

from clients.local_service import free_port, start_service, stop_service, wait_healthy
from clients.roadmap_cache import cached_roadmap

CELL = "paper-experiment"


def run_demo(console: Console, out_dir: Path | None = None, max_steps: int = 2500, plant: str = "realistic") -> int:
    from clients.client import RemoteServo, ServiceError, ServoClient
    from planner.cell import load_cell
    from sim.episode import episode_ok, run_episode
    from sim.plant import controller_cell, make_plant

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
        # the id is the file's stem; a roadmap of the same cell certified by an older code is in the same cache directory
        roadmap_id = next((r["id"] for r in client.roadmaps() if r["id"] == rm_path.stem), None)
        if roadmap_id is None:
            console.print("[red]the service did not load the roadmap[/]")
            return 1
        execution = None if plant == "realistic" else controller_cell(cell, plant).execution.model_dump(mode="json")
        remote = RemoteServo(client, CELL, roadmap=roadmap_id, execution=execution)
        sim_plant = make_plant(cell, plant)
        t1 = time.perf_counter()
        try:
            res = run_episode(remote, sim_plant, max_steps=max_steps)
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
    table.add_column(no_wrap=True)
    table.add_column(overflow="fold")  # a path folds onto the next line whole, never cut to "..."
    table.add_row("result", "[green]converged, no violation[/]" if ok else f"[red]not a clean success ({res['reason']})[/]")
    table.add_row("steps", f"{res['steps']} ({res['time_s']:.1f} s simulated, {wall:.1f} s wall: {1e3 * wall / max(res['steps'], 1):.1f} ms per step, the plant's 1 kHz simulation included)")
    table.add_row("final pixel error", f"{res['final_error_px']:.2f} px (true, noise-free)")
    table.add_row("smallest clearance", f"{1e3 * res['min_clearance_m']:.1f} mm (dense exact distances along the executed motion; margin {1e3 * cell.collision.margin:.0f} mm)")
    table.add_row("violations", f"joint {v['joint']}, velocity {v['velocity']}, field of view {v['fov']}, collision {v['collision']}, "
                  f"certificate {v['certificate']} (of {res['certificate']['certified_answers']} answers audited)")
    table.add_row("roadmap", f"{rm_path}")
    if rec_path is not None:
        table.add_row("recording", f"{rec_path}")
        table.add_row("replay", f"servoplan replay {rec_path} --web")
    console.print(table)
    return 0 if ok else 1
