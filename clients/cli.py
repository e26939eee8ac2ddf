"""The ``servoplan`` command line."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.console import Console
from rich.table import Table

app = typer.Typer(add_completion=False, no_args_is_help=True, help="Constraint-aware visual servoing: roadmaps, service, simulation, benchmarks.")
roadmap_app = typer.Typer(no_args_is_help=True, help="Build and inspect collision-free roadmaps.")
app.add_typer(roadmap_app, name="roadmap")
console = Console()
err = Console(stderr=True)


def _fail(msg: str, code: int = 2) -> None:
    err.print(f"[bold red]error:[/] {msg}")
    raise typer.Exit(code)


def _load_cell(cell: str):  # noqa: ANN202
    from planner.cell import CellError, load_cell

    try:
        return load_cell(cell)
    except CellError as exc:
        _fail(str(exc))


@roadmap_app.command("build")
def roadmap_build(
    cell: Annotated[str, typer.Argument(help="bundled cell name (paper-experiment, paper-simulation) or a cell TOML file")],
    out: Annotated[Path, typer.Option("--out", "-o", help="roadmap file to write (.npz)")],
    milestones: Annotated[int, typer.Option(min=2, max=200_000, help="milestones to grow the PRM to")] = 1000,
    seed: Annotated[int, typer.Option(help="OMPL random seed: same seed, same roadmap")] = 0,
    neighbors: Annotated[int, typer.Option(min=1, max=100, help="PRM nearest neighbours tried per milestone")] = 10,
) -> None:
    """Build an OMPL PRM over the joint limits with FCL validity and DCC-certified edges."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from planner.roadmap import build_roadmap

    c = _load_cell(cell)
    with Progress(TextColumn("[bold]PRM[/] {task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), console=err) as bar:
        task = bar.add_task(c.name, total=milestones)
        rm = build_roadmap(c, milestones=milestones, seed=seed, k_neighbors=neighbors, progress=lambda n: bar.update(task, completed=n))
    rm.save(out)
    _print_summary(rm.summary(), f"roadmap {out}")


@roadmap_app.command("info")
def roadmap_info(
    file: Annotated[Path, typer.Argument(help="roadmap file (.npz)")],
    cell: Annotated[Optional[str], typer.Option(help="also check that the roadmap matches this cell")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="print JSON instead of a table")] = False,
) -> None:
    """What a roadmap holds."""
    from planner.roadmap import Roadmap, RoadmapError

    try:
        rm = Roadmap.load(file, _load_cell(cell) if cell else None)
    except RoadmapError as exc:
        _fail(str(exc))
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
def demo() -> None:
    """The main job on the bundled paper-experiment cell."""
    from clients.demo import run_demo

    raise typer.Exit(run_demo(console))


@app.command()
def sim(
    cell: Annotated[str, typer.Argument(help="bundled cell name (paper-experiment, paper-simulation) or a cell TOML file")],
    controller: Annotated[str, typer.Option(help="mpc or ibvs")] = "mpc",
    url: Annotated[Optional[str], typer.Option(help="drive a running service over REST instead of in-process")] = None,
    json_out: Annotated[Optional[Path], typer.Option("--json", help="write the summary as JSON")] = None,
    max_steps: Annotated[Optional[int], typer.Option(min=1, help="give up after this many steps (default: 60 s simulated)")] = None,
    noise: Annotated[float, typer.Option(min=0.0, help="Gaussian pixel noise, std per coordinate [px]")] = 0.0,
    seed: Annotated[int, typer.Option(help="random seed of noise and dropout")] = 0,
    tracking: Annotated[str, typer.Option(help="ideal (q += dt·q̇) or pid (quintic reference, 1 kHz PID)")] = "ideal",
    delay: Annotated[int, typer.Option(min=0, help="camera frames of delay")] = 0,
    dropout: Annotated[float, typer.Option(min=0.0, max=1.0, help="probability a point is lost in a frame")] = 0.0,
) -> None:
    """A simulated cell controller: the actual camera and target, ground truth, a summary; exit 0 only when converged with zero violations."""
    if url is not None:
        _fail("--url: not implemented yet: the service is in a later issue")
    if controller not in ("mpc", "ibvs"):
        _fail(f"--controller must be mpc or ibvs, got {controller!r}")
    if tracking not in ("ideal", "pid"):
        _fail(f"--tracking must be ideal or pid, got {tracking!r}")
    from clients.sim import sim_command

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
            delay_steps=delay,
            dropout=dropout,
        )
    )


@app.command()
def bench(
    quick: Annotated[bool, typer.Option(help="small sizes: finishes in about a minute")] = False,
    json_out: Annotated[Optional[Path], typer.Option("--json", help="write the figures as JSON")] = None,
    only: Annotated[Optional[str], typer.Option(help="comma-separated sections to run")] = None,
) -> None:
    """The performance table: every figure with its budget and whether it is met."""
    from clients.bench import run_bench

    raise typer.Exit(run_bench(console, quick=quick, json_out=json_out, only=only.split(",") if only else None))


def main() -> None:  # pragma: no cover
    app()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(app())
