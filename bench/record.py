"""The committed bench record and the README's performance table made from it.

``servoplan bench --json docs/bench/latest.json`` writes the record: the figures, the
machine, the date and the git commit the run measured (with ``dirty`` when the work tree
had uncommitted changes). The README's performance table is not written by hand: it is
the block between ``<!-- bench:begin -->`` and ``<!-- bench:end -->``, generated from the
record by ``servoplan bench-table`` (or ``servoplan bench --readme README.md`` after a
run), and a test regenerates it from the committed record and compares.

Each row of the table is a ``Row``: a label and the figures it shows (by section and
name). A figure the record does not have makes generation fail with its name, so the
table cannot quietly lose a row.
"""

from __future__ import annotations

import json
import math
import subprocess
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bench.load import SPREAD

BEGIN = "<!-- bench:begin -->"
END = "<!-- bench:end -->"
RECORD = Path("docs/bench/latest.json")


class RecordError(ValueError):
    """A record or README that cannot be used, with the file and the problem."""


def git_state(root: Path | None = None) -> dict[str, Any]:
    """``{"commit": sha or None, "dirty": bool or None}`` of the work tree at ``root``
    (default: the checkout this package is in). ``dirty``: tracked files differ from the
    commit (untracked files are not counted)."""
    root = Path(__file__).resolve().parents[1] if root is None else Path(root)
    try:
        sha = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=10, check=True).stdout.strip()
        status = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root, capture_output=True, text=True, timeout=30, check=True).stdout
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None}
    return {"commit": sha or None, "dirty": bool(status.strip())}


def load_record(path: Path) -> dict[str, Any]:
    path = Path(path)
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise RecordError(f"{path}: no bench record (write one with `servoplan bench --json {path}`)") from None
    except (OSError, json.JSONDecodeError) as exc:
        raise RecordError(f"{path}: not a bench record: {exc}") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("figures"), list):
        raise RecordError(f"{path}: not a bench record: no 'figures' list")
    return doc


# ------------------------------------------------------------------------ the table


def _num(v: float | None, digits: int = 3) -> str:
    if v is None or not math.isfinite(v):
        return "–"
    a = abs(v)
    if float(v).is_integer() and a < 1e6:
        return f"{int(v):,}"
    if a >= 100:
        return f"{v:,.0f}"
    if a >= 10:
        return f"{v:.1f}"
    return f"{v:.{digits}g}"


def _unit(unit: str) -> str:
    return unit if unit in ("×", "%") else f" {unit}"


@dataclass(frozen=True)
class Row:
    """One README row: ``label``, the figures (section, name) it shows, and how.

    ``measured`` formats the figures' values (default: "a / b / c unit");
    the budget column lists the budgets of the figures that have one; the last
    column is "met" when all of them are met, "**missed**" otherwise."""

    label: str
    figures: tuple[tuple[str, str], ...]
    measured: Callable[[list[dict[str, Any]]], str] | None = None
    judged: bool = True  # False: a context row (its budgets are shown on other rows)

    def render(self, by_key: dict[tuple[str, str], dict[str, Any]]) -> str | None:
        figs = [by_key.get(k) for k in self.figures]
        present = [f for f in figs if f is not None]
        if not present:
            return None
        missing = [k for k, f in zip(self.figures, figs) if f is None]
        if missing:
            raise RecordError(f"row {self.label!r}: the record has no figure " + ", ".join(f"{s}: {n}" for s, n in missing))
        if self.measured is not None:
            measured = self.measured(present)
        else:
            units = {f["unit"] for f in present}
            vals = " / ".join(_num(f["value"]) for f in present)
            measured = f"{vals} {present[0]['unit']}" if len(units) == 1 else " / ".join(f"{_num(f['value'])} {f['unit']}" for f in present)
        budgets = [f for f in present if f.get("budget") is not None] if self.judged else []
        budget = ", ".join(f"{'≤' if f.get('compare', '<=') == '<=' else '≥'} {_num(f['budget'])}{_unit(f['unit'])}" for f in budgets)
        mets = [f.get("met") for f in budgets]
        verdict = "" if not budgets else ("met" if all(m is True for m in mets) else "**missed**")
        return f"| {self.label} | {measured} | {budget} | {verdict} |"


def _speedups(figs: list[dict[str, Any]]) -> str:
    sqp, slsqp, fd, ratio = figs
    return f"{_num(slsqp['value'])} / {_num(fd['value'])} ms (SQP {_num(sqp['value'])} ms: {_num(ratio['value'])}× faster than FD)"


def _load(figs: list[dict[str, Any]]) -> str:
    p99, p50, late, errors, thr = figs
    return f"p99 {_num(p99['value'])} ms, p50 {_num(p50['value'])} ms, {_num(thr['value'])} steps/s, {_num(late['value'])} late ({late['detail']}), {_num(errors['value'])} errors"


def _dcc(figs: list[dict[str, Any]]) -> str:
    rq, rt, wrong, fixed_wrong = figs
    return f"{_num(rq['value'])}× fewer queries, {_num(rt['value'])}× faster; wrong: DCC {_num(wrong['value'])}, fixed {_num(fixed_wrong['value'])}"


def _build(sizes: tuple[int, ...]) -> Callable[[list[dict[str, Any]]], str]:
    def fmt(figs: list[dict[str, Any]]) -> str:
        builds, (edges, boxes, share, load) = figs[: len(sizes)], figs[len(sizes):]
        return (" / ".join(_num(f["value"]) for f in builds) + f" s; {sizes[-1]:,}: {_num(edges['value'])} edges, {_num(boxes['value'])} boxes, "
                f"{_num(share['value'])} % certified, loads in {_num(load['value'])} ms")

    return fmt


def _lookup(figs: list[dict[str, Any]]) -> str:
    p50, p99, speedup, mism = figs
    return f"{_num(p50['value'])} / {_num(p99['value'])} µs ({_num(speedup['value'])}× a numpy scan, {_num(mism['value'])} mismatches)"


def _rest(figs: list[dict[str, Any]]) -> str:
    p50, p99, lp50, lp99, rp50, rp99 = figs
    return (f"{_num(p50['value'])} / {_num(p99['value'])} ms (in-process {_num(lp50['value'])} / {_num(lp99['value'])}; "
            f"recording on {_num(rp50['value'])} / {_num(rp99['value'])})")


def _floor(figs: list[dict[str, Any]]) -> str:
    rf, sf, ro, so = figs
    return f"floor {_num(rf['value'])} / {_num(sf['value'])} ms; ours {_num(ro['value'])} / {_num(so['value'])} ms"


def _load_rows(section: str, label: str, n: int, sfx: str = "") -> Row:
    return Row(label, tuple((section, x + sfx) for x in (
        f"p99 step latency, {n} sessions at 30 Hz", f"p50 step latency, {n} sessions at 30 Hz", "deadlines missed (> 33 ms)", "errors", "throughput")), _load)


def _rows(sizes: tuple[int, ...], n_load: int = 24) -> list[Row]:
    big = sizes[-1]
    return [
        Row("MPC solve, Np = 10, Nc = 1, 10 points, all constraints: p50 / p99",
            (("mpc", "solve p50 (SQP, analytic gradients)"), ("mpc", "solve p99 (SQP, analytic gradients)"))),
        Row("  same problems, SLSQP analytic / SLSQP finite differences (p50)",
            (("mpc", "solve p50 (SQP, analytic gradients)"), ("mpc", "solve p50 (SLSQP, analytic gradients)"), ("mpc", "solve p50 (SLSQP, finite differences)"), ("mpc", "speed-up: finite differences / SQP")),
            _speedups, judged=False),
        Row("REST step, one session, end to end: p50 / p99",
            (("rest", "REST step p50"), ("rest", "REST step p99"), ("rest", "in-process step p50"), ("rest", "in-process step p99"),
             ("rest", "REST step p50, recording on"), ("rest", "REST step p99, recording on")), _rest),
        Row("REST / WebSocket stream overhead over the in-process step (p50); what recording adds (p50)",
            (("rest", "REST overhead p50"), ("rest", "stream overhead p50"), ("rest", "recording adds p50"))),
        Row("  of which the machine's transport floor (the same frames and gaps, the real step, against a bare server), and servoplan's code above it: REST / stream (p50)",
            (("rest", "REST transport floor p50"), ("rest", "stream transport floor p50"), ("rest", "REST overhead over the floor p50"), ("rest", "stream overhead over the floor p50")),
            _floor, judged=False),
        Row("A full garbage collection in a started service (the event loop's pause): heap not frozen / after the start-up freeze",
            (("rest", "full garbage collection in a started service, heap not frozen"), ("rest", "same, after the service's start-up freeze")), judged=False),
        _load_rows("load", f"{n_load} sessions at 30 Hz ({30 * n_load} steps/s) on the stream, one service process, recording off", n_load),
        _load_rows("load", "  same, the sessions' phases spread over the period (independent cells' clocks)", n_load, SPREAD),
        Row("Largest number of 30 Hz sessions that holds (0 late, 0 errors): recording off / on",
            (("load", "largest 30 Hz session count that holds"), ("load", "same, recording on")), judged=False),
        _load_rows("load-workers", f"{n_load} sessions at 30 Hz on the stream, `--workers 2` (two session processes), recording off", n_load),
        _load_rows("load-workers", "  same, the sessions' phases spread over the period", n_load, SPREAD),
        Row("Largest number of 30 Hz sessions that holds with `--workers 2`: recording off / on",
            (("load-workers", "largest 30 Hz session count that holds"), ("load-workers", "same, recording on")), judged=False),
        Row("Region lookup among the roadmap's boxes: p50 / p99",
            (("regions", "lookup p50"), ("regions", "lookup p99"), ("regions", "speed-up brute/index"), ("regions", "mismatches vs brute force")), _lookup),
        Row("DCC vs fixed resolution of equal safety: queries / time",
            (("dcc", "queries ratio fixed/DCC"), ("dcc", "time ratio fixed/DCC"), ("dcc", "DCC wrong (free, but collides)"), ("dcc", "fixed-res wrong (free, but collides)")), _dcc),
        Row(f"Roadmap build, paper-experiment, {' / '.join(f'{n // 1000}k' if n >= 1000 else str(n) for n in sizes)} milestones",
            tuple(("roadmap", f"build, {n} milestones") for n in sizes) + tuple(("roadmap", f"{what}, {big} milestones") for what in ("edges", "boxes", "certified share", "load time")),
            _build(sizes)),
    ]


def table_rows(record: dict[str, Any]) -> list[str]:
    """The table's rows for ``record`` (rows whose figures the record lacks altogether are
    left out: a run of some sections gives a shorter table)."""
    by_key = {(f["section"], f["name"]): f for f in record["figures"]}
    sizes = tuple(sorted(int(f["name"].split(", ")[1].split()[0]) for f in record["figures"] if f["section"] == "roadmap" and f["name"].startswith("build, ")))
    import re

    loads = [int(m.group(1)) for sec, name in by_key if sec == "load" and (m := re.fullmatch(r"p99 step latency, (\d+) sessions at 30 Hz", name))]
    rows = [r.render(by_key) for r in _rows(sizes or (1000, 2000, 5000), loads[0] if loads else 24)]
    return [r for r in rows if r is not None]


def isolation_line(record: dict[str, Any]) -> str:
    iso = record.get("isolation") or {}
    leaks = [name for name, s in iso.items() if s.get("left") or s.get("at_start")]
    if not iso:
        return "Section isolation: not recorded."
    return "Section isolation: " + ("no section started with, or left behind, a thread or process of its own or another's." if not leaks else f"**leaks** in {', '.join(leaks)} (see the record's `isolation`).")


def readme_block(record: dict[str, Any], source: str = str(RECORD)) -> str:
    """The README's performance block for ``record`` (markers included)."""
    m = record.get("machine", {})
    git = record.get("git") or {}
    commit = git.get("commit")
    at = f"commit {commit[:12]}{' (with uncommitted changes)' if git.get('dirty') else ''}" if commit else "an unknown commit"
    head = (f"From `{source}`: {'a `--quick` run' if record.get('quick') else 'a full run'} on {record.get('date', '?')}, {at}; "
            f"{m.get('cpu', '?')}, {m.get('cores', '?')} cores, Python {m.get('python', '?')}, OMPL {m.get('ompl', '?')}. "
            "Every ratio is against a baseline measured in the same run. Regenerate with `servoplan bench-table --readme README.md`.")
    lines = [BEGIN, head, "", "| what | measured | budget | |", "| --- | --- | --- | --- |", *table_rows(record), "", isolation_line(record), END]
    return "\n".join(lines)


def readme_with_block(readme: str, block: str, name: str = "README.md") -> str:
    """``readme`` with its marked block replaced by ``block``."""
    if readme.count(BEGIN) != 1 or readme.count(END) != 1 or readme.index(BEGIN) > readme.index(END):
        raise RecordError(f"{name}: needs exactly one {BEGIN} ... {END} block, in that order")
    a, b = readme.index(BEGIN), readme.index(END) + len(END)
    return readme[:a] + block + readme[b:]


def readme_block_of(readme: str, name: str = "README.md") -> str:
    """The marked block of ``readme`` (markers included)."""
    readme_with_block(readme, "", name)  # validates the markers
    return readme[readme.index(BEGIN): readme.index(END) + len(END)]
