"""The corridor: certified boxes in order from a configuration q0 to a goal configuration,
through the roadmap, and the joint path (waypoints) they cover.

Planning (``plan_corridor``):

1. direct: if DCC certifies the segment q0 → goal and ``admissible`` holds along it
   (sampled every ``direct_step`` rad; the end points are where the arm is and where it
   must go), the corridor is that segment's boxes;
2. connect: q0 and the goal to their nearest *admissible* milestones (``admissible(Q)``, e.g.
   "every feature in view"; default: all) by DCC-certified segments, at most
   ``connections`` each, nearest first;
3. search: the cheapest milestone path under the edge cost

       c(e) = L_e · (1 + w · s_ref / s_e),

   L_e the edge's joint length (Euclidean [rad], or, with ``joint_speed`` v, its time at
   those speeds, max_j |Δq_j| / v_j [s]: what the arm takes to travel it when each
   joint may move at v_j), s_e its bottleneck box size (the smallest geometric-mean
   width of the DCC boxes stored with the edge), s_ref the median of s_e over the roadmap,
   w = ``clearance_weight``: short joint paths through large (high-clearance) boxes. The
   search runs over the admissible milestones only (scipy's Dijkstra from every connected
   start milestone at once; it returns the same path as A* with the joint-distance
   heuristic, which is admissible because c(e) >= L_e);
4. check: the path's edges are sampled (``edge_samples`` interior points each) against
   ``admissible``; an edge that fails is removed and the search repeated (at most
   ``max_repairs`` times).

Following (``shortcut``): the follower may replace the path ahead of q by the straight
segment from q to the waypoint after the next one, with that segment's fresh DCC boxes.

Every box of a corridor is a DCC certificate of a segment between consecutive waypoints
(the roadmap's stored edge boxes or a connection's fresh check), so every configuration
inside any of them is collision-free with the margin (docs/certificate.md); the
corridor only says where the servo should go, the servo still certifies what it executes.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from planner.dcc import Dcc
from planner.roadmap import Roadmap
from planner.transforms import Array

Admissible = Callable[[Array], Array]  # (M, dof) -> (M,) bool


@dataclass
class Corridor:
    """Boxes in order from q0 to the goal; box b covers segment ``box_segment[b]``, the
    segment from ``waypoints[i]`` to ``waypoints[i + 1]``."""

    boxes_lo: Array  # (B, dof)
    boxes_hi: Array  # (B, dof)
    box_segment: Array  # (B,) int
    waypoints: Array  # (W, dof): q0, milestones..., goal
    milestones: list[int] = field(default_factory=list)
    cost: float = 0.0
    plan_ms: float = 0.0

    @property
    def cumulative(self) -> Array:
        """Arc length [rad] at each waypoint, (W,)."""
        return np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(self.waypoints, axis=0), axis=1))]

    @property
    def length(self) -> float:
        return float(self.cumulative[-1])

    def point_at(self, s: float) -> Array:
        """The configuration at arc length s along the waypoints (clipped to [0, length])."""
        cum = self.cumulative
        s = float(np.clip(s, 0.0, cum[-1]))
        i = int(min(np.searchsorted(cum, s, side="right") - 1, len(cum) - 2))
        seg = cum[i + 1] - cum[i]
        t = 0.0 if seg <= 0 else (s - cum[i]) / seg
        return self.waypoints[i] + t * (self.waypoints[i + 1] - self.waypoints[i])

    def project(self, q: Array) -> tuple[float, float]:
        """(arc length of the nearest point of the waypoint polyline to q, its distance [rad])."""
        cum = self.cumulative
        A, B = self.waypoints[:-1], self.waypoints[1:]
        d = B - A
        L2 = np.maximum(np.einsum("ij,ij->i", d, d), 1e-300)
        t = np.clip(np.einsum("ij,ij->i", q - A, d) / L2, 0.0, 1.0)
        P = A + t[:, None] * d
        dist = np.linalg.norm(P - q, axis=1)
        i = int(np.argmin(dist))
        return float(cum[i] + t[i] * np.sqrt(L2[i])), float(dist[i])

    def containing(self, q: Array) -> Array:
        """Indices of the boxes that contain q, in corridor order."""
        return np.flatnonzero(np.all((self.boxes_lo <= q) & (q <= self.boxes_hi), axis=1))

    def describe(self) -> dict:
        """Plain data for answers and recordings."""
        return {
            "boxes_lo": self.boxes_lo.tolist(), "boxes_hi": self.boxes_hi.tolist(), "box_segment": self.box_segment.tolist(),
            "waypoints": self.waypoints.tolist(), "milestones": list(self.milestones), "length_rad": self.length,
            "cost": self.cost, "plan_ms": self.plan_ms,
        }


def _width(lo: Array, hi: Array) -> Array:
    """Geometric-mean width of each box [rad], (B,)."""
    return np.exp(np.mean(np.log(np.maximum(hi - lo, 1e-12)), axis=1))


def _segment_admissible(a: Array, b: Array, admissible: Admissible, step: float) -> bool:
    """``admissible`` at the interior samples a + (k/n)(b − a), k = 1..n−1, n = ⌈|b − a| / step⌉
    (True when there are none)."""
    n = int(np.ceil(np.linalg.norm(b - a) / step))
    if n <= 1:
        return True
    t = np.arange(1, n)[:, None] / n
    return bool(np.all(admissible(a + t * (b - a))))


def _structures(roadmap: Roadmap) -> tuple[object, Array, Array, tuple[csr_matrix, Array]]:
    """Milestone tree, edge lengths, edge bottleneck sizes s_e / s_ref and the symmetric CSR graph with
    each stored entry's edge index, built once per roadmap object."""
    cached = getattr(roadmap, "_corridor_structures", None)
    if cached is not None:
        return cached
    from scipy.spatial import cKDTree

    V, E = len(roadmap.milestones), roadmap.edges
    L = np.linalg.norm(roadmap.milestones[E[:, 0]] - roadmap.milestones[E[:, 1]], axis=1)
    g = _width(roadmap.boxes_lo, roadmap.boxes_hi)
    starts, ends = roadmap._edge_slices()
    size = np.full(len(E), 1e-12)
    has = ends > starts
    if has.any():
        size[has] = np.minimum.reduceat(g, starts[has])
    # the symmetric graph once; entry k of its data belongs to edge slot[k]
    ids = np.arange(1, len(E) + 1, dtype=float)
    graph = csr_matrix((np.r_[ids, ids], (np.r_[E[:, 0], E[:, 1]], np.r_[E[:, 1], E[:, 0]])), shape=(V, V))
    slot = graph.data.astype(np.int64) - 1
    roadmap._corridor_structures = (cKDTree(roadmap.milestones), L, size / float(np.median(size)), (graph, slot))  # type: ignore[attr-defined]
    return roadmap._corridor_structures  # type: ignore[attr-defined]


def _connect(q: Array, dcc: Dcc, roadmap: Roadmap, tree: object, ok: Array, k: int, connections: int) -> list[tuple[int, Array, Array]]:
    """Certified segments q → milestone for the nearest admissible milestones: (milestone, lo, hi), boxes from q."""
    n = min(k, len(roadmap.milestones))
    _, idx = tree.query(q, k=n)  # type: ignore[attr-defined]
    out = []
    for m in np.atleast_1d(idx):
        if m >= len(roadmap.milestones) or not ok[m]:
            continue
        res = dcc.check(q, roadmap.milestones[m])
        if res.free:
            out.append((int(m), res.boxes_lo, res.boxes_hi))
            if len(out) >= connections:
                break
    return out


def plan_corridor(
    q0: Array,
    goal: Array,
    dcc: Dcc,
    roadmap: Roadmap | None,
    *,
    admissible: Admissible | None = None,
    clearance_weight: float = 1.0,
    k_connect: int = 30,
    connections: int = 4,
    edge_samples: int = 3,
    max_repairs: int = 20,
    direct_step: float = 0.05,
    joint_speed: Array | None = None,
    direct: bool = True,
) -> Corridor | None:
    """The corridor from q0 to goal (module docstring), or None when DCC certifies no
    connection of q0 or the goal, or no admissible milestone path joins them.
    ``direct=False`` skips step 1: the corridor goes through the roadmap even where the
    straight segment is certified (a replan after following that segment made no progress).

    Assumptions, checked: q0 and goal finite, of the roadmap's dof. The boxes come from DCC
    (``dcc``) and the roadmap; the roadmap must have been built for ``dcc``'s world
    (``Roadmap.check_cell``), which is the caller's to ensure. ``joint_speed``: (dof,) finite
    and > 0, else ValueError."""
    t0 = time.perf_counter()
    q0 = np.asarray(q0, dtype=float)
    goal = np.asarray(goal, dtype=float)
    dof = dcc.robot.dof
    for name, v in (("q0", q0), ("goal", goal)):
        if v.shape != (dof,) or not np.all(np.isfinite(v)):
            raise ValueError(f"{name} must be {dof} finite joint values, got {v.tolist()}")
    if joint_speed is not None:
        joint_speed = np.asarray(joint_speed, dtype=float)
        if joint_speed.shape != (dof,) or not np.all(np.isfinite(joint_speed) & (joint_speed > 0.0)):
            raise ValueError(f"joint_speed must be {dof} finite speeds > 0, got {joint_speed.tolist()}")

    def length(d: Array) -> Array:
        return np.linalg.norm(d, axis=-1) if joint_speed is None else np.max(np.abs(d) / joint_speed, axis=-1)
    if direct:
        line = dcc.check(q0, goal)
        straight = line.free
        if straight and admissible is not None:
            straight = _segment_admissible(q0, goal, admissible, direct_step)
        if straight:
            W = np.array([q0, goal])
            return Corridor(line.boxes_lo, line.boxes_hi, np.zeros(len(line.boxes_lo), dtype=np.int64), W, [],
                            float(length(goal - q0)), (time.perf_counter() - t0) * 1e3)
    if roadmap is None or len(roadmap.milestones) == 0 or len(roadmap.edges) == 0:
        return None
    tree, L, size, adj = _structures(roadmap)
    if joint_speed is not None:
        L = length(roadmap.milestones[roadmap.edges[:, 0]] - roadmap.milestones[roadmap.edges[:, 1]])
    V = len(roadmap.milestones)
    ok = np.ones(V, dtype=bool) if admissible is None else np.asarray(admissible(roadmap.milestones), dtype=bool)
    starts = _connect(q0, dcc, roadmap, tree, ok, k_connect, connections)
    if not starts:
        return None
    ends = _connect(goal, dcc, roadmap, tree, ok, k_connect, connections)
    if not ends:
        return None
    E = roadmap.edges
    cost = L * (1.0 + clearance_weight / size)  # size: s_e / s_ref
    alive = ok[E[:, 0]] & ok[E[:, 1]]
    src = np.array([m for m, _, _ in starts])
    src_cost = {m: float(length(roadmap.milestones[m] - q0)) for m, _, _ in starts}
    base, slot = adj
    for _ in range(max_repairs + 1):
        graph = base.copy()
        graph.data = np.where(alive, cost, np.inf)[slot]
        dist, pred, origin = dijkstra(graph, indices=src, return_predecessors=True, min_only=True)
        best = None
        for m, lo, hi in ends:
            if np.isfinite(dist[m]):
                total = dist[m] + src_cost[int(origin[m])] + length(roadmap.milestones[m] - goal)
                if best is None or total < best[0]:
                    best = (total, m, lo, hi)
        if best is None:
            return None
        total, last, end_lo, end_hi = best
        path = [int(last)]
        while pred[path[-1]] >= 0:
            path.append(int(pred[path[-1]]))
        path.reverse()
        edges = [roadmap.edge_between(a, b) for a, b in zip(path[:-1], path[1:])]
        if admissible is not None and edges and edge_samples > 0:
            t = np.arange(1, edge_samples + 1) / (edge_samples + 1)
            A, B = roadmap.milestones[path[:-1]], roadmap.milestones[path[1:]]
            S = (A[:, None] + t[None, :, None] * (B - A)[:, None]).reshape(-1, dof)
            bad = ~np.asarray(admissible(S), dtype=bool).reshape(len(edges), edge_samples).all(axis=1)
            if bad.any():
                alive[[e for (e, _), b in zip(edges, bad) if b]] = False
                continue
        break
    else:
        return None
    first = path[0]
    start_lo, start_hi = next((lo, hi) for m, lo, hi in starts if m == first)
    los, his, seg = [start_lo], [start_hi], [np.zeros(len(start_lo), dtype=np.int64)]
    for i, (e, forward) in enumerate(edges, start=1):
        lo, hi = roadmap.edge_boxes(e)
        if not forward:
            lo, hi = lo[::-1], hi[::-1]
        los.append(lo)
        his.append(hi)
        seg.append(np.full(len(lo), i, dtype=np.int64))
    los.append(end_lo[::-1])
    his.append(end_hi[::-1])
    seg.append(np.full(len(end_lo), len(path), dtype=np.int64))
    W = np.vstack([q0, roadmap.milestones[path], goal])
    return Corridor(np.vstack(los), np.vstack(his), np.concatenate(seg), W, path, float(total), (time.perf_counter() - t0) * 1e3)


def shortcut(c: Corridor, q: Array, progress: float, dcc: Dcc, admissible: Admissible | None = None, direct_step: float = 0.05) -> Corridor | None:
    """The corridor from q that skips the next waypoint ahead of arc length ``progress``:
    q → the waypoint after it → the rest of ``c`` unchanged, if DCC certifies the segment from
    q to that waypoint and ``admissible`` holds along it (sampled every ``direct_step``
    rad, as ``plan_corridor``'s direct segment) and its narrowest box is no narrower
    (geometric-mean width) than the narrowest of the boxes it replaces (those of the
    segments from q's to the skipped waypoint's); else None (also when the next waypoint is
    the goal: nothing to skip).

    The new first segment's boxes are its fresh DCC certificate (they contain q); the boxes
    of the segments kept are ``c``'s, so every box stays a DCC certificate. q must be
    finite, of the corridor's dof (ValueError)."""
    t0 = time.perf_counter()
    q = np.asarray(q, dtype=float)
    W = c.waypoints
    if q.shape != W[0].shape or not np.all(np.isfinite(q)):
        raise ValueError(f"q must be {W.shape[1]} finite joint values, got {q.tolist()}")
    i = int(np.searchsorted(c.cumulative, progress, side="right"))  # the next waypoint ahead
    j = i + 1
    if j >= len(W):
        return None
    res = dcc.check(q, W[j])
    if not res.free or not len(res.boxes_lo):
        return None
    skipped = (c.box_segment >= i - 1) & (c.box_segment < j)
    if skipped.any() and _width(res.boxes_lo, res.boxes_hi).min() < _width(c.boxes_lo[skipped], c.boxes_hi[skipped]).min():
        return None  # never narrower than the boxes it replaces: a shortcut grazing an obstacle is no faster to follow
    if admissible is not None and not _segment_admissible(q, W[j], admissible, direct_step):
        return None
    keep = c.box_segment >= j
    lo, hi = np.vstack([res.boxes_lo, c.boxes_lo[keep]]), np.vstack([res.boxes_hi, c.boxes_hi[keep]])
    seg = np.concatenate([np.zeros(len(res.boxes_lo), dtype=np.int64), c.box_segment[keep] - j + 1])
    new = np.vstack([q, W[j:]])
    return Corridor(lo, hi, seg, new, list(c.milestones[j - 1:]), c.cost,
                    (time.perf_counter() - t0) * 1e3)
