"""The campaign at a small size, so it cannot break unnoticed (the 100-episode figure is in the README)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sim.campaign import START_LIMIT_MARGIN, draw_episodes, run_campaign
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


@pytest.mark.parametrize("name", ["paper-simulation", "paper-experiment"])
def test_episode_draw_is_what_the_docstring_says(name: str) -> None:
    """Starts strictly inside the limits by the margin (paper-simulation's start lies 0.089 rad
    from joint 3's lower limit, so clipping put many starts onto it); the estimate within
    ±3 cm and 15° of the actual pose, measured as the rotation angle between the matrices;
    episode i the same whatever the campaign's size."""
    cell = load_cell(name)
    world = CollisionWorld.from_cell(cell)
    eps = draw_episodes(cell, 12, 7, world)
    r = world.robot
    actual = cell.target.actual.matrix()
    for e in eps:
        q = np.array(e.q0)
        assert np.all(q > r.lower + START_LIMIT_MARGIN) and np.all(q < r.upper - START_LIMIT_MARGIN), (e.index, q)
        R = e.estimate.matrix()[:3, :3]
        angle = np.degrees(Rotation.from_matrix(actual[:3, :3].T @ R).magnitude())
        assert angle <= 15.0 + 1e-3, (e.index, angle)
        assert np.all(np.abs(e.estimate.matrix()[:3, 3] - actual[:3, 3]) <= 0.03 + 1e-9)
    assert draw_episodes(cell, 3, 7, world) == eps[:3]


def test_episode_cap_is_simulated_time() -> None:
    """200 s by default: 2000 commands at paper-experiment's 10 Hz, 20000 at paper-simulation's 100 Hz."""
    for name, steps in (("paper-experiment", 2000), ("paper-simulation", 20000)):
        cell = load_cell(name)
        out = run_campaign(cell, 1, 7, ["ibvs"], None, None, max_time_s=0.05 if name == "paper-simulation" else 0.3)
        assert out["summary"]["max_steps"] == (5 if name == "paper-simulation" else 3)
        assert out["rows"][0]["steps"] <= out["summary"]["max_steps"]
        assert int(np.ceil(200.0 / cell.mpc.dt - 1e-9)) == steps
    with pytest.raises(ValueError, match="max_time_s"):
        run_campaign(load_cell("paper-experiment"), 1, 7, ["ibvs"], None, None, max_time_s=float("nan"))


def test_campaign_cli(tmp_path: Path) -> None:
    exe = Path(sys.executable).parent / "servoplan"
    out = tmp_path / "camp"
    js = tmp_path / "summary.json"
    env_cache = {"SERVOPLAN_CACHE": str(tmp_path / "cache")}
    import os

    r = subprocess.run([str(exe), "campaign", "paper-experiment", "--episodes", "2", "--seed", "3", "--milestones", "80",
                        "--out", str(out), "--json", str(js)], capture_output=True, text=True, env={**os.environ, **env_cache}, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "paper-experiment: edges" in r.stderr, "the roadmap build shows its progress"
    summary = json.loads(js.read_text())
    assert set(summary["controllers"]) == {"mpc", "mpc-roadmap", "ibvs"}
    for name, s in summary["controllers"].items():
        assert s["episodes"] == 2 and isinstance(s["successes"], int)
        assert set(s["violations"]) == {"joint", "velocity", "fov", "collision", "certificate"}
        assert s["min_clearance_m"] is None or s["min_clearance_m"] > 0
        assert 0.0 < s["max_tracking_ratio"] <= 1.0, "the realistic plant's inner loop keeps the cell's tracking tolerance"
    for name in ("mpc", "mpc-roadmap"):
        assert sum(summary["controllers"][name]["violations"].values()) == 0
        assert summary["controllers"][name]["certified_answers"] > 0, "the audit saw the certificates"
    assert summary["controllers"]["ibvs"]["certified_answers"] == 0
    assert (out / "episodes.csv").read_text().count("\n") == 1 + 2 * 3
    assert (out / "campaign.png").stat().st_size > 10_000
