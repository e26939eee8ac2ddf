"""Regions: which certified boxes contain q (the roadmap's and, opted in, those grown online:
``planner.grown_regions``), and the box from q's clearance alone (the corridor along the
roadmap is ``planner.corridor``)."""

from __future__ import annotations
from dataclasses import dataclass


import numpy as np

from planner.box_index import BoxIndex
from planner.dcc import Dcc
from planner.grown_regions import GrownRegions, scene_certificate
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
    source: str  # "roadmap", "grown", "bisection", "clearance", "certified-path", "corridor"
    box: int | None = None  # roadmap box index
    edge: int | None = None  # roadmap edge index


class Regions:
    """Region queries against a roadmap (optional), a store of grown boxes (optional) and DCC.

    ``grown``: boxes certified online are added to it (``grow``) and found again
    (``grown_covering``, or the store's own ``containing``); it must hold this DCC's scene certificate
    (``planner.grown_regions.scene_certificate``), else ValueError. None: nothing is kept."""

    def __init__(self, dcc: Dcc, roadmap: Roadmap | None = None, grown: GrownRegions | None = None) -> None:
        self.dcc = dcc
        self.roadmap = roadmap
        self.grown = grown
        self.certificate: str | None = None
        if grown is not None:
            self.certificate = scene_certificate(dcc)
            if grown.certificate != self.certificate:
                raise ValueError(f"the grown-region store holds boxes of scene certificate {grown.certificate[:12]}, this DCC certifies "
                                 f"{self.certificate[:12]} (another cell, margin or certificate version)")
            if grown.dof != dcc.robot.dof or not (np.array_equal(grown.lower, dcc.robot.lower) and np.array_equal(grown.upper, dcc.robot.upper)):
                raise ValueError("the grown-region store was made for other joint limits than this robot's")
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

    def grown_covering(self, a: Array, b: Array) -> Region | None:
        """If the grown boxes cover the segment a → b: the one holding a that reaches farthest along it; else None."""
        if self.grown is None:
            return None
        got = self.grown.covering(a, b)
        return None if got is None else Region(got[0], got[1], "grown")

    def grow(self, lo: Array, hi: Array) -> int:
        """Keep boxes this DCC certified free with the margin (``Dcc.check``'s, ``Dcc.box_at``'s;
        never an execution cover certified against a lowered floor); how many were kept
        (0 without a store)."""
        if self.grown is None or not len(lo):
            return 0
        assert self.certificate is not None
        return self.grown.add(lo, hi, self.certificate)

    def at(self, q: Array) -> list[Region]:
        """Roadmap boxes containing q; else the box from q's clearance alone; else nothing."""
        found = self.containing(q)
        if found:
            return found
        box = self.dcc.box_at(q)
        return [] if box is None else [Region(box[0], box[1], "clearance")]
