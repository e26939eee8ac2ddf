"""Regions: which certified boxes contain q, the box from q's clearance alone, and the
corridor of boxes along the roadmap from the region of q to a goal configuration.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree

from planner.box_index import BoxIndex
from planner.dcc import Dcc
from planner.roadmap import Roadmap
from planner.transforms import Array


def _shared_structures(roadmap: Roadmap) -> tuple[BoxIndex | None, cKDTree | None, csr_matrix | None]:
    """The box index, milestone tree and edge graph of a roadmap, built once per roadmap
    object and shared by every ``Regions`` (every session) that uses it."""
    cached = getattr(roadmap, "_query_structures", None)
    if cached is not None:
        return cached
    index = BoxIndex(roadmap.boxes_lo, roadmap.boxes_hi) if len(roadmap.boxes_lo) else None
    tree = graph = None
    if len(roadmap.milestones):
        tree = cKDTree(roadmap.milestones)
        V, E = len(roadmap.milestones), roadmap.edges
        w = np.linalg.norm(roadmap.milestones[E[:, 0]] - roadmap.milestones[E[:, 1]], axis=1)
        graph = csr_matrix((np.r_[w, w], (np.r_[E[:, 0], E[:, 1]], np.r_[E[:, 1], E[:, 0]])), shape=(V, V))
    roadmap._query_structures = (index, tree, graph)  # type: ignore[attr-defined]
    return roadmap._query_structures  # type: ignore[attr-defined]


@dataclass
class Region:
    """A box of joint space certified free, and where it came from."""

    lo: Array
    hi: Array
    source: str  # "roadmap", "clearance"
    box: int | None = None  # roadmap box index
    edge: int | None = None  # roadmap edge index


@dataclass
class Corridor:
    """Boxes in order from the region of q to the goal, with the milestone path behind them."""

    boxes_lo: Array
    boxes_hi: Array
    waypoints: Array  # (W, dof): q, milestones..., goal
    milestones: list[int] = field(default_factory=list)
    length: float = 0.0


class Regions:
    """Region queries against a roadmap (optional) and DCC."""

    def __init__(self, dcc: Dcc, roadmap: Roadmap | None = None, k_connect: int = 15) -> None:
        self.dcc = dcc
        self.roadmap = roadmap
        self.k_connect = k_connect
        self.index: BoxIndex | None = None
        self._tree: cKDTree | None = None
        if roadmap is not None:
            self.index, self._tree, self._graph = _shared_structures(roadmap)
            for q, d in zip(roadmap.milestones, roadmap.clearance):
                dcc.remember(q, d)

    def containing(self, q: Array) -> list[Region]:
        """The roadmap boxes that contain q (``lo <= q <= hi`` in every joint), in ascending
        box order; none for a non-finite q. Raises ValueError if q has the wrong length."""
        if self.index is None:
            return []
        found = self.index.containing(q)
        if not len(found):
            return []
        rm = self.roadmap
        assert rm is not None
        lo, hi, edge = rm.boxes_lo, rm.boxes_hi, rm.box_edge
        return [Region(lo[b], hi[b], "roadmap", b, int(edge[b])) for b in found.tolist()]

    def at(self, q: Array) -> list[Region]:
        """Roadmap boxes containing q; else the box from q's clearance alone; else nothing."""
        found = self.containing(q)
        if found:
            return found
        box = self.dcc.box_at(q)
        return [] if box is None else [Region(box[0], box[1], "clearance")]

    # ---------------------------------------------------------------- corridor
    def _connect(self, q: Array, reverse: bool) -> list[tuple[int, Array, Array]]:
        """Certified connections between q and its nearest milestones: (milestone, boxes_lo, boxes_hi),
        boxes ordered from q (or towards q when ``reverse``)."""
        assert self._tree is not None and self.roadmap is not None
        k = min(self.k_connect, len(self.roadmap.milestones))
        _, idx = self._tree.query(q, k=k)
        out = []
        for m in np.atleast_1d(idx):
            res = self.dcc.check(q, self.roadmap.milestones[m])
            if res.free:
                lo, hi = res.boxes_lo, res.boxes_hi
                out.append((int(m), lo[::-1] if reverse else lo, hi[::-1] if reverse else hi))
        return out

    def corridor(self, q: Array, goal: Array) -> Corridor | None:
        """Boxes from q to goal: straight if DCC certifies q → goal, else through the roadmap."""
        q = np.asarray(q, dtype=float)
        goal = np.asarray(goal, dtype=float)
        direct = self.dcc.check(q, goal)
        if direct.free:
            return Corridor(direct.boxes_lo, direct.boxes_hi, np.array([q, goal]), [], float(np.linalg.norm(goal - q)))
        if self._tree is None or self.roadmap is None:
            return None
        rm = self.roadmap
        starts = self._connect(q, reverse=False)
        ends = self._connect(goal, reverse=True)
        if not starts or not ends:
            return None
        src = [m for m, _, _ in starts]
        dist, pred, origin = dijkstra(self._graph, indices=src, return_predecessors=True, min_only=True)
        best = None
        for m, lo, hi in ends:
            if np.isfinite(dist[m]):
                total = dist[m] + np.linalg.norm(rm.milestones[m] - goal)
                if best is None or total < best[0]:
                    best = (total, m, lo, hi)
        if best is None:
            return None
        _, last, end_lo, end_hi = best
        path = [last]
        while pred[path[-1]] >= 0:
            path.append(int(pred[path[-1]]))
        path.reverse()
        first = path[0]
        start_lo, start_hi = next((lo, hi) for m, lo, hi in starts if m == first)
        los, his = [start_lo], [start_hi]
        for a, b in zip(path[:-1], path[1:]):
            e, forward = rm.edge_between(a, b)
            lo, hi = rm.edge_boxes(e)
            if not forward:
                lo, hi = lo[::-1], hi[::-1]
            los.append(lo)
            his.append(hi)
        los.append(end_lo)
        his.append(end_hi)
        W = np.vstack([q, rm.milestones[path], goal])
        return Corridor(np.vstack(los), np.vstack(his), W, path, float(np.linalg.norm(np.diff(W, axis=0), axis=1).sum()))
