"""Which of many axis-aligned joint-space boxes contain a configuration q.

``BoxIndex`` answers ``containing(q)``, the indices ``b`` with ``lo[b] <= q <= hi[b]``
in every joint, exactly (the same set as a scan of every box), among the 10^4-10^5
boxes of a roadmap, within a servo step's budget.

Layout: per-joint slab bitsets. Each joint's range is cut into ``slabs`` equal slabs;
for every (joint, slab) a bitset marks the boxes whose interval in that joint meets
the slab. A query ANDs one bitset per joint, which leaves the boxes that meet q's grid
cell in every joint (typically one or two), and tests those exactly.

Why bitsets: roadmap boxes range from slivers near obstacles to whole joint ranges,
and in six dimensions any grid that files a box by cells (uniform or multi-level)
either replicates big boxes into thousands of cells or hands each query hundreds of
candidates. Bitsets cost n/8 bytes per (joint, slab): 5 MB for 100k boxes at 64 slabs.

Each (joint, slab) row also lists its non-zero words, so a query walks only the
non-zero words of its sparsest row, ANDs the other joints' rows at those words, and tests
the surviving candidates exactly: one compiled loop (numba). ``servoplan bench --only regions`` measures it against the
brute-force scan on the same queries and counts mismatches (there must be none).
A non-finite q is contained in no box.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from planner.transforms import Array

_ONE = np.uint64(1)


@njit(cache=True, nogil=True)
def _containing(q: Array, origin: Array, scale: Array, top: int, bits: Array, ptr: Array, words: Array, lo: Array, hi: Array, order: Array) -> Array:  # pragma: no cover - compiled
    dof = q.shape[0]
    slabs = top + 1
    cells = np.empty(dof, dtype=np.int64)
    for d in range(dof):
        if not np.isfinite(q[d]):
            return np.empty(0, dtype=np.int64)
        f = (q[d] - origin[d]) * scale[d]
        if f <= 0.0:
            cells[d] = 0
        elif f >= top:
            cells[d] = top
        else:
            cells[d] = int(f)
    sparsest = 0
    fewest = ptr[cells[0] + 1] - ptr[cells[0]]
    for d in range(1, dof):
        r = d * slabs + cells[d]
        if ptr[r + 1] - ptr[r] < fewest:
            fewest = ptr[r + 1] - ptr[r]
            sparsest = d
    row = sparsest * slabs + cells[sparsest]
    out = np.empty(16, dtype=np.int64)
    n = 0
    n_boxes = lo.shape[0]
    for i in range(ptr[row], ptr[row + 1]):
        w = words[i]
        acc = bits[sparsest, cells[sparsest], w]
        d = 0
        while d < dof and acc != 0:
            acc &= bits[d, cells[d], w]
            d += 1
        k = 0
        while acc != 0:
            if acc & _ONE:
                b = w * 64 + k
                if b < n_boxes:
                    inside = True
                    for j in range(dof):
                        if not (lo[b, j] <= q[j] <= hi[b, j]):
                            inside = False
                            break
                    if inside:
                        if n == out.shape[0]:
                            grown = np.empty(2 * n, dtype=np.int64)
                            grown[:n] = out
                            out = grown
                        out[n] = order[b]
                        n += 1
            acc >>= _ONE
            k += 1
    return np.sort(out[:n])


class BoxIndex:
    """Exact containment queries over the boxes ``[lo[b], hi[b]]`` (each ``(n, dof)``)."""

    def __init__(self, lo: Array, hi: Array, slabs: int = 64) -> None:
        lo = np.ascontiguousarray(lo, dtype=float)
        hi = np.ascontiguousarray(hi, dtype=float)
        if lo.shape != hi.shape or lo.ndim != 2:
            raise ValueError(f"box bounds must be two arrays of the same (n, dof) shape, got {lo.shape} and {hi.shape}")
        self.n = len(lo)
        self.dof = lo.shape[1]
        self._empty = np.zeros(0, dtype=np.int64)
        if self.n == 0:
            return
        self.origin = lo.min(axis=0)
        self.scale = slabs / np.maximum(hi.max(axis=0) - self.origin, 1e-12)
        self._top = slabs - 1
        # boxes stored in slab order of their centres (joint 1 first, then 2, 3), so boxes
        # that meet one slab share words, and a row's non-zero words are few
        centre_cells = np.clip(((0.5 * (lo + hi) - self.origin) * self.scale).astype(np.int64), 0, self._top)
        self._order = np.lexsort(centre_cells[:, :3].T[::-1]).astype(np.int64)
        lo, hi = np.ascontiguousarray(lo[self._order]), np.ascontiguousarray(hi[self._order])
        self._lo, self._hi = lo, hi
        a = np.clip(((lo - self.origin) * self.scale).astype(np.int64), 0, self._top)
        b = np.clip(((hi - self.origin) * self.scale).astype(np.int64), 0, self._top)
        words = (self.n + 63) // 64
        s = np.arange(slabs)[:, None]
        self._bits = np.zeros((self.dof, slabs, words), dtype=np.uint64)
        for d in range(self.dof):
            meets = (a[:, d] <= s) & (s <= b[:, d])
            packed = np.packbits(np.pad(meets, ((0, 0), (0, words * 64 - self.n))), axis=1, bitorder="little")
            self._bits[d] = packed.view(np.uint64)
        # for every (joint, slab) row, the words that hold any box: a query walks only the
        # non-zero words of its sparsest row
        nonzero = (self._bits != 0).reshape(self.dof * slabs, words)
        self._ptr = np.zeros(self.dof * slabs + 1, dtype=np.int64)
        np.cumsum(nonzero.sum(axis=1), out=self._ptr[1:])
        self._words = np.nonzero(nonzero)[1].astype(np.int64)

    @property
    def nbytes(self) -> int:
        return 0 if self.n == 0 else int(self._bits.nbytes + self._order.nbytes + self._ptr.nbytes + self._words.nbytes + self._lo.nbytes + self._hi.nbytes)

    def containing(self, q: Array) -> Array:
        """Indices (ascending) of the boxes with lo <= q <= hi in every joint."""
        if self.n == 0:
            return self._empty
        if type(q) is not np.ndarray or q.dtype != np.float64:
            q = np.asarray(q, dtype=float)
        if q.shape != (self.dof,):
            raise ValueError(f"q must have {self.dof} joint values, got shape {q.shape}")
        return _containing(q, self.origin, self.scale, self._top, self._bits, self._ptr, self._words, self._lo, self._hi, self._order)
