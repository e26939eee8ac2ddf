"""``servoplan bench``: run the sections, print one table, write the JSON record.

The sections are the modules listed in ``SECTION_MODULES``, imported (and so registered)
in that order. Adding a figure means adding a section module (or a figure to one), never
touching the runner.

Every section runs isolated (``bench.isolation``): before it, the garbage collector is
reset and cache entries no later section needs are dropped; after it, the runner waits for
its threads and child processes to end and kills the processes that do not. A section that
leaves any behind, or starts with any of an earlier one's, gets an isolation figure with
``met=False`` and the run exits 1. The record (``--json``) holds the figures, the machine,
the date, the git commit and whether the work tree was dirty, and per section what it
found at its start and left behind.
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
from rich.text import Text

from bench.isolation import GcState, Leftovers, Snapshot, settle
from bench.record import git_state, load_record, readme_block, readme_with_block
from bench.section import BASE_CACHE_KEYS, SECTIONS, SHARES, BenchContext, Figure

SECTION_MODULES = ("bench.kinematics", "bench.distance", "bench.dcc", "bench.roadmap", "bench.regions", "bench.mpc", "bench.servo", "bench.converge", "bench.rest", "bench.load")
SETTLE_S = 10.0  # how long a section's threads and processes may take to end after it returns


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

        from planner.version import version

        info["servoplan"] = version()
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


def _isolation_figures(at_start: tuple[list[str], list[str]], left: Leftovers) -> list[Figure]:
    threads, children = at_start
    out = [Figure("isolation: leftovers at start", float(len(threads) + len(children)), "threads+procs", 0.0,
                  detail="threads and processes of earlier sections alive at its start: " + ("none" if not (threads or children) else "; ".join(threads + children)))]
    n_left = len(left.threads) + len(left.children)
    out.append(Figure("isolation: leftovers at end", float(n_left), "threads+procs", 0.0,
                      detail=f"threads and processes it started still alive {SETTLE_S:g} s after it returned: " + ("none" if not left else "; ".join(left.threads + left.children) + (f"; killed {left.killed}" if left.killed else ""))))
    return out


def run_bench(console: Console, quick: bool = False, json_out: Path | None = None, only: list[str] | None = None, readme: Path | None = None) -> int:
    """Run the bench sections (all, or those named in ``only``), print the table, write JSON
    (and, with ``readme``, regenerate that file's performance block from the record).

    Returns the exit code: 0 when every section ran isolated (missed budgets are part of
    the report), 1 when a section failed or leaked threads or processes, 2 for unknown
    section names."""
    load_sections()
    names = list(SECTIONS)
    if only is not None:
        wanted = [s.strip() for s in only if s.strip()]
        unknown = [s for s in wanted if s not in SECTIONS]
        if unknown or not wanted:
            err = Console(stderr=True)
            what = f"unknown bench section{'s' if len(unknown) > 1 else ''}: {', '.join(unknown)}" if unknown else "no bench section named"
            err.print(Text.assemble(("error:", "bold red"), f" {what}; valid sections: {', '.join(SECTIONS)}"), soft_wrap=True, highlight=False)
            return 2
        names = [n for n in SECTIONS if n in wanted]

    date = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    machine = machine_info()
    git = git_state()
    console.print(
        f"[bold]servoplan bench[/] {date} · {machine['platform']} · {machine['cpu']} · {machine['cores']} cores"
        f" · Python {machine['python']} · quick={quick} · sections: {', '.join(names)}"
    )
    figures: list[Figure] = []
    timings: dict[str, float] = {}
    failed: list[str] = []
    cache: dict[str, Any] = {}  # one per run: the cell, its world, the roadmaps built
    isolation: dict[str, dict[str, Any]] = {}
    leaked: list[str] = []
    gc_state = GcState.take()
    with console.status("starting") as status:
        base = Snapshot.take()  # after the status line's own refresh thread started
        for k, name in enumerate(names, 1):
            fn, title = SECTIONS[name]
            prefix = f"[bold]{name}[/] ({k}/{len(names)})"

            def say(msg: str, prefix: str = prefix) -> None:
                status.update(f"{prefix} {msg}")

            needed = set(BASE_CACHE_KEYS).union(*(SHARES.get(n, ()) for n in names[k - 1:]))
            dropped = sorted(key for key in cache if key not in needed)
            for key in dropped:
                del cache[key]
            gc_changed = gc_state.restore()
            at_section_start = Snapshot.take()
            threads, children = at_section_start.extra_over(base)
            at_start = ([f"{t.name} (daemon={t.daemon})" for t in threads], [f"pid {p}" for p in children])
            ctx = BenchContext(quick=quick, status=say, cache=cache)
            say(title)
            t0 = time.perf_counter()
            try:
                got = fn(ctx, quick)
            except Exception:  # noqa: BLE001 - report and go on with the other sections
                got = None
                failed.append(name)
                console.print(f"[bold red]section {name} failed[/] after {time.perf_counter() - t0:.1f} s:")
                console.print(traceback.format_exc(), markup=False, highlight=False)
            timings[name] = time.perf_counter() - t0
            say("waiting for its threads and processes to end")
            left = settle(at_section_start, SETTLE_S)  # what this section itself left
            isolation[name] = {"at_start": at_start[0] + at_start[1], "left": left.threads + left.children, "killed": left.killed,
                               "cache_dropped": dropped, "gc_reset": gc_changed}
            if left or at_start[0] or at_start[1]:
                leaked.append(name)
                console.print(f"[bold red]section {name} is not isolated:[/] at its start {at_start[0] + at_start[1] or 'nothing'}; left behind {left.threads + left.children or 'nothing'}")
            if got is None:
                continue
            got = list(got) + _isolation_figures(at_start, left)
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
    doc = {
        "date": date,
        "machine": machine,
        "git": git,
        "quick": bool(quick),
        "sections": {n: round(t, 3) for n, t in timings.items()},
        "failed": failed,
        "leaked": leaked,
        "isolation": isolation,
        "figures": [f.as_json() for f in figures],
    }
    if json_out is not None:
        json_out = Path(json_out)
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(json.dumps(doc, indent=2, ensure_ascii=False, allow_nan=False) + "\n", encoding="utf-8")
        console.print(f"wrote {json_out}")
    if readme is not None:
        write_readme(Path(readme), doc, _display(json_out) if json_out is not None else "an unsaved run")
        console.print(f"updated the performance block of {readme}")
    return 1 if failed or leaked else 0


def _display(path: Path | str) -> str:
    """A record's path as the README names it: relative to the checkout when inside it."""
    p = Path(path)
    try:
        return str(p.resolve().relative_to(Path(__file__).resolve().parents[1]))
    except ValueError:
        return p.name


def write_readme(readme: Path, record: dict[str, Any], source: str) -> None:
    """Replace the marked performance block of ``readme`` by the one made from ``record``."""
    text = readme.read_text(encoding="utf-8")
    readme.write_text(readme_with_block(text, readme_block(record, source), str(readme)), encoding="utf-8")


def bench_table(record_path: Path, readme: Path | None = None, check: bool = False) -> tuple[int, str]:
    """``servoplan bench-table``: the README block made from a committed record. Returns
    (exit code, text): with ``readme`` and ``check``, 1 when the file's block differs."""
    record = load_record(record_path)
    block = readme_block(record, _display(record_path))
    if readme is None:
        return 0, block
    text = readme.read_text(encoding="utf-8")
    new = readme_with_block(text, block, str(readme))
    if check:
        return (0, f"{readme}: the performance block matches {record_path}") if new == text else (1, f"{readme}: the performance block differs from {record_path}; run `servoplan bench-table {record_path} --readme {readme}`")
    readme.write_text(new, encoding="utf-8")
    return 0, f"{readme}: performance block regenerated from {record_path}"
