"""``servoplan bench``: the JSON record docs/budgets.md describes, DCC never wrong, clear errors."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

from bench.runner import load_sections
from bench.section import SECTIONS, Figure

load_sections()

ROOT = Path(__file__).resolve().parents[1]


def _servoplan(*args: str, timeout: float = 300, columns: int = 200) -> subprocess.CompletedProcess:
    exe = Path(sys.executable).parent / "servoplan"
    cmd = [str(exe)] if exe.is_file() else [sys.executable, "-m", "clients.cli"]
    env = {**os.environ, "COLUMNS": str(columns)}  # the tables' width does not depend on the caller's terminal
    return subprocess.run([*cmd, *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout, check=False, env=env)


def test_figure_met_follows_budget_and_comparison() -> None:
    assert Figure("a", 3.0, "ms", 5.0).met is True
    assert Figure("a", 6.0, "ms", 5.0).met is False
    assert Figure("a", 6.0, "×", 5.0, compare=">=").met is True
    assert Figure("a", 4.0, "×", 5.0, compare=">=").met is False
    assert Figure("a", 4.0, "×").met is None
    assert Figure("a", 1.0, "ms", 5.0, met=False).met is False  # an explicit verdict wins
    with pytest.raises(ValueError):
        Figure("a", 1.0, "ms", 5.0, compare="<")


def test_sections_are_registered() -> None:
    assert {"dcc", "roadmap", "regions"} <= set(SECTIONS)


def test_unknown_section_is_a_clear_error() -> None:
    out = _servoplan("bench", "--quick", "--only", "dcc,nope")
    assert out.returncode == 2, out.stdout + out.stderr
    msg = " ".join(out.stderr.split())
    assert "unknown bench section" in msg and "nope" in msg
    assert "valid sections: " + ", ".join(SECTIONS) in msg


def test_quick_bench_json(tmp_path: Path) -> None:
    path = tmp_path / "bench.json"
    out = _servoplan("bench", "--quick", "--only", "dcc,regions", "--json", str(path))
    assert out.returncode == 0, out.stdout + out.stderr
    doc = json.loads(path.read_text())
    assert doc["quick"] is True
    assert isinstance(doc["date"], str) and doc["date"]
    assert {"platform", "cpu", "cores", "python"} <= set(doc["machine"])
    assert isinstance(doc["git"]["commit"], str) and isinstance(doc["git"]["dirty"], bool)
    assert doc["leaked"] == [] and set(doc["isolation"]) == {"dcc", "regions"}
    figures = doc["figures"]
    assert isinstance(figures, list) and figures
    for f in figures:
        assert {"name", "value", "unit", "budget", "met", "section", "detail"} <= set(f), f
        assert isinstance(f["name"], str) and f["name"]
        assert isinstance(f["unit"], str)
        assert isinstance(f["value"], (int, float)) and math.isfinite(f["value"]), f
        assert f["budget"] is None or isinstance(f["budget"], (int, float))
        assert f["met"] is None or isinstance(f["met"], bool)
        assert (f["met"] is None) == (f["budget"] is None), f
    assert {f["section"] for f in figures} == {"dcc", "regions"}
    assert all(f["met"] for f in figures if f["name"].startswith("isolation: "))
    by_name = {(f["section"], f["name"]): f for f in figures}
    wrong = by_name[("dcc", "DCC wrong (free, but collides)")]
    assert wrong["value"] == 0 and wrong["met"] is True, wrong
    assert by_name[("dcc", "fixed-res wrong (free, but collides)")]["value"] == 0
    for key in [("dcc", "queries ratio fixed/DCC"), ("dcc", "time ratio fixed/DCC"), ("regions", "lookup p50")]:
        assert by_name[key]["budget"] is not None and by_name[key]["value"] > 0
    assert by_name[("regions", "mismatches vs brute force")]["value"] == 0
    # the table went to stdout
    assert "DCC wrong" in out.stdout and "lookup p50" in out.stdout


# ------------------------------------------------------------------ section isolation


@pytest.fixture
def toy_sections(monkeypatch: pytest.MonkeyPatch):
    """Three toy sections registered for one test: one leaks a thread, one leaks a child
    process, one is clean (it starts and joins its own thread and waits for its own process)."""
    import threading

    import bench.runner as runner
    from bench.section import SHARES, section

    monkeypatch.setattr(runner, "SETTLE_S", 0.5)
    release = threading.Event()
    leaked: dict[str, subprocess.Popen] = {}

    def leak_thread(ctx, quick):  # noqa: ANN001, ANN202
        threading.Thread(target=release.wait, name="toy-leaked-thread", daemon=True).start()
        return [Figure("toy", 1.0, "x")]

    def leak_process(ctx, quick):  # noqa: ANN001, ANN202
        leaked["proc"] = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"])
        return [Figure("toy", 1.0, "x")]

    def clean(ctx, quick):  # noqa: ANN001, ANN202
        t = threading.Thread(target=lambda: None, name="toy-joined-thread")
        t.start()
        t.join()
        subprocess.run([sys.executable, "-c", "pass"], check=True)
        return [Figure("toy", 1.0, "x")]

    names = ["toy-clean", "toy-leak-process", "toy-leak-thread", "toy-after"]
    for name, fn in zip(names, (clean, leak_process, leak_thread, clean)):
        section(name)(fn)
    yield leaked
    release.set()
    for name in names:
        SECTIONS.pop(name, None)
        SHARES.pop(name, None)
    if "proc" in leaked and leaked["proc"].poll() is None:
        leaked["proc"].kill()
        leaked["proc"].wait()


def _isolation(doc: dict, section: str) -> tuple[dict, dict]:
    by = {f["name"]: f for f in doc["figures"] if f["section"] == section}
    return by["isolation: leftovers at start"], by["isolation: leftovers at end"]


def test_runner_detects_a_section_that_leaks(toy_sections, tmp_path: Path) -> None:
    """A section that leaves a thread or a child process behind fails its isolation figure,
    its leftover process is killed, every later section sees the thread at its start, and
    the run exits 1; a clean section passes."""
    import io

    from rich.console import Console

    from bench.runner import run_bench

    path = tmp_path / "bench.json"
    code = run_bench(Console(file=io.StringIO(), width=200), quick=True, json_out=path, only=["toy-clean", "toy-leak-process", "toy-leak-thread", "toy-after"])
    doc = json.loads(path.read_text())
    assert code == 1
    assert doc["leaked"] == ["toy-leak-process", "toy-leak-thread", "toy-after"], doc["leaked"]

    start, end = _isolation(doc, "toy-clean")
    assert start["value"] == 0 and start["met"] is True and end["value"] == 0 and end["met"] is True

    start, end = _isolation(doc, "toy-leak-process")
    assert start["met"] is True and end["value"] == 1 and end["met"] is False, end
    proc = toy_sections["proc"]
    assert proc.poll() is not None, "the leaked process was not killed"
    assert doc["isolation"]["toy-leak-process"]["killed"] == [proc.pid]

    start, end = _isolation(doc, "toy-leak-thread")
    assert start["met"] is True and end["value"] == 1 and end["met"] is False
    assert "toy-leaked-thread" in end["detail"]

    start, end = _isolation(doc, "toy-after")  # clean itself, but the thread is still there
    assert start["value"] == 1 and start["met"] is False and "toy-leaked-thread" in start["detail"]
    assert end["met"] is True


_OFFLOAD_PROBE = """
import io, json, sys
from pathlib import Path
from rich.console import Console
import bench.runner as runner
from bench.section import Figure, section
import distributed.utils as utils
runner.SETTLE_S = 0.5

def offload(ctx, quick):
    utils._offload_executor.submit(lambda: None).result()  # what distributed does on first (de)serialisation
    return [Figure("toy", 1.0, "x")]

def after(ctx, quick):
    return [Figure("toy", 1.0, "x")]

section("toy-dask")(offload)
section("toy-dask-after")(after)
out = Path(sys.argv[1])
code = runner.run_bench(Console(file=io.StringIO(), width=200), quick=True, json_out=out, only=["toy-dask", "toy-dask-after"])
print(json.dumps({"code": code}))
"""


def test_runner_catches_dasks_offload_thread(tmp_path: Path) -> None:
    """The leak the roadmap section had: using ``dask.distributed`` in the bench process
    starts the ``Dask-Offload`` thread of distributed's module-level executor, which no
    public API stops. A section that does so is caught (and every later one sees it); the
    roadmap section therefore drives its Dask build from a process of its own. The probe
    runs in a fresh interpreter, so no earlier test's thread can hide the leak."""
    pytest.importorskip("distributed.utils")
    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "PYTHONPATH": str(root) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    done = subprocess.run([sys.executable, "-c", _OFFLOAD_PROBE, str(tmp_path / "b.json")], capture_output=True, text=True, timeout=120, env=env, cwd=root)
    assert done.returncode == 0, done.stderr[-2000:]
    code = json.loads(done.stdout.strip().splitlines()[-1])["code"]
    doc = json.loads((tmp_path / "b.json").read_text())
    assert code == 1 and doc["leaked"] == ["toy-dask", "toy-dask-after"], doc["leaked"]
    assert any(t.startswith("Dask-Offload") for t in doc["isolation"]["toy-dask"]["left"])
    assert any(t.startswith("Dask-Offload") for t in doc["isolation"]["toy-dask-after"]["at_start"])


def test_runner_resets_gc_and_drops_unshared_cache(toy_sections, monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """A section that disables and freezes the collector, or leaves a big object in the
    cache, does not hand that to the next section."""
    import gc
    import io

    from rich.console import Console

    from bench.runner import run_bench
    from bench.section import section

    seen: dict[str, object] = {}

    def messy(ctx, quick):  # noqa: ANN001, ANN202
        ctx.cache["big"] = bytearray(10_000_000)
        gc.disable()
        gc.freeze()
        return [Figure("toy", 1.0, "x")]

    def after(ctx, quick):  # noqa: ANN001, ANN202
        seen.update(enabled=gc.isenabled(), frozen=gc.get_freeze_count(), keys=sorted(ctx.cache))
        return [Figure("toy", 1.0, "x")]

    section("toy-messy")(messy)
    section("toy-look")(after)
    try:
        code = run_bench(Console(file=io.StringIO(), width=200), quick=True, json_out=tmp_path / "b.json", only=["toy-messy", "toy-look"])
    finally:
        gc.enable()
        gc.unfreeze()
        from bench.section import SHARES

        for n in ("toy-messy", "toy-look"):
            SECTIONS.pop(n, None)
            SHARES.pop(n, None)
    doc = json.loads((tmp_path / "b.json").read_text())
    assert code == 0
    assert seen == {"enabled": True, "frozen": 0, "keys": []}, seen
    assert doc["isolation"]["toy-look"]["cache_dropped"] == ["big"]
    assert doc["isolation"]["toy-look"]["gc_reset"]["enabled"] is False and doc["isolation"]["toy-look"]["gc_reset"]["frozen"] > 0


# ------------------------------------------------------------------ record and README


def test_record_names_its_commit(tmp_path: Path) -> None:
    from bench.record import git_state

    state = git_state(ROOT)
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True, check=True).stdout.strip()
    assert state["commit"] == head and isinstance(state["dirty"], bool)
    assert git_state(tmp_path) == {"commit": None, "dirty": None}  # not a checkout


def test_readme_performance_table_matches_the_committed_record() -> None:
    """Every row of the README's performance block is what the committed record gives."""
    from bench.record import RECORD, load_record, readme_block, readme_block_of

    record = load_record(ROOT / RECORD)
    assert {"date", "machine", "git", "figures"} <= set(record)
    assert record["git"]["commit"], "the record names no commit"
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    assert readme_block_of(readme) == readme_block(record, str(RECORD)), "README.md's performance block is stale: run `servoplan bench-table --readme README.md`"


def test_bench_table_check_fails_on_a_stale_readme(tmp_path: Path) -> None:
    from bench.record import RECORD

    readme = tmp_path / "README.md"
    readme.write_text("# x\n\n<!-- bench:begin -->\n| what | measured | budget | |\n| a | 1 ms | | |\n<!-- bench:end -->\n", encoding="utf-8")
    out = _servoplan("bench-table", str(ROOT / RECORD), "--readme", str(readme), "--check", timeout=60)
    assert out.returncode == 1 and "differs" in out.stdout, out.stdout + out.stderr
    out = _servoplan("bench-table", str(ROOT / RECORD), "--readme", str(readme), timeout=60)
    assert out.returncode == 0, out.stdout + out.stderr
    out = _servoplan("bench-table", str(ROOT / RECORD), "--readme", str(readme), "--check", timeout=60)
    assert out.returncode == 0 and "matches" in out.stdout, out.stdout + out.stderr
    readme.write_text("# no block\n", encoding="utf-8")
    # a narrow terminal: the error names the file on one line, never wrapped inside the path
    out = _servoplan("bench-table", str(ROOT / RECORD), "--readme", str(readme), timeout=60, columns=40)
    assert out.returncode == 2 and f"{readme}: " in out.stderr and "bench:begin" in out.stderr, out.stderr


# ------------------------------------------------------------------ transport floor


def test_transport_floor_answers_each_recorded_step_and_replays_its_pattern(tmp_path: Path) -> None:
    """The floor server (a real uvicorn of the service's build) answers the k-th request,
    over the WebSocket and over POST /floor/k, with the k-th recorded answer after spinning
    the k-th step time; ``replay`` gives one finite latency per step and transport, and the
    spun step time is not part of it (a 20 ms step does not show as 20 ms of floor)."""
    import orjson

    from bench.transport_floor import Exchange, paired_excess, replay

    answers = [orjson.dumps({"step": k, "qdot": [0.1 * k] * 6}) for k in range(5)]
    exchanges = [Exchange(orjson.dumps({"q": [0.0] * 6, "t": k}), answers[k], 0.02 if k == 2 else 0.001, 0.001) for k in range(5)]
    floor = replay(exchanges, tmp_path)
    assert set(floor) == {"stream", "rest"}
    for values in floor.values():
        assert len(values) == 5 and all(math.isfinite(v) for v in values)
        assert values[2] < 15.0  # the 20 ms spin is subtracted
    assert list(paired_excess([1.0, 2.0, 3.0], floor["stream"][:2])) == [1.0 - floor["stream"][0], 2.0 - floor["stream"][1]]


def test_transport_floor_server_answers_with_the_recorded_frames() -> None:
    """The bare app itself: the k-th POST gets the k-th recorded answer, bytes as recorded."""
    import asyncio

    from bench.transport_floor import Exchange, floor_app

    exchanges = [Exchange(b"{}", b'{"k":%d}' % k, 0.0, 0.0) for k in range(3)]
    app = floor_app(exchanges)
    sent: list[dict] = []

    async def receive() -> dict:
        return {"type": "http.request", "body": b"{}", "more_body": False}

    async def send(msg: dict) -> None:
        sent.append(msg)

    asyncio.run(app({"type": "http", "path": "/floor/4", "method": "POST"}, receive, send))
    assert sent[0]["status"] == 200 and sent[1]["body"] == b'{"k":1}'
