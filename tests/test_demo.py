"""`servoplan demo`, the main job, end to end: roadmap, real service, REST episode, recording."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from planner.cell import load_cell
from planner.roadmap import build_roadmap


def test_demo_converges_beside_a_roadmap_of_older_code(tmp_path: Path) -> None:
    """The demo runs over REST against a real service and exits 0 with a clean success, and it
    does so when the roadmap cache also holds a roadmap of the same cell certified by an
    older code (a certificate-version change leaves the old file beside the new one; the
    demo used to pick that one by the cell's hash and the service refused it, 409)."""
    cell = load_cell("paper-experiment")
    cache = tmp_path / "cache"
    (cache / "roadmaps").mkdir(parents=True)
    stale = build_roadmap(cell, milestones=60, seed=0)
    stale.meta["certificate_version"] = "0" * 64
    stale.save(cache / "roadmaps" / f"{cell.name}-{cell.content_hash()[:16]}-000000000000-2000-0.npz")
    exe = Path(sys.executable).parent / "servoplan"
    r = subprocess.run([str(exe), "demo"], cwd=tmp_path, capture_output=True, text=True, timeout=600,
                       env={**os.environ, "SERVOPLAN_CACHE": str(cache)})
    assert r.returncode == 0, (r.stdout[-3000:], r.stderr[-3000:])
    assert "converged, no violation" in r.stdout
    assert "collision 0" in r.stdout and "certificate 0" in r.stdout
    recs = list((tmp_path / "out" / "demo" / "recordings").glob("*.rrd"))
    assert recs and all(p.stat().st_size > 0 for p in recs)
