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
        kept = 0
        with self._lock:
            for a, b in zip(lo, hi):
                kept += self._add_one(a, b)
        return kept

    def _add_one(self, lo: Array, hi: Array) -> int:
        n = self._n
        L, H = self._lo[:n], self._hi[:n]
        if n and np.any(np.all(L <= lo, axis=1) & np.all(hi <= H, axis=1)):
            return 0
        inner = np.flatnonzero(np.all(lo <= L, axis=1) & np.all(H <= hi, axis=1)) if n else np.zeros(0, dtype=int)
        for i in inner[::-1]:  # highest first, so the swap from the end never moves another of them
            self._remove(int(i))
        if self._n == self.capacity:
            self._remove(int(np.argmin(self._used[: self._n])))
            self.evicted += 1
        i = self._n
        self._lo[i], self._hi[i] = lo, hi
        self._tick += 1
        self._used[i] = self._tick
        self._n += 1
        self.added += 1
        return 1

    def _remove(self, i: int) -> None:
        last = self._n - 1
        if i != last:
            self._lo[i], self._hi[i], self._used[i] = self._lo[last], self._hi[last], self._used[last]
        self._n = last

    def holding(self, points: Array) -> tuple[Array, Array] | None:
        """A box that contains every one of ``points`` (P, dof), the most recently used of
        them (it then counts as used), or None. A box holds them all exactly when it holds
        their bounding box; none holds a non-finite point."""
        P = np.atleast_2d(np.asarray(points, dtype=float))
        if P.ndim != 2 or P.shape[1] != self.dof:
            raise ValueError(f"points must be (P, {self.dof}), got shape {P.shape}")
        if not np.isfinite(P).all():
            return None
        a, b = P.min(axis=0), P.max(axis=0)
        with self._lock:
            n = self._n
            found = np.flatnonzero(np.all((self._lo[:n] <= a) & (b <= self._hi[:n]), axis=1))
            if not len(found):
                return None
            i = int(found[np.argmax(self._used[found])])
            self._tick += 1
            self._used[i] = self._tick
            self.hits += 1
            return self._lo[i].copy(), self._hi[i].copy()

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
