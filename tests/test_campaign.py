"""The campaign at a small size, so it cannot break unnoticed (the 100-episode figure is in the README)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from sim.campaign import draw_episodes
from planner.cell import load_cell
from planner.collision import CollisionWorld


def test_episodes_repeat_and_are_valid() -> None:
    cell = load_cell("paper-experiment")
    world = CollisionWorld.from_cell(cell)
    a = draw_episodes(cell, 4, 11, world)
    b = draw_episodes(cell, 4, 11, world)
    c = draw_episodes(cell, 4, 12, world)
    assert [e.q0 for e in a] == [e.q0 for e in b] and [e.q0 for e in a] != [e.q0 for e in c]
    actual = cell.target.actual.matrix()
    for e in a:
        assert world.distance(np.array(e.q0)) > cell.collision.margin
        assert np.all(np.abs(np.array(e.estimate.xyz) - actual[:3, 3]) <= 0.03 + 1e-12)
        assert abs(e.camera.f / (cell.actual_camera.f) - 1) <= 0.05 + 1e-12


def test_campaign_cli(tmp_path: Path) -> None:
    exe = Path(sys.executable).parent / "servoplan"
    out = tmp_path / "camp"
    js = tmp_path / "summary.json"
    env_cache = {"SERVOPLAN_CACHE": str(tmp_path / "cache")}
    import os

    r = subprocess.run([str(exe), "campaign", "paper-experiment", "--episodes", "2", "--seed", "3", "--milestones", "80",
                        "--out", str(out), "--json", str(js)], capture_output=True, text=True, env={**os.environ, **env_cache}, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    summary = json.loads(js.read_text())
    assert set(summary["controllers"]) == {"mpc", "mpc-roadmap", "ibvs"}
    for name, s in summary["controllers"].items():
        assert s["episodes"] == 2 and isinstance(s["successes"], int)
        assert set(s["violations"]) == {"joint", "velocity", "fov", "collision"}
        assert s["min_clearance_m"] is None or s["min_clearance_m"] > 0
    for name in ("mpc", "mpc-roadmap"):
        assert sum(summary["controllers"][name]["violations"].values()) == 0
    assert (out / "episodes.csv").read_text().count("\n") == 1 + 2 * 3
    assert (out / "campaign.png").stat().st_size > 10_000
