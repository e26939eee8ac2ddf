"""Which of many axis-aligned joint-space boxes contain a configuration q.

``BoxIndex`` answers ``containing(q)``, the indices ``b`` (ascending) with
``lo[b] <= q <= hi[b]`` in every joint, exactly (the same set as a scan of every box),
among the 10^4-10^6 boxes of a roadmap, within a few microseconds.

Layout: a bounding-volume hierarchy. The boxes are permuted so that every node of a
complete binary tree of depth ``L`` owns a contiguous run of them: node ``p`` of depth
``d`` (heap index ``2^d - 1 + p``) owns the boxes at positions ``[p n / 2^d, (p+1) n / 2^d)``
(integer division), and each node splits its run at the median of the box centres along
the axis where they spread most. A node stores the componentwise min of its boxes' ``lo``
and max of their ``hi``; these are the same floating-point numbers as the boxes' own
bounds, so the pruning test ``node_lo <= q <= node_hi`` never drops a box that contains
q (on faces included). A leaf holds at most ``leaf`` boxes, each tested exactly.

Per query: one allocation (a small buffer holding the traversal stack and the answer,
of which the answer is returned as a view, so threads sharing an index never share a
buffer) and one compiled call (numba, releasing the GIL) with four arguments, made through
the compiled entry point of its one signature so the dispatcher's type resolution is
skipped; the arguments' types are therefore enforced here before the call.
``servoplan bench --only regions`` measures it against the brute-force scan on the same
queries and counts mismatches (there must be none). A non-finite q is contained in no box.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numba import njit

from planner.transforms import Array

_STACK = 64  # traversal stack slots at the head of the scratch buffer; a tree of depth L needs L + 1
_ROOM = 64  # answers the first call has room for; a larger answer is recomputed into a buffer that fits
_F64 = np.dtype(np.float64)


@njit("int64(float64[:], float64[:, ::1], int64[::1], int64[::1])", cache=True, nogil=True)
def _containing(q: Array, bounds: Array, perm: Array, scratch: Array) -> int:  # pragma: no cover - compiled
    """Write the ascending indices of the boxes containing q to ``scratch[_STACK:]`` and
    return how many there are; if that exceeds the room, only the count is meaningful.

    ``bounds`` rows ``[0, n_nodes)`` are the tree's nodes, rows ``[n_nodes, n_nodes + n)``
    the boxes in tree order; each row is ``(lo_0..lo_{dof-1}, hi_0..hi_{dof-1})``."""
    dof = q.shape[0]
    for j in range(dof):
        if not np.isfinite(q[j]):
            return 0
    n = perm.shape[0]
    n_nodes = bounds.shape[0] - n
    first_leaf = n_nodes // 2
    depth = 0
    while (1 << depth) - 1 < first_leaf:
        depth += 1
    room = scratch.shape[0] - _STACK
    count = 0
    scratch[0] = 0
    sp = 1
    while sp > 0:
        sp -= 1
        k = scratch[sp]
        inside = True
        for j in range(dof):
            if not (bounds[k, j] <= q[j] <= bounds[k, dof + j]):
                inside = False
                break
        if not inside:
            continue
        if k < first_leaf:
            scratch[sp] = 2 * k + 2
            scratch[sp + 1] = 2 * k + 1
            sp += 2
            continue
        p = k - first_leaf
        for i in range((p * n) >> depth, ((p + 1) * n) >> depth):
            r = n_nodes + i
            inside = True
            for j in range(dof):
                if not (bounds[r, j] <= q[j] <= bounds[r, dof + j]):
                    inside = False
                    break
            if inside:
                if count < room:
                    scratch[_STACK + count] = perm[i]
                count += 1
    if count <= room:
        scratch[_STACK : _STACK + count].sort()
    return count


@njit(cache=True, nogil=True)
def _build(lo: Array, hi: Array, depth: int) -> tuple[Array, Array]:  # pragma: no cover - compiled
    """The tree of depth ``depth`` over the boxes: ``(bounds, perm)`` as ``_containing`` reads them.

    Level by level, each node's run of boxes is sorted (stably) by the centre coordinate
    along the joint where its centres spread most, so its two children split it at the median."""
    n, dof = lo.shape
    perm = np.arange(n)
    for d in range(depth):
        for p in range(1 << d):
            s, e = (p * n) >> d, ((p + 1) * n) >> d
            axis, widest = 0, -1.0
            for j in range(dof):
                mn, mx = np.inf, -np.inf
                for i in range(s, e):
                    c = lo[perm[i], j] + hi[perm[i], j]
                    mn = min(mn, c)
                    mx = max(mx, c)
                if mx - mn > widest:
                    axis, widest = j, mx - mn
            key = np.empty(e - s)
            for i in range(s, e):
                key[i - s] = lo[perm[i], axis] + hi[perm[i], axis]
            perm[s:e] = perm[s:e][np.argsort(key, kind="mergesort")]
    first_leaf = (1 << depth) - 1
    n_nodes = 2 * first_leaf + 1
    bounds = np.empty((n_nodes + n, 2 * dof))
    for i in range(n):
        for j in range(dof):
            bounds[n_nodes + i, j] = lo[perm[i], j]
            bounds[n_nodes + i, dof + j] = hi[perm[i], j]
    for p in range(first_leaf + 1):
        k = first_leaf + p
        bounds[k, :dof] = np.inf
        bounds[k, dof:] = -np.inf
        for i in range((p * n) >> depth, ((p + 1) * n) >> depth):
            for j in range(dof):
                bounds[k, j] = min(bounds[k, j], bounds[n_nodes + i, j])
                bounds[k, dof + j] = max(bounds[k, dof + j], bounds[n_nodes + i, dof + j])
    for k in range(first_leaf - 1, -1, -1):
        for j in range(dof):
            bounds[k, j] = min(bounds[2 * k + 1, j], bounds[2 * k + 2, j])
            bounds[k, dof + j] = max(bounds[2 * k + 1, dof + j], bounds[2 * k + 2, dof + j])
    return bounds, perm


def _entry(dispatcher: Callable[..., int]) -> Callable[..., int]:
    """The compiled function of a one-signature dispatcher, callable without type dispatch
    (the dispatcher itself if this numba keeps it elsewhere)."""
    try:
        return dispatcher.overloads[dispatcher.signatures[0]].entry_point  # type: ignore[attr-defined]
    except (AttributeError, IndexError, KeyError):
        return dispatcher


class BoxIndex:
    """Exact containment queries over the boxes ``[lo[b], hi[b]]`` (each ``(n, dof)``).

    Bounds may be infinite; a box with ``lo > hi`` in some joint contains nothing (as in
    the scan); NaN bounds are refused. ``leaf`` (>= 2) is the most boxes a leaf holds."""

    def __init__(self, lo: Array, hi: Array, leaf: int = 8) -> None:
        lo = np.ascontiguousarray(lo, dtype=float)
        hi = np.ascontiguousarray(hi, dtype=float)
        if lo.shape != hi.shape or lo.ndim != 2:
            raise ValueError(f"box bounds must be two arrays of the same (n, dof) shape, got {lo.shape} and {hi.shape}")
        if np.isnan(lo).any() or np.isnan(hi).any():
            raise ValueError("box bounds must not be NaN (a NaN bound would hide its neighbours in the tree)")
        if leaf < 2:
            raise ValueError(f"leaf must be at least 2 boxes, got {leaf}")
        self.n = len(lo)
        self.dof = lo.shape[1]
        self._shape = (self.dof,)
        self._empty = np.zeros(0, dtype=np.int64)
        self._empty.flags.writeable = False
        self.depth = 0
        if self.n == 0:
            return
        n = self.n
        # depth L with at most `leaf` boxes per leaf and 2^L <= n (no empty node)
        while (n + (1 << self.depth) - 1) >> self.depth > leaf:
            self.depth += 1
        self._bounds, self._perm = _build(lo, hi, self.depth)
        self._call = _entry(_containing)

    @property
    def nbytes(self) -> int:
        return 0 if self.n == 0 else int(self._bounds.nbytes + self._perm.nbytes)

    def containing(self, q: Array) -> Array:
        """Indices (ascending) of the boxes with lo <= q <= hi in every joint: an array no
        other answer shares memory with, or a shared read-only empty one when no box contains
        q. Raises ValueError unless q has ``dof`` values."""
        if self.n == 0:
            return self._empty
        if type(q) is not np.ndarray or q.dtype is not _F64 or q.shape != self._shape:
            q = np.asarray(q, dtype=float)
            if q.shape != self._shape:
                raise ValueError(f"q must have {self.dof} joint values, got shape {q.shape}")
        scratch = np.empty(_STACK + _ROOM, dtype=np.int64)
        count = self._call(q, self._bounds, self._perm, scratch)
        if count == 0:
            return self._empty
        if count > _ROOM:
            scratch = np.empty(_STACK + count, dtype=np.int64)
            self._call(q, self._bounds, self._perm, scratch)
        return scratch[_STACK : _STACK + count]
