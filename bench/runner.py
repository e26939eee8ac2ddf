"""``servoplan bench``: run the sections, print one table, write the JSON record.

The sections are the modules listed in ``SECTION_MODULES``, imported (and so registered)
in that order. Adding a figure means adding a section module (or a figure to one), never
touching the runner.
"""

from __future__ import annotations

import importlib
import json
import math
import os
import platform
import time
import traceback
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.table import Table

from bench.section import SECTIONS, BenchContext, Figure

SECTION_MODULES = ("bench.dcc", "bench.roadmap", "bench.regions", "bench.mpc", "bench.servo", "bench.converge", "bench.rest", "bench.load")


def load_sections() -> None:
    """Import every section module (each registers its sections on import)."""
    for mod in SECTION_MODULES:
        importlib.import_module(mod)


def machine_info() -> dict[str, Any]:
    cpu = platform.processor() or ""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            for line in fh:
                if line.lower().startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    info: dict[str, Any] = {
        "platform": platform.platform(),
        "cpu": cpu or "unknown",
        "cores": os.cpu_count(),
        "python": platform.python_version(),
    }
    try:
        from importlib import metadata

        info["servoplan"] = metadata.version("servoplan")
        info["ompl"] = metadata.version("ompl")
    except Exception:  # noqa: BLE001 - informational only
        pass
    return info


# ----------------------------------------------------------------------- runner


def _fmt(v: float | None) -> str:
    if v is None:
        return "–"
    if not math.isfinite(v):
        return str(v)
    if float(v).is_integer() and abs(v) < 1e15:
        return f"{int(v)}"
    a = abs(v)
    if a >= 100:
        return f"{v:.1f}"
    if a >= 1:
        return f"{v:.3g}" if a < 10 else f"{v:.2f}"
    return f"{v:.3g}"


def _met(m: bool | None) -> str:
    return "–" if m is None else ("[green]✓[/]" if m else "[bold red]✗[/]")


def figures_table(figures: list[Figure], title: str = "servoplan bench") -> tuple[Table, list[str]]:
    """The table, and the figures' details as numbered notes (the table stays narrow)."""
    table = Table(title=title, title_justify="left")
    table.add_column("section", style="bold")
    table.add_column("figure")
    table.add_column("value", justify="right")
    table.add_column("unit")
    table.add_column("budget", justify="right")
    table.add_column("met", justify="center")
    table.add_column("note", justify="right", style="dim")
    notes: list[str] = []
    prev = None
    for i, f in enumerate(figures):
        last_of_section = i + 1 < len(figures) and figures[i + 1].section != f.section
        budget = "–" if f.budget is None else f"{'≤' if f.compare == '<=' else '≥'} {_fmt(f.budget)}"
        mark = ""
        if f.detail:
            notes.append(f.detail)
            mark = str(len(notes))
        table.add_row(f.section if f.section != prev else "", f.name, _fmt(f.value), f.unit, budget, _met(f.met), mark, end_section=last_of_section)
        prev = f.section
    return table, notes


def run_bench(console: Console, quick: bool = False, json_out: Path | None = None, only: list[str] | None = None) -> int:
    """Run the bench sections (all, or those named in ``only``), print the table, write JSON.

    Returns the exit code: 0 when every section ran (missed budgets are part of the report),
    1 when a section failed, 2 for unknown section names."""
    load_sections()
    names = list(SECTIONS)
    if only is not None:
        wanted = [s.strip() for s in only if s.strip()]
        unknown = [s for s in wanted if s not in SECTIONS]
        if unknown or not wanted:
            err = Console(stderr=True)
            what = f"unknown bench section{'s' if len(unknown) > 1 else ''}: {', '.join(unknown)}" if unknown else "no bench section named"
            err.print(f"[bold red]error:[/] {what}; valid sections: {', '.join(SECTIONS)}")
            return 2
        names = [n for n in SECTIONS if n in wanted]

    date = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    machine = machine_info()
    console.print(
        f"[bold]servoplan bench[/] {date} · {machine['platform']} · {machine['cpu']} · {machine['cores']} cores"
        f" · Python {machine['python']} · quick={quick} · sections: {', '.join(names)}"
    )
    figures: list[Figure] = []
    timings: dict[str, float] = {}
    failed: list[str] = []
    cache: dict[str, Any] = {}  # one per run: the cell, its world, the roadmaps built
    with console.status("starting") as status:
        for k, name in enumerate(names, 1):
            fn, title = SECTIONS[name]
            prefix = f"[bold]{name}[/] ({k}/{len(names)})"

            def say(msg: str, prefix: str = prefix) -> None:
                status.update(f"{prefix} {msg}")

            ctx = BenchContext(quick=quick, status=say, cache=cache)
            say(title)
            t0 = time.perf_counter()
            try:
                got = fn(ctx, quick)
            except Exception:  # noqa: BLE001 - report and go on with the other sections
                timings[name] = time.perf_counter() - t0
                failed.append(name)
                console.print(f"[bold red]section {name} failed[/] after {timings[name]:.1f} s:")
                console.print(traceback.format_exc(), markup=False, highlight=False)
                continue
            timings[name] = time.perf_counter() - t0
            for f in got:
                f.section = name
            figures += got
            missed = sum(1 for f in got if f.met is False)
            console.print(f"  {name}: {len(got)} figures in {timings[name]:.1f} s" + (f", [red]{missed} budget(s) missed[/]" if missed else ""))
    table, notes = figures_table(figures, title=f"servoplan bench{' --quick' if quick else ''}")
    console.print(table)
    for k, note in enumerate(notes, 1):
        console.print(f"[dim]{k:>3}[/] {note}", highlight=False)
    total = sum(timings.values())
    met = sum(1 for f in figures if f.met is True)
    missed = [f for f in figures if f.met is False]
    console.print(f"{len(figures)} figures in {total:.1f} s; budgets met {met}/{met + len(missed)}" + (f"; missed: {', '.join(f'{f.section}: {f.name}' for f in missed)}" if missed else ""))
    if json_out is not None:
        doc = {
            "date": date,
            "machine": machine,
            "quick": bool(quick),
            "sections": {n: round(t, 3) for n, t in timings.items()},
            "failed": failed,
            "figures": [f.as_json() for f in figures],
        }
        json_out = Path(json_out)
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(json.dumps(doc, indent=2, ensure_ascii=False, allow_nan=False) + "\n", encoding="utf-8")
        console.print(f"wrote {json_out}")
    return 1 if failed else 0
