"""Writes the small roadmaps tests/test_corridor.py uses: for each roadmap cell, the part of
its full view-focused roadmap (``build_roadmap(cell, milestones=2500, seed=0)``) that the
seeded test episode plans through: every milestone of every corridor planned during the
episode and their neighbours, with the edges (and their DCC boxes) among them.

    PYTHONPATH=. python tests/data/roadmaps/make_corridor_roadmaps.py [FULL_DIR]

FULL_DIR caches the full roadmaps (default /tmp). A sub-roadmap's edges and boxes are the
full roadmap's, so every certificate in it is one ``build_roadmap`` made; rerun this when
``Roadmap.load`` reports a certificate-version mismatch.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from planner.cell import load_cell
from planner.roadmap import Roadmap, build_roadmap

HERE = Path(__file__).parent
CELLS = ("a465-post", "a465-bin")
FULL_MILESTONES = 2500


def subroadmap(rm: Roadmap, keep: np.ndarray) -> Roadmap:
    """The milestones ``keep`` (indices) and the edges among them, with their boxes."""
    keep = np.unique(keep)
    new = np.full(len(rm.milestones), -1, dtype=np.int64)
    new[keep] = np.arange(len(keep))
    E = rm.edges
    ok = np.flatnonzero((new[E[:, 0]] >= 0) & (new[E[:, 1]] >= 0))
    lo, hi, be = [], [], []
    for i, e in enumerate(ok):
        blo, bhi = rm.edge_boxes(int(e))
        lo.append(blo)
        hi.append(bhi)
        be.append(np.full(len(blo), i, dtype=np.int64))
    meta = {k: v for k, v in rm.meta.items() if k not in ("format", "format_version", "checksum")}
    meta["subroadmap_of"] = f"{rm.meta.get('milestones_requested')} milestones, seed {rm.meta.get('seed')}: the test episode's corridors and their neighbours"
    return Roadmap(rm.milestones[keep], rm.clearance[keep], new[E[ok]], np.vstack(lo), np.vstack(hi), np.concatenate(be), meta)


def main(full_dir: Path) -> None:
    sys.path.insert(0, str(HERE.parents[1]))
    from tests.test_corridor import run_roadmap_episode

    for name in CELLS:
        cell = load_cell(name)
        full_path = full_dir / f"{name}-full-{FULL_MILESTONES}.npz"
        if full_path.is_file():
            rm = Roadmap.load(full_path, cell)
        else:
            rm = build_roadmap(cell, milestones=FULL_MILESTONES, seed=0)
            rm.save(full_path)
        res, servo = run_roadmap_episode(cell, rm)
        used = [m for c in servo.planned for m in c.milestones]
        keep = set(used)
        for m in used:
            keep.update(rm.edges[rm.edges[:, 0] == m, 1].tolist())
            keep.update(rm.edges[rm.edges[:, 1] == m, 0].tolist())
        if not keep:
            print(name, res["reason"], res["steps"], "steps; the episode planned through no milestone: kept the existing file")
            continue
        sub = subroadmap(rm, np.array(sorted(keep), dtype=np.int64))
        out = sub.save(HERE / f"{name}-corridor.npz")
        print(name, res["reason"], res["steps"], "steps;", len(sub.milestones), "milestones", len(sub.edges), "edges ->", out)


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path("/tmp"))
