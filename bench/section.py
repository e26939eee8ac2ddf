"""The bench's building blocks: a measured ``Figure``, the ``BenchContext`` a section
runs in, the section registry, and the statistics every section uses.

A section is a function ``(ctx, quick) -> list[Figure]`` registered by name with
``@section("name")``. Each section lives in its own module of this package;
``bench.runner`` imports them in a fixed order and runs them.

Every comparison is made in the same run: a method and its baseline are measured on the
same inputs, one after the other, in the same process.
"""

from __future__ import annotations

import gc
import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

# --------------------------------------------------------------------------- figures


@dataclass
class Figure:
    """One measured number. ``met`` is derived from ``budget`` and ``compare`` unless given."""

    name: str
    value: float
    unit: str
    budget: float | None = None
    met: bool | None = None
    detail: str = ""
    compare: str = "<="  # how value is held against budget: "<=" or ">="
    section: str = ""  # set by the runner

    def __post_init__(self) -> None:
        if self.compare not in ("<=", ">="):
            raise ValueError(f"compare must be '<=' or '>=', not {self.compare!r}")
        self.value = float(self.value)
        if self.budget is not None:
            self.budget = float(self.budget)
        if self.met is None and self.budget is not None and math.isfinite(self.value):
            self.met = self.value <= self.budget if self.compare == "<=" else self.value >= self.budget

    def as_json(self) -> dict[str, Any]:
        return {
            "section": self.section,
            "name": self.name,
            "value": self.value if math.isfinite(self.value) else None,
            "unit": self.unit,
            "budget": self.budget,
            "compare": self.compare if self.budget is not None else None,
            "met": self.met,
            "detail": self.detail,
        }


@dataclass
class BenchContext:
    """Shared state for the sections of one run: the cell, its collision world, results that
    later sections reuse (``cache``), and ``status(msg)`` for the progress line."""

    quick: bool
    status: Callable[[str], None] = lambda msg: None
    cache: dict[str, Any] = field(default_factory=dict)
    cell_name: str = "paper-experiment"

    def cell(self):  # noqa: ANN201
        if "cell" not in self.cache:
            from planner.cell import load_cell

            self.cache["cell"] = load_cell(self.cell_name)
        return self.cache["cell"]

    def world(self):  # noqa: ANN201
        if "world" not in self.cache:
            from planner.collision import CollisionWorld

            self.cache["world"] = CollisionWorld.from_cell(self.cell())
        return self.cache["world"]


Section = Callable[[BenchContext, bool], list[Figure]]
SECTIONS: dict[str, tuple[Section, str]] = {}
# cache keys a section reads or fills besides "cell" and "world"; the runner drops a key
# once no later section of the run names it, so no section inherits another's heap
SHARES: dict[str, tuple[str, ...]] = {}
BASE_CACHE_KEYS = ("cell", "world")


def section(name: str, title: str = "", shares: tuple[str, ...] = ()) -> Callable[[Section], Section]:
    """Register a bench section under ``name`` (run in registration order). ``shares``
    names the ``ctx.cache`` keys it reads or fills for other sections."""

    def register(fn: Section) -> Section:
        if name in SECTIONS:
            raise ValueError(f"bench section {name!r} registered twice")
        SECTIONS[name] = (fn, title or (fn.__doc__ or name).strip().splitlines()[0])
        SHARES[name] = tuple(shares)
        return fn

    return register


# --------------------------------------------------------------------------- helpers


def pct(x: Iterable[float], p: float) -> float:
    a = np.asarray(list(x) if not isinstance(x, np.ndarray) else x, dtype=float)
    return float(np.percentile(a, p)) if a.size else float("nan")


def process_cpu_s(pid: int) -> float:
    """CPU seconds the live threads of process ``pid`` have run, from each thread's
    ``/proc/<pid>/task/<tid>/schedstat`` (the scheduler's nanosecond count; ``stat``'s
    utime/stime are 10 ms tick samples, biased at a few ms per step). Threads that ended are
    not counted. NaN where /proc is not there."""
    from pathlib import Path

    total = 0
    try:
        tasks = list(Path(f"/proc/{pid}/task").iterdir())
    except OSError:
        return float("nan")
    for task in tasks:
        try:
            total += int((task / "schedstat").read_text().split()[0])
        except (OSError, ValueError, IndexError):
            continue
    return total / 1e9


def ratio(num: float, den: float) -> float:
    return float(num / den) if den > 0 else float("nan")


class NoGc:
    """Collect, then keep the garbage collector out of a timed loop."""

    def __enter__(self) -> None:
        gc.collect()
        self._was = gc.isenabled()
        gc.disable()

    def __exit__(self, *exc: object) -> None:
        if self._was:
            gc.enable()

