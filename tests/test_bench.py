"""``servoplan bench``: the JSON record docs/budgets.md describes, DCC never wrong, clear errors."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from bench.runner import load_sections
from bench.section import SECTIONS, Figure

load_sections()

ROOT = Path(__file__).resolve().parents[1]


def _servoplan(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    exe = Path(sys.executable).parent / "servoplan"
    cmd = [str(exe)] if exe.is_file() else [sys.executable, "-m", "clients.cli"]
    return subprocess.run([*cmd, *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout, check=False)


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
    by_name = {(f["section"], f["name"]): f for f in figures}
    wrong = by_name[("dcc", "DCC wrong (free, but collides)")]
    assert wrong["value"] == 0 and wrong["met"] is True, wrong
    assert by_name[("dcc", "fixed-res wrong (free, but collides)")]["value"] == 0
    for key in [("dcc", "queries ratio fixed/DCC"), ("dcc", "time ratio fixed/DCC"), ("regions", "lookup p50")]:
        assert by_name[key]["budget"] is not None and by_name[key]["value"] > 0
    assert by_name[("regions", "mismatches vs brute force")]["value"] == 0
    # the table went to stdout
    assert "DCC wrong" in out.stdout and "lookup p50" in out.stdout
