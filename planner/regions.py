"""Regions: which certified boxes contain q, and the box from q's clearance alone (the
corridor along the roadmap is ``planner.corridor``)."""

from __future__ import annotations
from dataclasses import dataclass


from planner.box_index import BoxIndex
from planner.dcc import Dcc
from planner.roadmap import Roadmap
from planner.transforms import Array


def _shared_index(roadmap: Roadmap) -> BoxIndex | None:
    """The box index of a roadmap, built once per roadmap object and shared by every
    ``Regions`` (every session) that uses it."""
    cached = getattr(roadmap, "_box_index", False)
    if cached is not False:
        return cached
    roadmap._box_index = BoxIndex(roadmap.boxes_lo, roadmap.boxes_hi) if len(roadmap.boxes_lo) else None  # type: ignore[attr-defined]
    return roadmap._box_index  # type: ignore[attr-defined]


@dataclass
class Region:
    """A box of joint space certified free, and where it came from."""

    lo: Array
    hi: Array
    source: str  # "roadmap", "clearance"
    box: int | None = None  # roadmap box index
    edge: int | None = None  # roadmap edge index


class Regions:
    """Region queries against a roadmap (optional) and DCC."""

    def __init__(self, dcc: Dcc, roadmap: Roadmap | None = None) -> None:
        self.dcc = dcc
        self.roadmap = roadmap
        self.index: BoxIndex | None = None
        if roadmap is not None:
            self.index = _shared_index(roadmap)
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
