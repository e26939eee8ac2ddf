"""Dynamic collision checking (Schwarzer, Saha, Latombe), per body, with certified boxes.

A joint segment q(t) = qa + t·(qb − qa) is free for body k when

    ℓ_k = Σ_j R[j, k]·|Δq_j|  <  η_k(qa) + η_k(qb),    η_k = d_k − δ           (eq. 13, 19)

with d_k the body's distance to the obstacles and δ the safety margin (per channel: δ for
obstacles, δ_s = ``self_margin`` for the robot's own pairs, see below). Then every point of
the body stays farther than δ from every obstacle along the segment, and moreover every q
in the axis-aligned box with corners qa and qb is free (eq. 20): for such q,
Σ R|q − qa| + Σ R|q − qb| = ℓ_k, so one of the two straight moves to q is certified.

Segments that fail are bisected through one priority queue ordered by the violation
ℓ − η_a − η_b (worst first, so collisions are found early); a midpoint with η <= 0 is a
collision, and a piece whose motion bound falls below ``min_motion`` without being
certified also counts as one, so the check terminates and never calls a motion free
wrongly. The certified pieces are the boxes handed to the MPC. Each box can grow on every
side by e_j while 2·Σ_j R[j, k]·e_j <= η_a + η_b − ℓ_k holds for every body (the slack of
eq. 20); e_j is taken proportional to 1 / r_j and clipped to the joint limits.

The per-body test is weaker than the paper's single inequality with r_j = max_k R[j, k]
and d = min_k d_k: that one implies it (Σ_j R[j, k]·|Δq_j| <= Σ_j r_j·|Δq_j| and
d <= d_k), not the other way round, so it certifies every segment the paper's does and
more. It is sound on its own: each body's bound and distances alone keep that body clear,
and a collision is always some body's (docs/certificate.md).

Self-collision: a pair of moving bodies a < b is its own channel. Body b's pose relative to
body a depends on joints a+1..b only, and a point of b moves relative to a by at most
Σ_{j>a} R[j, b]·|Δq_j|, so the channel's column of ``Rx`` is R[:, b] without rows 0..a
(the joints that move both bodies rigidly cannot bring them closer). Pairs with the fixed
base are obstacles of the moving body. ``eta`` and ``R`` stay per body for callers: there a
pair counts for its later body, which is sound too (Σ_{j<=b} R[j, b]·|Δq_j| is larger).
Each channel's η subtracts its own margin: δ from obstacle distances, δ_s from self pairs
(the base's included), so a body's channel is min(d_obs − δ, d_base − δ_s) − ε and a pair's
d − δ_s − ε (``CollisionWorld.clearance_channels``); the argument above holds channel by
channel, whatever the margin.
"""

from __future__ import annotations

import hashlib
import heapq
import json
import math
from dataclasses import dataclass, field

import numba
import numpy as np

from planner.bounds import motion_bounds, paper_radii
from planner.collision import CollisionWorld
from planner.transforms import Array


DCC_VERSION = 2  # bump when what a certificate means changes (2: exact distances, self pairs for the later body)


@dataclass
class BoxCover:
    """Boxes whose union contains an inflated polyline, each certified by ``Dcc.certify_box``."""

    ok: bool
    boxes_lo: Array  # (B, dof)
    boxes_hi: Array
    queries: int
    slack: float = float("nan")  # smallest certified slack min_k(η_k(c) − Σ_j R[j, k]·h_j − floor_k) over the boxes [m]


@dataclass
class DccResult:
    free: bool
    boxes_lo: Array  # (B, dof)
    boxes_hi: Array  # (B, dof)
    queries: int  # distance queries made (configurations evaluated)
    reason: str = ""  # why not free: "endpoint", "collision", "resolution", "limits" (prismatic arms only), "non-finite" (a motion bound)
    t_fail: float | None = None  # where the failure was found, in [0, 1]
    certified_to: float = 0.0  # [0, certified_to] is certified (prefix mode: exact; else a lower bound)
    pieces: list[tuple[float, float]] = field(default_factory=list)


class Dcc:
    """Certifies joint segments against a collision world; counts its distance queries."""

    def __init__(
        self, world: CollisionWorld, margin: float | None = None, min_motion: float = 1e-4, inflate: bool = True,
        self_margin: float | None = None,
    ) -> None:
        """``margin`` (δ) and ``self_margin`` (δ_s) default to the world's; a ``margin`` given
        without ``self_margin`` sets both."""
        self.world = world
        self.robot = world.robot
        self.margin = world.margin if margin is None else float(margin)
        if self_margin is not None:
            self.self_margin = float(self_margin)
        else:
            self.self_margin = getattr(world, "self_margin", self.margin) if margin is None else self.margin
        if not all(math.isfinite(v) and v >= 0.0 for v in (self.margin, self.self_margin)):
            raise ValueError(f"Dcc: margin and self_margin must be finite and >= 0 m, got {self.margin!r}, {self.self_margin!r}")
        self.min_motion = float(min_motion)
        self.inflate = inflate
        self.R = motion_bounds(self.robot, world.shapes)
        self.r = paper_radii(self.R)
        self._needs_limits = bool(self.robot.prismatic.any())  # R then holds within the joint limits only
        # the constraint channels check() and box_at() certify: one per body (obstacles and
        # the base), then one per pair of moving bodies a < b, whose distance depends on
        # joints a+1..b only: its motion bound is column b of R without rows 0..a
        pairs = list(getattr(world, "body_pairs", []))
        Rp = np.zeros((self.robot.dof, len(pairs)))
        for i, (a, b) in enumerate(pairs):
            Rp[a + 1 :, i] = self.R[a + 1 :, b]
        self.Rx = np.hstack([self.R, Rp])
        self._pair_body = np.array([b for _, b in pairs], dtype=int)
        self.queries = 0
        self._cache: dict[bytes, Array] = {}
        self.cache_limit = 200_000

    def certificate_version(self) -> str:
        """SHA-256 of everything a certificate rests on: the motion bounds R, the distance
        tolerance ε, the margin δ (and δ_s when it differs: a certificate with δ_s = δ means
        what it always meant), the robot's collision shapes (moving and base, as the world
        models them), the self pairs checked, and ``DCC_VERSION``. Roadmaps store it; a
        stored box is only as good as the bounds and distances it was certified with."""
        w = self.world
        shapes = [
            [bs.body, bs.link, bs.shape.kind, [float(x) for x in bs.shape.size], np.round(bs.shape.origin, 12).tolist()]
            for bs in w.shapes + w.base_shapes
        ]
        payload = {
            "dcc_version": DCC_VERSION,
            "R": np.round(self.Rx, 12).tolist(),
            "epsilon": w.distance_tolerance,
            "delta": self.margin,
            "shapes": shapes,
            "self_pairs": sorted(sorted(p) for p in w.self_pairs),
        }
        if self.self_margin != self.margin:
            payload["self_delta"] = self.self_margin
        return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()

    @property
    def min_margin(self) -> float:
        """The smallest margin any channel is certified against: min(δ, δ_s) with self pairs."""
        return min(self.margin, self.self_margin) if getattr(self.world, "self_collision", False) else self.margin

    # --------------------------------------------------------------- distances
    def eta(self, q: Array) -> Array:
        """η_k(q) = d_k(q) − δ − ε for every body (cached by configuration); ε is what a
        distance may exceed the truth by (``CollisionWorld.distance_tolerance``). d_k counts
        self pairs for the later body (``CollisionWorld.body_distances``), which
        Σ_j R[j, k]·|Δq_j| also bounds."""
        key = np.ascontiguousarray(q, dtype=float).tobytes()
        e = self._cache.get(key)
        if e is None:
            e = self.fold(self.eta_channels(q))
            if len(self._cache) >= self.cache_limit:
                self._cache.clear()
            self._cache[key] = e
        return e

    def fold(self, channels: Array) -> Array:
        """Per-body values (..., bodies) from per-channel ones (..., channels): each body pair's
        channel folded into its later body by the minimum."""
        channels = np.asarray(channels, dtype=float)
        n = channels.shape[-1] - len(self._pair_body)
        if channels.ndim == 1:
            return _fold(channels, n, self._pair_body)
        e = channels[..., :n].copy()
        for i, b in enumerate(self._pair_body):
            e[..., b] = np.minimum(e[..., b], channels[..., n + i])
        return e

    def eta_channels(self, q: Array) -> Array:
        """η per channel (bodies, then body pairs; columns of ``Rx``), each less its own
        margin (δ or δ_s) and ε, cached."""
        key = b"x" + np.ascontiguousarray(q, dtype=float).tobytes()
        e = self._cache.get(key)
        if e is None:
            if hasattr(self.world, "clearance_channels"):
                e = self.world.clearance_channels(q, self.margin, self.self_margin) - self.world.distance_tolerance
            else:
                e = self.world.body_distances(q) - self.margin - self.world.distance_tolerance
            self.queries += 1
            if len(self._cache) >= self.cache_limit:
                self._cache.clear()
            self._cache[key] = e
        return e

    def remember(self, q: Array, body_distances: Array) -> None:
        """Seed the cache with per-body distances computed elsewhere (a roadmap's milestones,
        stored as η + δ + ε: for a body whose nearest pair is a self pair that is
        d + δ − δ_s, so the round trip gives back η)."""
        self._cache[np.ascontiguousarray(q, dtype=float).tobytes()] = np.asarray(body_distances) - self.margin - self.world.distance_tolerance

    def seed_eta(self, q: Array, eta: Array) -> None:
        """Seed the cache with η(q) per channel as ``eta_channels`` returned it (in another
        process, say): bit for bit the value a query here would give, so certificates do not
        depend on where it came from."""
        if len(self._cache) >= self.cache_limit:
            self._cache.clear()
        self._cache[b"x" + np.ascontiguousarray(q, dtype=float).tobytes()] = np.asarray(eta, dtype=float)

    def motion(self, dq: Array) -> Array:
        """ℓ_k bound per body for a joint displacement dq."""
        return np.abs(dq) @ self.R

    def motion_channels(self, dq: Array) -> Array:
        """The motion bound per channel (``Rx``): bodies, then each body pair's relative motion."""
        return np.abs(dq) @ self.Rx

    # ------------------------------------------------------------------ checks
    def check(self, qa: Array, qb: Array, prefix: bool = False) -> DccResult:
        """Certify the segment qa → qb.

        ``prefix=False``: worst piece first (fast collision detection, full coverage when
        free). ``prefix=True``: pieces in order from qa; on failure ``certified_to`` is the
        end of the certified prefix, so a motion can be shrunk to its certified part.
        """
        qa = np.asarray(qa, dtype=float)
        qb = np.asarray(qb, dtype=float)
        q0 = self.queries
        dq = qb - qa
        if self._needs_limits and not (self.robot.within_limits(qa, 1e-12) and self.robot.within_limits(qb, 1e-12)):
            return self._result(False, [], q0, "limits", 0.0, 0.0)
        ea, eb = self.eta_channels(qa), self.eta_channels(qb)
        if (ea <= 0).any():
            return self._result(False, [], q0, "endpoint", 0.0, 0.0)
        if not prefix and (eb <= 0).any():
            return self._result(False, [], q0, "endpoint", 1.0, 0.0)
        lam = self.motion_channels(dq)
        if (lam < ea + eb).all():  # certified whole: the queue below would pop this one piece and stop
            return self._finish(qa, dq, [(0.0, 1.0, ea, eb, lam)], q0)
        if not np.isfinite(lam).all():  # halving a non-finite bound never ends: nothing to certify with
            return self._result(False, [], q0, "non-finite", 0.0, 0.0)
        # entries: (priority, tiebreak, t0, t1, eta0, eta1, lam)
        heap: list = []
        counter = 0

        def push(t0: float, t1: float, e0: Array, e1: Array, lk: Array) -> None:
            nonlocal counter
            pri = t0 if prefix else -float((lk - e0 - e1).max())
            heapq.heappush(heap, (pri, counter, t0, t1, e0, e1, lk))
            counter += 1

        push(0.0, 1.0, ea, eb, lam)
        done: list[tuple[float, float, Array, Array, Array]] = []
        certified_to = 0.0
        while heap:
            _, _, t0, t1, e0, e1, lk = heapq.heappop(heap)
            if (lk < e0 + e1).all():
                done.append((t0, t1, e0, e1, lk))
                if prefix:
                    certified_to = t1
                continue
            if lk.max() < self.min_motion:
                return self._fail(qa, dq, done, q0, "resolution", (t0 + t1) / 2, certified_to if prefix else self._prefix(done))
            tm = (t0 + t1) / 2.0
            em = self.eta_channels(qa + tm * dq)
            if (em <= 0).any():
                return self._fail(qa, dq, done, q0, "collision", tm, certified_to if prefix else self._prefix(done))
            half = lk / 2.0
            push(t0, tm, e0, em, half)
            push(tm, t1, em, e1, half)
        return self._finish(qa, dq, done, q0)

    def box_at(self, q: Array) -> tuple[Array, Array] | None:
        """The box around q from its clearance alone: Σ_j Rx[j, c]·e_j <= η_c(q) for every
        channel c, e_j ∝ 1 / r_j."""
        q = np.asarray(q, dtype=float)
        e = self.eta_channels(q)
        if (e <= 0).any():
            return None
        grow = self._grow(2.0 * e)
        return self._clip(q - grow, q + grow)

    def certify_box(self, lo: Array, hi: Array, floor: Array | None = None) -> tuple[bool, Array]:
        """Is every configuration of the box [lo, hi] free with the margin? (True, slack per body) when

            η_k(c) − Σ_j R[j, k]·h_j > floor_k   for every body k,     c = (lo + hi)/2, h = (hi − lo)/2

        (floor 0 by default). Why it is sound: for q in the box, the straight joint
        motion c → q moves every point of body k by at most Σ_j R[j, k]·|q_j − c_j| <=
        Σ_j R[j, k]·h_j (``planner.bounds``: R[j, k] bounds the distance of body k's points
        from joint j's axis, so their speed is at most Σ_j |q̇_j|·R[j, k]). The body's
        distance to every obstacle is 1-Lipschitz in the motion of its points, so
        d_k(q) >= d_k(c) − Σ_j R[j, k]·h_j, and d_k(c) >= FCL's value − ε. Hence
        d_k(q) > δ + floor_k: with floor 0 the box keeps the margin δ. A negative floor
        (``floor_k = η_k(q) − τ`` for a body already inside the margin) certifies that the
        body gets no closer than τ below where it is. The box is not clipped to the joint
        limits: it is the set it claims, wherever it lies.
        """
        lo = np.asarray(lo, dtype=float)
        hi = np.asarray(hi, dtype=float)
        ok = _finite_ordered(lo, hi) if lo.ndim == 1 and lo.shape == hi.shape else (np.isfinite(lo).all() and np.isfinite(hi).all() and (lo <= hi).all())
        if not ok:
            raise ValueError("certify_box: lo and hi must be finite with lo <= hi")
        slack = self.eta((lo + hi) / 2.0) - self.motion((hi - lo) / 2.0)
        if floor is not None:
            slack = slack - floor
        return bool((slack > 0.0).all()), slack

    def certify_polyline(self, points: Array, inflate: Array, max_boxes: int = 8, floor: Array | None = None) -> BoxCover:
        """Certified boxes whose union contains every q within ``inflate`` (per joint) of the
        polyline ``points`` (P, dof): one box around the whole polyline if ``certify_box``
        accepts it, else one per segment, bisected (longest piece first) until every piece
        is certified or ``max_boxes`` would be exceeded (then ``ok`` is False and no box is
        returned). Why the union covers the claim: a q within w of a point γ(s) of a
        segment piece lies in that piece's box [min(a, b) − w, max(a, b) + w]."""
        P = np.asarray(points, dtype=float)
        w = np.asarray(inflate, dtype=float)
        q0 = self.queries
        empty = np.empty((0, P.shape[1]))
        lo, hi = P.min(axis=0) - w, P.max(axis=0) + w
        ok, slack = self.certify_box(lo, hi, floor)
        if ok:
            return BoxCover(True, lo[None], hi[None], self.queries - q0, float(slack.min()))
        pieces: list[tuple[float, Array, Array, float]] = []  # (-length, a, b, slack)
        for a, b in zip(P[:-1], P[1:]):
            if np.array_equal(a, b) and pieces and np.array_equal(pieces[-1][2], a):
                continue
            pieces.append((-float(np.max(np.abs(b - a))), a, b, -np.inf))
        done: list[tuple[Array, Array, float]] = []
        pending = pieces
        while pending:
            if len(done) + len(pending) > max_boxes:
                return BoxCover(False, empty, empty, self.queries - q0)
            pending.sort(key=lambda x: x[0])
            _, a, b, _ = pending.pop(0)
            plo, phi = np.minimum(a, b) - w, np.maximum(a, b) + w
            ok, slack = self.certify_box(plo, phi, floor)
            if ok:
                done.append((plo, phi, float(slack.min())))
                continue
            if np.max(np.abs(b - a)) <= 1e-9:
                return BoxCover(False, empty, empty, self.queries - q0)
            m = (a + b) / 2.0
            half = -float(np.max(np.abs(b - a))) / 2.0
            pending += [(half, a, m, -np.inf), (half, m, b, -np.inf)]
        return BoxCover(True, np.array([d[0] for d in done]), np.array([d[1] for d in done]), self.queries - q0, min(d[2] for d in done))

    # ----------------------------------------------------------------- helpers
    def _grow(self, slack: Array) -> Array:
        """e_j = c / r_j with the largest c such that 2·Σ_j Rx[j, c]·e_j <= slack_c for every channel."""
        return self._grow_many(np.asarray(slack, dtype=float)[None, :])[0]

    def _grow_consts_(self) -> tuple[Array, Array, Array]:
        """(w = 1 / r (0 where r = 0), the channels a growth loads, their load 2·Σ_j Rx[j, c]·w_j)."""
        consts = getattr(self, "_grow_consts", None)
        if consts is None:
            w = np.where(self.r > 0, 1.0 / np.maximum(self.r, 1e-12), 0.0)
            load = 2.0 * (w @ self.Rx)
            pos = np.flatnonzero(load > 0)  # channels a growth loads; the others never bind
            consts = self._grow_consts = (w, pos, load[pos])
        return consts

    def _grow_many(self, slack: Array) -> Array:
        """``_grow`` of every row of ``slack`` (P, channels) at once: (P, dof)."""
        w, pos, load = self._grow_consts_()
        cmin = (slack[:, pos] / load).min(axis=1) if len(pos) else np.full(len(slack), np.inf)
        cmin = np.where(np.isfinite(cmin), cmin, 0.0)
        return np.maximum(cmin, 0.0)[:, None] * w * (1.0 - 1e-9)

    def _clip(self, lo: Array, hi: Array) -> tuple[Array, Array]:
        return np.maximum(lo, self.robot.lower), np.minimum(hi, self.robot.upper)

    def _finish(self, qa: Array, dq: Array, done: list, q0: int) -> DccResult:
        res = self._result(True, done, q0, "", None, 1.0)
        self._boxes(res, qa, dq, done)
        return res

    def _boxes(self, res: DccResult, qa: Array, dq: Array, done: list) -> None:
        """The certified pieces' boxes, ordered along the segment (also after a failure:
        then they cover the certified parts only)."""
        if not done:
            return
        if len(done) > 1:
            done = sorted(done, key=lambda d: d[0])
        res.pieces = [(float(d[0]), float(d[1])) for d in done]
        t = np.array(res.pieces)
        if self.inflate:
            d = done[0]
            slack = (d[2] + d[3] - d[4])[None] if len(done) == 1 else np.array([d[2] + d[3] - d[4] for d in done])
        else:
            slack = np.zeros((len(done), 0))
        w, pos, load = self._grow_consts_()
        res.boxes_lo, res.boxes_hi = _piece_boxes(qa, dq, t, slack, w, pos, load, self.robot.lower, self.robot.upper, bool(self.inflate))

    def _fail(self, qa: Array, dq: Array, done: list, q0: int, reason: str, t_fail: float, certified_to: float) -> DccResult:
        res = self._result(False, done, q0, reason, t_fail, certified_to)
        self._boxes(res, qa, dq, done)
        return res

    def _result(self, free: bool, done: list, q0: int, reason: str, t_fail: float | None, certified_to: float) -> DccResult:
        dof = self.robot.dof
        return DccResult(free, np.empty((0, dof)), np.empty((0, dof)), self.queries - q0, reason, t_fail, certified_to)

    @staticmethod
    def _prefix(done: list) -> float:
        end = 0.0
        for t0, t1, *_ in sorted(done, key=lambda d: d[0]):
            if t0 > end + 1e-15:
                break
            end = max(end, t1)
        return end


@numba.njit(cache=True, nogil=True)
def _finite_ordered(lo: Array, hi: Array) -> bool:
    """Every lo_j and hi_j finite and lo_j <= hi_j."""
    for j in range(lo.shape[0]):
        if not (np.isfinite(lo[j]) and np.isfinite(hi[j]) and lo[j] <= hi[j]):
            return False
    return True


@numba.njit(cache=True, nogil=True)
def _fold(channels: Array, n: int, pair_body: Array) -> Array:
    """``Dcc.fold`` of one configuration's channels: e = channels[:n], then, pair by pair in
    order, e[b] = minimum(e[b], channel) (``np.minimum.at``'s order and NaN propagation)."""
    e = channels[:n].copy()
    for i in range(pair_body.shape[0]):
        b = pair_body[i]
        x = e[b]
        y = channels[n + i]
        e[b] = x if (x <= y or x != x) else y
    return e


@numba.njit(cache=True, nogil=True)
def _piece_boxes(qa: Array, dq: Array, t: Array, slack: Array, w: Array, pos: Array, load: Array, lower: Array, upper: Array,
                 inflate: bool) -> tuple[Array, Array]:
    """``Dcc._boxes``' arithmetic in one compiled call, numpy's operations in numpy's order on
    each element: piece p's ends a, b = qa + t[p, 0|1]·dq, its box [min(a, b), max(a, b)],
    grown (``inflate``) by ``Dcc._grow_many`` of its slack row, clipped to [lower, upper]."""
    P, n = t.shape[0], qa.shape[0]
    lo = np.empty((P, n))
    hi = np.empty((P, n))
    for p in range(P):
        c = 0.0
        if inflate:
            c = np.inf
            for i in range(pos.shape[0]):
                x = slack[p, pos[i]] / load[i]
                if i == 0 or x < c or x != x:
                    c = x
            if not np.isfinite(c):
                c = 0.0
            c = c if (c >= 0.0 or c != c) else 0.0
        for j in range(n):
            a = qa[j] + t[p, 0] * dq[j]
            b = qa[j] + t[p, 1] * dq[j]
            lo_j = a if (a <= b or a != a) else b
            hi_j = a if (a >= b or a != a) else b
            if inflate:
                g = c * w[j] * (1.0 - 1e-9)
                lo_j = lo_j - g
                hi_j = hi_j + g
            lo[p, j] = lo_j if (lo_j >= lower[j] or lo_j != lo_j) else lower[j]
            hi[p, j] = hi_j if (hi_j <= upper[j] or hi_j != hi_j) else upper[j]
    return lo, hi
