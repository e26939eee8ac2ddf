"""The ``servoplan`` command line."""

from __future__ import annotations

import json
import os
import sys
from collections.abc import Callable
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Any, Optional

import typer
from rich.console import Console
from rich.text import Text
from rich.table import Table

app = typer.Typer(add_completion=False, no_args_is_help=True, help="Constraint-aware visual servoing: roadmaps, service, simulation, benchmarks.")
roadmap_app = typer.Typer(no_args_is_help=True, help="Build and inspect collision-free roadmaps.")
app.add_typer(roadmap_app, name="roadmap")
robot_app = typer.Typer(no_args_is_help=True, help="Robot model tools.")
app.add_typer(robot_app, name="robot")
console = Console(soft_wrap=True)  # a path or an id in a message is never wrapped inside it
err = Console(stderr=True, soft_wrap=True)


def _say_error(msg: object) -> None:
    """One error line on stderr: never wrapped (a path stays copyable), never read as markup."""
    err.print(Text.assemble(("error:", "bold red"), " ", str(msg)), soft_wrap=True, highlight=False)


def _fail(msg: str, code: int = 2) -> None:
    _say_error(msg)
    raise typer.Exit(code)


def _load_cell(cell: str):  # noqa: ANN202
    from planner.cell import CellError, load_cell

    try:
        return load_cell(cell)
    except CellError as exc:
        _fail(str(exc))


@robot_app.command("acm")
def robot_acm(
    urdf: Annotated[str, typer.Argument(help="URDF file, or a bundled robot's file name (crs_a465.urdf)")],
    samples: Annotated[int, typer.Option(min=10, max=1_000_000, help="random configurations to sample")] = 2000,
    seed: Annotated[int, typer.Option(help="random seed: same seed, same file")] = 0,
    clearance: Annotated[float, typer.Option(min=0.0, max=0.2, help="[m] pairs closer than this in >= 95% of the samples are disabled; at least the cells' margin")] = 0.02,
    out: Annotated[Optional[Path], typer.Option("--out", "-o", help="file to write (default: <robot>.acm.toml beside the URDF)")] = None,
) -> None:
    """Derive the allowed-collision matrix by sampling: link pairs always closer than the
    clearance are not checked for self-collision; the file records every pair's rates."""
    from importlib import resources

    from planner import acm
    from planner.acm_sampling import generate
    from planner.urdf import UrdfError

    path = Path(urdf)
    if not path.is_file():
        bundled = Path(str(resources.files("planner.robots").joinpath(urdf)))
        if not bundled.is_file():
            _fail(f"{urdf}: no such URDF file, and not a bundled robot")
        path = bundled
    try:
        result = generate(path, samples=samples, seed=seed, clearance=clearance)
    except (UrdfError, ValueError) as exc:
        _fail(f"{path.name}: {exc}")
    target = out or acm.acm_path(path)
    target.write_text(result.to_toml(path.name), encoding="utf-8")
    table = Table(title=f"{path.name}: {samples} samples")
    for col in ("links", "reason", "in contact", f"within {clearance * 1e3:g} mm", "min distance [mm]"):
        table.add_column(col, overflow="fold")  # a narrow terminal folds a value onto the next line, never cuts it to "…"
    for p in sorted(result.pairs, key=lambda p: (p.reason, p.links)):
        table.add_row(" / ".join(p.links), p.reason, f"{p.collided:.1%}", f"{p.within:.1%}", f"{p.min_distance * 1e3:.1f}")
    console.print(table)
    console.print(f"{len(result.disabled)} pairs disabled; wrote {target}")


@roadmap_app.command("build")
def roadmap_build(
    cell: Annotated[str, typer.Argument(help="a cell name (bundled: paper-experiment, paper-simulation, ur5-shelf, a465-post, a465-bin; or one in $SERVOPLAN_CELLS) or a cell TOML file")],
    out: Annotated[Path, typer.Option("--out", "-o", help="roadmap file to write (.npz)")],
    milestones: Annotated[int, typer.Option(min=2, max=200_000, help="milestones to grow the PRM to")] = 1000,
    seed: Annotated[int, typer.Option(help="OMPL random seed: same seed, same roadmap")] = 0,
    neighbors: Annotated[int, typer.Option(min=1, max=100, help="PRM nearest neighbours tried per milestone")] = 10,
    scheduler: Annotated[Optional[str], typer.Option(help="address of an existing Dask scheduler (tcp://host:port); default: a local cluster of this machine's cores")] = None,
    workers: Annotated[Optional[int], typer.Option(min=1, help="local cluster processes (default: one per core)")] = None,
    serial: Annotated[bool, typer.Option("--serial", help="build in this process, no cluster")] = False,
) -> None:
    """Build a PRM over the joint limits with clearance validity and DCC-certified edges, the edges checked on Dask."""
    from planner.roadmap import build_roadmap

    c = _load_cell(cell)
    with _executor(scheduler, workers, serial) as executor, _progress("PRM") as bar:
        rm = build_roadmap(c, milestones=milestones, seed=seed, k_neighbors=neighbors, progress=_phases(bar, c.name), executor=executor)
    rm.save(out)
    _print_summary(rm.summary(), f"roadmap {out}")


def _progress(title: str):  # noqa: ANN202
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    return Progress(TextColumn(f"[bold]{title}[/] {{task.description}}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), console=err)


def _phases(bar: Any, name: str) -> Callable[[str, int, int], None]:
    """A roadmap build's ``progress(phase, done, total)``: one bar per phase."""
    tasks: dict[str, int] = {}

    def progress(phase: str, done: int, total: int) -> None:
        if phase not in tasks:
            tasks[phase] = bar.add_task(f"{name}: {phase}", total=total)
        bar.update(tasks[phase], completed=done, total=total)

    return progress


@contextmanager
def _executor(scheduler: str | None, workers: int | None, serial: bool):  # noqa: ANN202
    """The map-like executor of a batch command: None (this process) or a Dask cluster's."""
    if serial:
        if scheduler is not None or workers is not None:
            _fail("--serial runs in this process: drop --scheduler and --workers")
        yield None
        return
    if scheduler is not None and workers is not None:
        _fail("--workers sizes a local cluster; an existing one (--scheduler) has its own workers")
    from clients.cluster import ClusterError, cluster

    try:
        with cluster(scheduler=scheduler, workers=workers) as executor:
            err.print(f"dask: {executor.workers} workers" + (f" at {scheduler}" if scheduler else " on this machine (127.0.0.1)"))
            yield executor
    except ClusterError as exc:
        _fail(f"--scheduler: {exc}")


@roadmap_app.command("info")
def roadmap_info(
    file: Annotated[Path, typer.Argument(help="roadmap file (.npz)")],
    cell: Annotated[Optional[str], typer.Option(help="also check that the roadmap matches this cell")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="print JSON instead of a table")] = False,
    rerun_out: Annotated[Optional[Path], typer.Option("--rerun", help="also write the milestones as tool positions in 3-D with the obstacles (.rrd)")] = None,
) -> None:
    """What a roadmap holds."""
    from planner.roadmap import Roadmap, RoadmapError

    try:
        rm = Roadmap.load(file, _load_cell(cell) if cell else None)
    except RoadmapError as exc:
        _fail(str(exc))
    if rerun_out is not None:
        from clients.roadmap_view import write_roadmap_recording

        target_cell = _load_cell(cell or str(rm.meta.get("cell")))
        try:
            rm.check_cell(target_cell, file)
        except RoadmapError as exc:
            _fail(f"{exc}; pass --cell with the cell it was built for")
        write_roadmap_recording(rm, target_cell, rerun_out)
        err.print(f"wrote {rerun_out}: open it with `servoplan replay {rerun_out}`")
    if as_json:
        print(json.dumps(rm.summary(), indent=2))
    else:
        _print_summary(rm.summary(), f"roadmap {file}")


def _print_summary(summary: dict, title: str) -> None:
    table = Table(title=title, show_header=False)
    for k, v in summary.items():
        table.add_row(k, f"{v:.4g}" if isinstance(v, float) else str(v))
    console.print(table)


@app.command()
def demo(
    plant: Annotated[str, typer.Option(help="realistic (the cell's [execution]: latency, encoder error, 30 fps, quintic-PID at 1 kHz) or ideal (q += dt·q̇)")] = "realistic",
) -> None:
    """The main job on the bundled paper-experiment cell."""
    from clients.demo import run_demo

    if plant not in ("realistic", "ideal"):
        _fail(f"--plant must be realistic or ideal, got {plant!r}")
    raise typer.Exit(run_demo(console, plant=plant))


@app.command()
def sim(
    cell: Annotated[str, typer.Argument(help="a cell name (bundled: paper-experiment, paper-simulation, ur5-shelf, a465-post, a465-bin; or one in $SERVOPLAN_CELLS) or a cell TOML file")],
    controller: Annotated[str, typer.Option(help="mpc or ibvs")] = "mpc",
    url: Annotated[Optional[str], typer.Option(help="drive a running service over REST instead of in-process")] = None,
    json_out: Annotated[Optional[Path], typer.Option("--json", help="write the summary as JSON")] = None,
    max_steps: Annotated[Optional[int], typer.Option(min=1, help="give up after this many steps (default: 180 s simulated)")] = None,
    noise: Annotated[float, typer.Option(min=0.0, help="Gaussian pixel noise, std per coordinate [px]")] = 0.0,
    seed: Annotated[int, typer.Option(help="random seed of noise and dropout")] = 0,
    plant: Annotated[str, typer.Option(help="realistic (the cell's [execution]) or ideal (then --tracking chooses the inner loop)")] = "realistic",
    tracking: Annotated[str, typer.Option(help="with --plant ideal: ideal (q += dt·q̇) or pid (quintic reference, 1 kHz PID, no latency)")] = "ideal",
    delay: Annotated[int, typer.Option(min=0, help="camera frames of delay")] = 0,
    dropout: Annotated[float, typer.Option(min=0.0, max=1.0, help="probability a point is lost in a frame")] = 0.0,
    token: Annotated[Optional[str], typer.Option(help="bearer token for --url (default: $SERVOPLAN_TOKEN)")] = None,
    roadmap: Annotated[Optional[str], typer.Option(help="with --url: roadmap id on the service; default: one loaded for this cell, if any; 'none' for none")] = None,
    plot: Annotated[Optional[Path], typer.Option(help="write the paper's Figures 3-6 (PNG) for this episode to this directory")] = None,
    tuning: Annotated[str, typer.Option(help="the MPC's weights and horizon: default (the cell's [mpc]) or a name from the cell's [mpc.tunings]")] = "default",
) -> None:
    """A simulated cell controller: the actual camera and target, ground truth, a summary; exit 0 only when converged with zero violations."""
    import os

    if controller not in ("mpc", "ibvs"):
        _fail(f"--controller must be mpc or ibvs, got {controller!r}")
    if tuning != "default" and controller != "mpc":
        _fail("--tuning chooses the MPC's weights; it does not apply to --controller ibvs")
    if url is None and (token is not None or roadmap is not None):
        _fail("--token and --roadmap only make sense with --url")
    if url is not None and controller != "mpc":
        _fail("--controller ibvs: the service serves only the DCC-certified MPC controller; run IBVS in-process (no --url)")
    if url is not None and token is None:
        token = os.environ.get("SERVOPLAN_TOKEN") or None
    if tracking not in ("ideal", "pid"):
        _fail(f"--tracking must be ideal or pid, got {tracking!r}")
    if plant not in ("realistic", "ideal"):
        _fail(f"--plant must be realistic or ideal, got {plant!r}")
    if plant == "realistic" and (tracking != "ideal" or delay):
        _fail("--tracking and --delay only apply with --plant ideal (the realistic plant takes them from the cell's [execution])")
    from sim.episode import sim_command

    raise typer.Exit(
        sim_command(
            console,
            cell,
            controller=controller,
            json_out=json_out,
            max_steps=max_steps,
            noise_px=noise,
            seed=seed,
            tracking=tracking,
            plant=plant,
            delay_steps=delay,
            dropout=dropout,
            url=url,
            token=token,
            roadmap=roadmap,
            plot_dir=plot,
            tuning=tuning,
        )
    )


@app.command()
def serve(
    host: Annotated[Optional[str], typer.Option(help="address to bind (default $SERVOPLAN_HOST or 127.0.0.1); non-loopback needs a token")] = None,
    port: Annotated[Optional[int], typer.Option(min=1, max=65535, help="port (default $SERVOPLAN_PORT or 8000)")] = None,
    roadmaps: Annotated[Optional[Path], typer.Option(help="directory of roadmaps (*.npz) to load and serve (default $SERVOPLAN_ROADMAPS)")] = None,
    recordings: Annotated[Optional[Path], typer.Option(help="directory for the sessions' .rrd recordings (default $SERVOPLAN_RECORDINGS; unset: no recording)")] = None,
    token_env: Annotated[str, typer.Option(help="environment variable that holds the bearer token (never pass a token on the command line)")] = "SERVOPLAN_TOKEN",
    max_sessions: Annotated[Optional[int], typer.Option(min=1, help="live sessions at once (default $SERVOPLAN_MAX_SESSIONS or 16)")] = None,
    watchdog: Annotated[Optional[float], typer.Option(min=0.01, help="halt a session not stepped for this many seconds (default $SERVOPLAN_WATCHDOG_S or 5)")] = None,
    log_level: Annotated[str, typer.Option(help="uvicorn and event log level")] = "info",
    workers: Annotated[Optional[int], typer.Option(min=1, max=64, help="processes that hold the sessions (default $SERVOPLAN_WORKERS or 1: in the HTTP process)")] = None,
    cells: Annotated[Optional[Path], typer.Option(help="directory of cell files (*.toml, with their URDFs and meshes) to serve by name beside the bundled ones (default $SERVOPLAN_CELLS)")] = None,
    package_path: Annotated[Optional[list[Path]], typer.Option(help="directory searched for package:// meshes (repeatable; before $ROS_PACKAGE_PATH)")] = None,
    replica: Annotated[Optional[str], typer.Option(help="this replica's name behind a load balancer (default $SERVOPLAN_REPLICA): session ids become NAME-<hex>, see deploy/haproxy.cfg")] = None,
) -> None:
    """The servo service (uvicorn). Without a token it binds loopback only."""
    from service.settings import Settings, SettingsError, check_bind

    try:
        settings = Settings.from_env(token_env=token_env, host=host, port=port, roadmaps_dir=roadmaps, recordings_dir=recordings, max_sessions=max_sessions, watchdog_s=watchdog, workers=workers, cells_dir=cells, replica=replica)
        check_bind(settings.host, settings.token)
    except SettingsError as exc:
        _fail(str(exc))
    def named(option: str, given: object, env: str) -> str:
        """The option, or the environment variable the value came from."""
        return option if given is not None else f"${env}"

    if settings.roadmaps_dir is not None and not settings.roadmaps_dir.is_dir():
        _fail(f"{named('--roadmaps', roadmaps, 'SERVOPLAN_ROADMAPS')}: {settings.roadmaps_dir} is not a directory")
    if settings.cells_dir is not None and not settings.cells_dir.is_dir():
        _fail(f"{named('--cells', cells, 'SERVOPLAN_CELLS')}: {settings.cells_dir} is not a directory")
    if settings.recordings_dir is not None:
        try:
            settings.recordings_dir.mkdir(parents=True, exist_ok=True)
            probe = settings.recordings_dir / f".servoplan-write-check-{os.getpid()}"
            probe.touch()
            probe.unlink()
        except OSError as exc:
            _fail(f"{named('--recordings', recordings, 'SERVOPLAN_RECORDINGS')}: {settings.recordings_dir} cannot hold recordings "
                  f"({exc.strerror or type(exc).__name__}); give a writable directory")
    if package_path:
        from planner.urdf import prepend_package_path

        prepend_package_path(package_path)
    import uvicorn

    from service import logs
    from service.app import create_app

    from service.server import config

    logs.configure(log_level)
    app_ = create_app(settings)
    server = uvicorn.Server(config(app_, settings, log_level=log_level))
    try:
        server.run()
    except KeyboardInterrupt:  # as uvicorn.run: SIGINT re-raised after the graceful shutdown
        pass
    if not server.started:
        raise typer.Exit(3)  # as uvicorn.run: the app did not start (see the log)


@app.command()
def bench(
    quick: Annotated[bool, typer.Option(help="small sizes: finishes in about a minute")] = False,
    json_out: Annotated[Optional[Path], typer.Option("--json", help="write the figures as JSON")] = None,
    only: Annotated[Optional[str], typer.Option(help="comma-separated sections to run")] = None,
    readme: Annotated[Optional[Path], typer.Option("--readme", help="after the run, regenerate this file's <!-- bench:begin --> block from the record")] = None,
) -> None:
    """The performance table: every figure with its budget and whether it is met.

    The committed record is `servoplan bench --json docs/bench/latest.json --readme README.md`."""
    from bench.runner import run_bench

    raise typer.Exit(run_bench(console, quick=quick, json_out=json_out, only=only.split(",") if only else None, readme=readme))


@app.command("bench-table")
def bench_table(
    record: Annotated[Path, typer.Argument(help="a bench record written by `servoplan bench --json`")] = Path("docs/bench/latest.json"),
    readme: Annotated[Optional[Path], typer.Option("--readme", help="rewrite this file's <!-- bench:begin --> ... <!-- bench:end --> block")] = None,
    check: Annotated[bool, typer.Option("--check", help="with --readme: only compare, exit 1 when the block differs")] = False,
) -> None:
    """The README's performance table from a bench record (printed, or written into the README)."""
    from bench.record import RecordError
    from bench.runner import bench_table as make_table

    try:
        code, text = make_table(record, readme, check)
    except RecordError as exc:
        _say_error(exc)
        raise typer.Exit(2) from None
    print(text)
    raise typer.Exit(code)


@app.command()
def replay(
    file: Annotated[Optional[Path], typer.Argument(help="a session recording (.rrd); omit with --follow")] = None,
    web: Annotated[bool, typer.Option(help="serve the web viewer on 127.0.0.1 instead of opening the native viewer")] = False,
    web_port: Annotated[int, typer.Option(min=1, max=65535, help="HTTP port of the web viewer")] = 9090,
    grpc_port: Annotated[int, typer.Option(min=1, max=65535, help="gRPC port the web viewer reads from")] = 9876,
    follow: Annotated[Optional[tuple[str, str]], typer.Option(metavar="URL SESSION_ID", help="watch a running session of the service at URL live (its recording as it is written)")] = None,
    token: Annotated[Optional[str], typer.Option(help="bearer token for --follow (default: $SERVOPLAN_TOKEN)")] = None,
) -> None:
    """Open a recording in the rerun viewer (native, or --web on 127.0.0.1), or --follow a running session."""
    from clients.replay import check_recording, run_viewer

    if (file is None) == (follow is None):
        _fail("give a recording FILE or --follow URL SESSION_ID (not both)")
    if not web and not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY"):
        _fail("no display for the native viewer; use --web to serve the web viewer on 127.0.0.1")
    live = None
    if follow is not None:
        from clients.client import ServiceError
        from clients.follow import LiveRecording

        url, session_id = follow
        live = LiveRecording(url, session_id, token or os.environ.get("SERVOPLAN_TOKEN") or None)
        try:
            live.open()
        except ServiceError as exc:
            live.close()
            _fail(f"--follow: {exc}")
    else:
        assert file is not None
        if not file.is_file():
            _fail(f"{file}: no such recording")
        problem = check_recording(file)
        if problem and "footer" not in problem:
            _fail(f"{file}: not a readable rerun recording: {problem}")
    raise typer.Exit(run_viewer(file, web, web_port, grpc_port, lambda text: (err if text.startswith("error") else console).print(text, markup=False, highlight=False, soft_wrap=True), follow=live))


def _grow_campaign(c: Any, episodes: int, seed: int, names: list[str], milestones: int, plant: str, max_time: float,
                   max_steps: int | None, capacity: int, json_out: Path | None) -> int:
    """``campaign --grow-regions``: ``sim.campaign.run_grow_comparison``, a table, the JSON."""
    from sim.campaign import run_grow_comparison
    from sim.episode import json_safe

    names = [n for n in names if n != "ibvs"]
    if not names:
        _fail("--grow-regions: choose an MPC controller (mpc, mpc-roadmap); ibvs uses no regions")
    roadmap_path = None
    if "mpc-roadmap" in names:
        from clients.roadmap_cache import cached_roadmap

        _, roadmap_path, cached = cached_roadmap(c, milestones=milestones, console=err)
        err.print(f"roadmap {'reused' if cached else 'built'}: {roadmap_path}")
    with _progress("campaign, without and with grown regions") as bar:
        task = bar.add_task(c.name, total=2 * episodes * len(names))
        res = run_grow_comparison(c, episodes, seed, names, roadmap_path, capacity, progress=lambda k, total: bar.update(task, completed=k),
                                  plant=plant, max_steps=max_steps, max_time_s=max_time,
                                  rows_out=None if json_out is None else json_out.with_suffix(".rows.jsonl"))
    table = Table(title=f"campaign {c.name}: {episodes} episodes, seed {seed}, without / with grown regions (store of {capacity} boxes)")
    for col in ("controller", "success", "median steps", "median steps to converge", "median wall / episode", "controller ms / step", "shorter/longer/same", "store"):
        table.add_column(col, overflow="fold")  # a narrow terminal folds a value onto the next line, never cuts it to "…"
    for name, e in res["controllers"].items():
        a, b = e["without"], e["with"]

        def pair(k: str, fmt: str) -> str:
            return " / ".join("–" if x[k] is None else format(x[k], fmt) for x in (a, b))

        table.add_row(name, f"{a['successes']} / {b['successes']} of {a['episodes']}", pair("median_steps", ".0f"), pair("median_steps_to_converge", ".0f"),
                      pair("median_wall_s", ".1f") + " s", pair("median_controller_ms_per_step", ".2f"),
                      f"{e['episodes_shorter']}/{e['episodes_longer']}/{e['episodes_same']}", f"{b['store']['boxes']} boxes, {b['store']['evicted']} evicted")
    console.print(table)
    if json_out is not None:
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(json.dumps(json_safe(res), indent=2) + "\n")
    return 0


@app.command()
def campaign(
    cell: Annotated[str, typer.Argument(help="a cell name (bundled, or one in $SERVOPLAN_CELLS) or a cell TOML file")],
    episodes: Annotated[int, typer.Option(min=1, max=10_000, help="randomized episodes")] = 20,
    seed: Annotated[int, typer.Option(help="campaign seed: same seed, same episodes")] = 0,
    controllers: Annotated[str, typer.Option(help="comma-separated: mpc, mpc-roadmap, ibvs")] = "mpc,mpc-roadmap,ibvs",
    out: Annotated[Optional[Path], typer.Option(help="directory for episodes.csv, summary.json and campaign.png")] = None,
    json_out: Annotated[Optional[Path], typer.Option("--json", help="write the summary as JSON")] = None,
    workers: Annotated[Optional[int], typer.Option(min=1, help="local cluster processes (default: one per core)")] = None,
    milestones: Annotated[int, typer.Option(min=50, help="roadmap size for mpc-roadmap (built once, cached)")] = 1000,
    scheduler: Annotated[Optional[str], typer.Option(help="address of an existing Dask scheduler (tcp://host:port); default: a local cluster of this machine's cores")] = None,
    serial: Annotated[bool, typer.Option("--serial", help="run the episodes in this process, no cluster")] = False,
    plant: Annotated[str, typer.Option(help="realistic (the cell's [execution]: latency, encoder error, 30 fps, quintic-PID at 1 kHz) or ideal (q += dt·q̇)")] = "realistic",
    max_time: Annotated[float, typer.Option(min=0.1, max=3600.0, help="simulated seconds per episode before it counts as max_steps (ceil(max_time / mpc.dt) commands)")] = 200.0,
    max_steps: Annotated[Optional[int], typer.Option(min=1, max=100_000, help="commands per episode before it ends unconverged; overrides --max-time")] = None,
    grow_regions: Annotated[bool, typer.Option("--grow-regions", help="compare each MPC controller without and with grown regions (boxes certified online, shared by its later episodes); runs serially")] = False,
    grow_capacity: Annotated[int, typer.Option(min=1, max=1_000_000, help="with --grow-regions: boxes the store keeps (least recently used out first)")] = 4096,
    tuning: Annotated[str, typer.Option(help="the MPC's weights and horizon: default (the cell's [mpc]) or a name from the cell's [mpc.tunings]")] = "default",
    paths_figure: Annotated[Optional[Path], typer.Option(help="after the campaign, run one episode again per controller and draw their camera paths among the obstacles (top and side views) into this PNG")] = None,
    episode: Annotated[Optional[int], typer.Option(min=0, help="with --paths-figure: the episode to draw (default: the first whose controllers end differently, converged / stalled / collided; else 0)")] = None,
) -> None:
    """Randomized episodes, MPC and IBVS side by side: success, clearance, violations; the episodes run on Dask."""
    from sim.campaign import CONTROLLERS, first_differing, paths_figure as draw_paths, run_campaign, trace_episode
    from sim.episode import json_safe

    c = _load_cell(cell)
    if plant not in ("realistic", "ideal"):
        _fail(f"--plant must be realistic or ideal, got {plant!r}")
    try:
        c.with_tuning(tuning)
    except ValueError as exc:
        _fail(f"--tuning: {exc}")
    if episode is not None and paths_figure is None:
        _fail("--episode only makes sense with --paths-figure")
    if episode is not None and episode >= episodes:
        _fail(f"--episode {episode}: the campaign runs episodes 0 to {episodes - 1}")
    names = [x.strip() for x in controllers.split(",") if x.strip()]
    bad = [x for x in names if x not in CONTROLLERS]
    if bad or not names:
        _fail(f"--controllers: unknown {bad}; choose from {', '.join(CONTROLLERS)}")
    if grow_regions:
        raise typer.Exit(_grow_campaign(c, episodes, seed, names, milestones, plant, max_time, max_steps, grow_capacity, json_out))
    with _executor(scheduler, workers, serial) as executor:
        roadmap_path = None
        if "mpc-roadmap" in names:
            from clients.roadmap_cache import cached_roadmap

            with _progress("roadmap") as bar:
                _, roadmap_path, cached = cached_roadmap(c, milestones=milestones, console=err, executor=executor, progress=_phases(bar, c.name))
            err.print(f"roadmap {'reused' if cached else 'built'}: {roadmap_path}")
        with _progress("campaign") as bar:
            task = bar.add_task(c.name, total=episodes * len(names))
            result = run_campaign(c, episodes, seed, names, out, roadmap_path, executor=executor, progress=lambda done, total: bar.update(task, completed=done), plant=plant, max_steps=max_steps, max_time_s=max_time, tuning=tuning)
        summary = result["summary"]
        figure = None
        if paths_figure is not None:
            k = episode if episode is not None else first_differing(result["rows"], names)
            k = 0 if k is None else k
            runs = trace_episode(c, k, seed, names, roadmap_path, summary["max_steps"], plant=plant, executor=executor, tuning=tuning)
            figure = draw_paths(c, runs, paths_figure, k, seed)
    table = Table(title=f"campaign {c.name}: {episodes} episodes, seed {seed}, {plant} plant, MPC tuning {tuning}, at most {summary['max_steps']} steps ({summary['max_time_s']:g} s)")
    for col in ("controller", "success", "violations (joint/vel/fov/coll/cert)", "min clearance", "max |q̇|/limit", "median steps", "median time", "converged", "median steps (converged)", "median final error"):
        table.add_column(col, overflow="fold")  # a narrow terminal folds a value onto the next line, never cuts it to "…"
    for name, s in summary["controllers"].items():
        v = s["violations"]
        clear = "n/a" if s["min_clearance_m"] is None else f"{s['min_clearance_m'] * 1000:.1f} mm"
        table.add_row(
            name, f"{s['successes']}/{s['episodes']} ({100 * s['success_rate']:.0f} %)", f"{v['joint']}/{v['velocity']}/{v['fov']}/{v['collision']}/{v.get('certificate', 0)}", clear,
            "–" if s.get("max_velocity_ratio") is None else f"{s['max_velocity_ratio']:.3f}",
            "–" if s["median_steps_to_converge"] is None else f"{s['median_steps_to_converge']:.0f}",
            "–" if s["median_time_to_converge_s"] is None else f"{s['median_time_to_converge_s']:.1f} s",
            f"{s['converged']}/{s['episodes']}",
            "–" if s["median_steps_converged"] is None else f"{s['median_steps_converged']:.0f} ({s['median_time_converged_s']:.1f} s)",
            "–" if s["median_final_error_px"] is None else f"{s['median_final_error_px']:.2f} px",
        )
    console.print(table)
    if out is not None:
        console.print(f"wrote {out}/episodes.csv, summary.json, campaign.png")
    if figure is not None:
        console.print(f"wrote {figure} (episode {k})")
    if json_out is not None:
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(json.dumps(json_safe(summary), indent=2) + "\n")


def main() -> None:  # pragma: no cover
    app()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(app())
