"""Grown regions: joint-space boxes certified online, kept in memory for later lookups.

A servo step that cannot certify its predicted motion at once asks DCC for boxes
(``Dcc.check``'s bisection pieces along the prediction, ``Dcc.box_at``'s box from q's
clearance, the pieces of a certified prediction). Each such box B carries the promise

    d_k(q) > δ   for every body k and every q in B                       (docs/certificate.md)

and that promise depends on nothing but the geometry it was computed from: the robot's
kinematics and collision shapes, the motion bounds R, the obstacles, the margin δ and the
distance tolerance ε. In a static cell it therefore stays true for ever, for this session
and any later one, so a ``GrownRegions`` store keeps those boxes (bounded, least recently
used out first) and later region lookups see them beside the roadmap's.

What keys a store (its ``certificate``, ``scene_certificate``): SHA-256 of
``Dcc.certificate_version()`` (R, ε, δ, the robot's collision shapes and self pairs,
``DCC_VERSION``) and of the obstacles as the collision world holds them (kind, size,
pose); the service also keys its stores by the cell's content hash (robot file and
meshes, limits, obstacles, margin). A cell that changes in any of these gets another key
and so another (empty) store: no box certified in one scene is ever looked up in another.
A box is added only together with the certificate it was computed under, and refused if
that is not the store's. Nothing here writes a roadmap file: a roadmap changes only by a
rebuild. What the store cannot know: obstacles that move while the cell's description
stays the same (a person, a moved fixture) are outside every certificate of this project,
grown or built.

Bounds enforced at ``add``: finite bounds, lo <= hi, one value per joint, inside the
joint limits the store was made for (DCC clips its boxes to them). A box inside one the
store already holds is not added (it would never be chosen over it: same containment,
less room); boxes inside a new one are replaced by it. Thread-safe: one lock per store,
held for one add or one lookup (a scan of at most ``capacity`` boxes).
"""

from __future__ import annotations

import hashlib
import json
import threading

import numpy as np

from planner.dcc import Dcc
from planner.transforms import Array

DEFAULT_CAPACITY = 4096  # boxes per store: a lookup scans them all (≈ 30 µs at 4096 × 6 joints)


def scene_certificate(dcc: Dcc) -> str:
    """SHA-256 of everything a box certified by ``dcc`` rests on: its certificate version
    and the obstacles of its collision world (kind, size, pose)."""
    obstacles = [[o.kind, [float(x) for x in o.size], np.round(np.asarray(o.origin, dtype=float), 12).tolist()] for o in dcc.world.obstacles]
    payload = {"dcc": dcc.certificate_version(), "obstacles": obstacles}
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()


class GrownRegions:
    """A bounded, thread-safe set of certified boxes ``[lo, hi]`` of one scene certificate.

    ``capacity`` (>= 1) boxes at most; when full, the box least recently used (added, or
    found by a lookup) makes room. ``lower``/``upper``: the joint limits every box lies in."""

    def __init__(self, certificate: str, lower: Array, upper: Array, capacity: int = DEFAULT_CAPACITY) -> None:
        if not isinstance(certificate, str) or not certificate:
            raise ValueError("certificate must be the non-empty scene certificate (scene_certificate) the boxes are certified under")
        if isinstance(capacity, bool) or not isinstance(capacity, (int, np.integer)) or capacity < 1:
            raise ValueError(f"capacity must be a whole number of boxes >= 1, got {capacity!r}")
        self.lower = np.array(lower, dtype=float)
        self.upper = np.array(upper, dtype=float)
        if self.lower.ndim != 1 or self.lower.shape != self.upper.shape or not (np.isfinite(self.lower).all() and np.isfinite(self.upper).all()):
            raise ValueError("lower and upper must be finite joint limits of the same length")
        self.certificate = certificate
        self.capacity = int(capacity)
        self.dof = len(self.lower)
        self._lo = np.empty((self.capacity, self.dof))
        self._hi = np.empty((self.capacity, self.dof))
        self._used = np.zeros(self.capacity, dtype=np.int64)
        self._n = 0
        self._tick = 0
        self._lock = threading.Lock()
        self.added = 0
        self.evicted = 0
        self.hits = 0

    def __len__(self) -> int:
        return self._n

    def describe(self) -> dict[str, object]:
        """Size and counters, for answers and logs."""
        with self._lock:
            return {"boxes": self._n, "capacity": self.capacity, "added": self.added, "evicted": self.evicted, "hits": self.hits,
                    "certificate": self.certificate[:12]}

    def boxes(self) -> tuple[Array, Array]:
        """Copies of every box held: ``(lo, hi)``, each ``(n, dof)``."""
        with self._lock:
            return self._lo[: self._n].copy(), self._hi[: self._n].copy()

    def add(self, lo: Array, hi: Array, certificate: str) -> int:
        """Add the boxes ``lo[b] <= q <= hi[b]`` (each ``(B, dof)`` or ``(dof,)``), certified
        free under ``certificate``; returns how many were kept. Raises ValueError (nothing
        added) for another certificate, a wrong shape, a non-finite bound, lo > hi or a
        box outside the joint limits."""
        if certificate != self.certificate:
            raise ValueError(f"box certified under certificate {str(certificate)[:12]}, this store holds {self.certificate[:12]}: "
                             "boxes of another scene or certificate version are never mixed")
        lo = np.atleast_2d(np.asarray(lo, dtype=float))
        hi = np.atleast_2d(np.asarray(hi, dtype=float))
        if lo.shape != hi.shape or lo.ndim != 2 or lo.shape[1] != self.dof:
            raise ValueError(f"boxes must be two (B, {self.dof}) arrays, got {lo.shape} and {hi.shape}")
        if not (np.isfinite(lo).all() and np.isfinite(hi).all()):
            raise ValueError("box bounds must be finite")
        if (lo > hi).any():
            raise ValueError("every box must have lo <= hi in every joint")
        if (lo < self.lower).any() or (hi > self.upper).any():
            raise ValueError("every box must lie inside the joint limits")
        with self._lock:
            n = self._n
            L, H = self._lo[:n], self._hi[:n]
            inside = np.all(L[None] <= lo[:, None], axis=2) & np.all(hi[:, None] <= H[None], axis=2)  # (B, n): new b inside held i
            keep: list[int] = []
            for b in np.flatnonzero(~inside.any(axis=1)):
                if any(np.all(lo[k] <= lo[b]) and np.all(hi[b] <= hi[k]) for k in keep):
                    continue
                keep = [k for k in keep if not (np.all(lo[b] <= lo[k]) and np.all(hi[k] <= hi[b]))] + [int(b)]
            if not keep:
                return 0
            holds = np.all(lo[keep][:, None] <= L[None], axis=2) & np.all(H[None] <= hi[keep][:, None], axis=2)
            for i in np.flatnonzero(holds.any(axis=0))[::-1]:  # highest first: the swap from the end never moves another of them
                self._remove(int(i))
            for b in keep:
                if self._n == self.capacity:
                    self._remove(int(np.argmin(self._used[: self._n])))
                    self.evicted += 1
                k = self._n
                self._lo[k], self._hi[k] = lo[b], hi[b]
                self._tick += 1
                self._used[k] = self._tick
                self._n += 1
                self.added += 1
            return len(keep)

    def _remove(self, i: int) -> None:
        last = self._n - 1
        if i != last:
            self._lo[i], self._hi[i], self._used[i] = self._lo[last], self._hi[last], self._used[last]
        self._n = last

    def covering(self, a: Array, b: Array) -> tuple[Array, Array] | None:
        """If the boxes held cover the whole segment a → b (every point of it lies in one of
        them): the box holding a that reaches farthest along it (it and the others used count
        as used); else None.

        Box i holds a + t·(b − a) for t in an interval [t0_i, t1_i] (slab by slab); the
        intervals, each shrunk by 1e-9 plus a bound on the rounding of its ends (so that no
        point outside the box is claimed), must chain from t = 0 (a box holding a, tested
        exactly) to t = 1 (one holding b, exactly) without a gap."""
        a = np.asarray(a, dtype=float)
        b = np.asarray(b, dtype=float)
        if a.shape != (self.dof,) or b.shape != (self.dof,):
            raise ValueError(f"a and b must have {self.dof} joint values, got shapes {a.shape} and {b.shape}")
        if not (np.isfinite(a).all() and np.isfinite(b).all()):
            return None
        d = b - a
        with self._lock:
            n = self._n
            lo, hi = self._lo[:n], self._hi[:n]
            at_a = np.all((lo <= a) & (a <= hi), axis=1)
            at_b = np.all((lo <= b) & (b <= hi), axis=1)
            if not (at_a.any() and at_b.any()):
                return None
            moving = d != 0.0
            with np.errstate(divide="ignore", invalid="ignore"):
                t_lo = (lo[:, moving] - a[moving]) / d[moving]
                t_hi = (hi[:, moving] - a[moving]) / d[moving]
            still = np.all((lo[:, ~moving] <= a[~moving]) & (a[~moving] <= hi[:, ~moving]), axis=1)
            # the rounding of (bound − a)/d is below 1e-15·(|a| + |bound| + 1)/|d|; shrink by more
            err = 1e-9 + 1e-15 * (np.abs(a[moving]) + np.abs(lo[:, moving]) + np.abs(hi[:, moving]) + 1.0) / np.abs(d[moving])
            t0 = (np.minimum(t_lo, t_hi) + err).max(axis=1, initial=-np.inf)
            t1 = (np.maximum(t_lo, t_hi) - err).min(axis=1, initial=np.inf)
            t0 = np.where(at_a, 0.0, t0)
            t1 = np.where(at_b, 1.0, t1)
            use = np.flatnonzero(still & (t0 <= t1) & (t1 >= 0.0) & (t0 <= 1.0))
            order = use[np.argsort(t0[use], kind="stable")]
            reach = np.maximum.accumulate(t1[order])  # how far the first i intervals reach (they chain: checked next)
            done = np.flatnonzero(reach >= 1.0)
            if not len(done):
                return None
            k = int(done[0])
            before = np.concatenate([[0.0], reach[:k]])
            if np.any(t0[order[: k + 1]] > before):
                return None  # a gap before the segment's end
            first = np.flatnonzero(at_a)
            k = int(first[np.argmax(t1[first])])
            self._tick += 1
            self._used[use] = self._tick
            self.hits += 1
            return self._lo[k].copy(), self._hi[k].copy()

    def containing(self, q: Array) -> tuple[Array, Array]:
        """The boxes that contain q (``lo <= q <= hi`` in every joint), as copies ``(lo, hi)``
        each ``(k, dof)``, most recently used first; none for a non-finite q. Each one found
        counts as used. Raises ValueError if q has the wrong length."""
        q = np.asarray(q, dtype=float)
        if q.shape != (self.dof,):
            raise ValueError(f"q must have {self.dof} joint values, got shape {q.shape}")
        if not np.isfinite(q).all():
            return np.empty((0, self.dof)), np.empty((0, self.dof))
        with self._lock:
            n = self._n
            found = np.flatnonzero(np.all((self._lo[:n] <= q) & (q <= self._hi[:n]), axis=1))
            if not len(found):
                return np.empty((0, self.dof)), np.empty((0, self.dof))
            found = found[np.argsort(-self._used[found], kind="stable")]
            out = self._lo[found].copy(), self._hi[found].copy()
            self._tick += 1
            self._used[found] = self._tick
            self.hits += len(found)
            return out
