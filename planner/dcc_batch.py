"""Many DCC checks in one compiled call: ``Dcc.check`` of every candidate edge of a roadmap.

``check_edges(dcc, Q, eta, pairs)`` gives, for each row (a, b) of ``pairs``, what
``dcc.check(Q[a], Q[b])`` gives (free or not; the boxes of a free edge, bit for bit), with
the endpoints' η taken from ``eta`` (as ``Dcc.seed_eta`` would seed them) and every other
distance query made inside one numba function: the same forward kinematics and exact
distance kernels (``planner.collision``'s compiled ``_segments`` and ``_clearance_channels``), the
same η = (d − δ) − ε, the same priority queue (worst violation first, ties in push order)
and the same floating-point operations in the same order, so nothing of the certificate
changes, only the Python around it goes. Per edge:

    ℓ = |Q[b] − Q[a]|·Rx  (numpy, per edge, exactly as ``Dcc.motion_channels``);
    pop the piece [t0, t1] with the largest max_c(ℓ_c − η_c(t0) − η_c(t1));
    certified when ℓ_c < η_c(t0) + η_c(t1) for every channel c; a collision when
    ℓ.max() < min_motion or η(q(tm)) <= 0 somewhere at the midpoint tm = (t0 + t1)/2;
    else both halves are pushed with ℓ/2.

The boxes of the certified pieces are then made for all edges at once (``Dcc._grow_many``,
``Dcc._clip``: element-wise operations, the same per row as for one edge).

What the compiled path assumes, checked before it is used (``batch_ready``): a serial
revolute chain (``Robot._simple``; other robots go edge by edge through ``Dcc.check``), a
``CollisionWorld`` (``distance_channels``), and that its η equals ``Dcc.eta_channels`` bit
for bit on the given milestones (a DCC whose margin or distances differ from the compiled
formula is checked edge by edge instead, never with other numbers).
"""

from __future__ import annotations

import numba
import numpy as np

from planner.collision import _clearance_channels, _segments
from planner.dcc import Dcc
from planner.transforms import Array

_jit = numba.njit(cache=True, nogil=True)


@_jit
def _eta_into(q: Array, W: tuple, margins: Array, eps: float, out: Array) -> None:
    """out = η per channel at q, bodies then body pairs: ``Dcc.eta_channels``, the same compiled
    ``_clearance_channels`` (each channel less its own margin, δ or δ_s) less ε."""
    P0, P1 = _segments(q, W[0], W[1], W[2], W[3], W[4])
    c = _clearance_channels(P0, P1, W[5], W[3], W[6], W[7], W[8], W[9], W[10], W[11], W[12], W[13], W[14], W[15], W[16], W[17],
                            margins[0], margins[1])
    for k in range(c.shape[0]):
        out[k] = c[k] - eps


@_jit
def eta_many(Q: Array, W: tuple, margins: Array, eps: float, channels: int) -> Array:
    """η per channel (M, channels) of every row of Q."""
    out = np.empty((Q.shape[0], channels))
    for m in range(Q.shape[0]):
        _eta_into(Q[m], W, margins, eps, out[m])
    return out


@_jit
def _grow1(a: Array, n: int) -> Array:
    b = np.empty(max(2 * a.shape[0], n), a.dtype)
    b[: a.shape[0]] = a
    return b


@_jit
def _grow2(a: Array, n: int) -> Array:
    b = np.empty((max(2 * a.shape[0], n), a.shape[1]), a.dtype)
    b[: a.shape[0]] = a
    return b


@_jit
def _before(pri: Array, i: int, j: int) -> bool:
    """heapq's order of (priority, push counter) tuples; the counter is the piece index."""
    return pri[i] < pri[j] or (pri[i] == pri[j] and i < j)


@_jit
def _heap_push(heap: Array, n: int, pri: Array, item: int) -> None:
    heap[n] = item
    k = n
    while k > 0:
        p = (k - 1) >> 1
        if _before(pri, heap[k], heap[p]):
            heap[k], heap[p] = heap[p], heap[k]
            k = p
        else:
            break


@_jit
def _heap_pop(heap: Array, n: int, pri: Array) -> int:
    top = heap[0]
    n -= 1
    heap[0] = heap[n]
    k = 0
    while True:
        c = 2 * k + 1
        if c >= n:
            break
        if c + 1 < n and _before(pri, heap[c + 1], heap[c]):
            c += 1
        if _before(pri, heap[c], heap[k]):
            heap[k], heap[c] = heap[c], heap[k]
            k = c
        else:
            break
    return top


@_jit
def _violation(lk: Array, e0: Array, e1: Array) -> float:
    """max_c (ℓ_c − η0_c) − η1_c, NaN if any is NaN (as ndarray.max)."""
    m = -np.inf
    for c in range(lk.shape[0]):
        v = lk[c] - e0[c] - e1[c]
        if v != v:
            return v
        if v > m:
            m = v
    return m


@_jit
def _check_edges(Q: Array, eta: Array, pairs: Array, lam: Array, min_motion: float, W: tuple, margins: Array, eps: float):  # noqa: ANN202
    """(free (C,), queries (C,), pieces per free edge (C,), t0 (P,), t1 (P,), slack (P, K)):
    the certified pieces of the free edges, edge by edge, each edge's in order of t0, with
    slack = (η(t0) + η(t1)) − ℓ per channel."""
    C, K, dof = pairs.shape[0], eta.shape[1], Q.shape[1]
    free = np.zeros(C, dtype=np.bool_)
    queries = np.zeros(C, dtype=np.int64)
    count = np.zeros(C, dtype=np.int64)
    out_t0 = np.empty(1024)
    out_t1 = np.empty(1024)
    out_slack = np.empty((1024, K))
    n_out = 0
    pts = np.empty((64, K))  # η of the edge's evaluated configurations: 0 = Q[a], 1 = Q[b], then midpoints
    p_t0 = np.empty(128)
    p_t1 = np.empty(128)
    p_i0 = np.empty(128, dtype=np.int64)
    p_i1 = np.empty(128, dtype=np.int64)
    p_lk = np.empty((128, K))
    p_pri = np.empty(128)
    heap = np.empty(128, dtype=np.int64)
    done = np.empty(128, dtype=np.int64)
    q = np.empty(dof)
    dq = np.empty(dof)
    for e in range(C):
        a, b = pairs[e, 0], pairs[e, 1]
        bad = False
        for c in range(K):
            if eta[a, c] <= 0.0 or eta[b, c] <= 0.0:
                bad = True
        if bad:
            continue
        for j in range(dof):
            dq[j] = Q[b, j] - Q[a, j]
        pts[0] = eta[a]
        pts[1] = eta[b]
        n_pts = 2
        p_t0[0], p_t1[0], p_i0[0], p_i1[0] = 0.0, 1.0, 0, 1
        p_lk[0] = lam[e]
        p_pri[0] = -_violation(p_lk[0], pts[0], pts[1])
        n_pieces = 1
        heap[0] = 0
        n_heap = 1
        n_done = 0
        ok = True
        while n_heap > 0:
            i = _heap_pop(heap, n_heap, p_pri)
            n_heap -= 1
            e0, e1, lk = pts[p_i0[i]], pts[p_i1[i]], p_lk[i]
            certified = True
            lk_max = -np.inf
            for c in range(K):
                if not lk[c] < e0[c] + e1[c]:
                    certified = False
                if lk[c] > lk_max:
                    lk_max = lk[c]
            if certified:
                if n_done >= done.shape[0]:
                    done = _grow1(done, n_done + 1)
                done[n_done] = i
                n_done += 1
                continue
            if lk_max < min_motion:
                ok = False
                break
            tm = (p_t0[i] + p_t1[i]) / 2.0
            for j in range(dof):
                q[j] = Q[a, j] + tm * dq[j]
            if n_pts >= pts.shape[0]:
                pts = _grow2(pts, n_pts + 1)
            _eta_into(q, W, margins, eps, pts[n_pts])
            queries[e] += 1
            hit = False
            for c in range(K):
                if pts[n_pts, c] <= 0.0:
                    hit = True
            if hit:
                ok = False
                break
            m = n_pts
            n_pts += 1
            if n_pieces + 2 > p_t0.shape[0]:
                need = n_pieces + 2
                p_t0, p_t1, p_pri = _grow1(p_t0, need), _grow1(p_t1, need), _grow1(p_pri, need)
                p_i0, p_i1, heap = _grow1(p_i0, need), _grow1(p_i1, need), _grow1(heap, need)
                p_lk = _grow2(p_lk, need)
            n = n_pieces
            p_t0[n], p_t1[n], p_i0[n], p_i1[n] = p_t0[i], tm, p_i0[i], m
            p_t0[n + 1], p_t1[n + 1], p_i0[n + 1], p_i1[n + 1] = tm, p_t1[i], m, p_i1[i]
            for c in range(K):
                p_lk[n, c] = lk[c] / 2.0
                p_lk[n + 1, c] = lk[c] / 2.0
            for k in (n, n + 1):
                p_pri[k] = -_violation(p_lk[k], pts[p_i0[k]], pts[p_i1[k]])
                _heap_push(heap, n_heap, p_pri, k)
                n_heap += 1
            n_pieces += 2
        if not ok:
            continue
        free[e] = True
        count[e] = n_done
        order = np.argsort(p_t0[done[:n_done]])
        if n_out + n_done > out_t0.shape[0]:
            out_t0, out_t1, out_slack = _grow1(out_t0, n_out + n_done), _grow1(out_t1, n_out + n_done), _grow2(out_slack, n_out + n_done)
        for r in range(n_done):
            i = done[order[r]]
            out_t0[n_out] = p_t0[i]
            out_t1[n_out] = p_t1[i]
            e0, e1, lk = pts[p_i0[i]], pts[p_i1[i]], p_lk[i]
            for c in range(K):
                out_slack[n_out, c] = e0[c] + e1[c] - lk[c]
            n_out += 1
    return free, queries, count, out_t0[:n_out].copy(), out_t1[:n_out].copy(), out_slack[:n_out].copy()


def _world_consts(dcc: Dcc) -> tuple | None:
    """The compiled kernels' arguments for this DCC's world, or None when the compiled path does not apply."""
    world, robot = dcc.world, dcc.robot
    if not getattr(robot, "_simple", False) or not hasattr(world, "distance_channels") or not hasattr(world, "_channel_consts"):
        return None
    if not len(world.shapes):
        return None
    return (
        robot.joint_origins, robot._sin_coeff, robot._vers_coeff, world._shape_body, world._ends,
        world._rad, world.n_bodies, world._kind, world._oR, world._ot, world._opar, world._orad, *world._channel_consts(),
    )


def _consts(dcc: Dcc) -> tuple[tuple, Array, float] | None:
    got = getattr(dcc, "_batch_consts", False)
    if got is False:
        W = _world_consts(dcc)
        got = None if W is None else (W, np.array([dcc.margin, dcc.self_margin], dtype=float), float(dcc.world.distance_tolerance))
        dcc._batch_consts = got
    return got


def batch_ready(dcc: Dcc, Q: Array, eta: Array) -> bool:
    """True when the compiled path gives exactly ``dcc.eta_channels``: the robot and world it
    models, and the η of a few rows of Q computed here bit-equal to ``eta`` (the values the
    caller measured, with the DCC's own formula)."""
    got = _consts(dcc)
    if got is None or eta.ndim != 2 or eta.shape != (len(Q), dcc.Rx.shape[1]) or not len(Q):
        return False
    W, margins, eps = got
    rows = np.unique(np.linspace(0, len(Q) - 1, min(4, len(Q))).astype(np.int64))
    return bool(np.array_equal(eta_many(Q[rows], W, margins, eps, dcc.Rx.shape[1]), eta[rows]))


def eta_rows(dcc: Dcc, Q: Array) -> Array:
    """``dcc.eta_channels`` of every row of Q, (M, channels): one compiled call when the
    compiled formula gives ``eta_channels``' value on the first row bit for bit, else row by row."""
    Q = np.ascontiguousarray(Q, dtype=float).reshape(len(Q), -1)
    got = _consts(dcc)
    if got is not None and len(Q):
        W, margins, eps = got
        out = eta_many(Q, W, margins, eps, dcc.Rx.shape[1])
        if np.array_equal(out[0], dcc.eta_channels(Q[0])):
            return out
    return np.array([dcc.eta_channels(q) for q in Q]).reshape(len(Q), -1)


def check_edges(dcc: Dcc, Q: Array, eta: Array, pairs: Array) -> tuple[Array, Array, Array, Array, int]:
    """``dcc.check(Q[a], Q[b])`` for every row (a, b) of ``pairs``, given η(Q[i]) = ``eta[i]``
    per channel as ``dcc.eta_channels`` gives it. Returns ``(free (C,) bool, boxes per
    edge (C,) int (0 unless free), boxes_lo, boxes_hi, distance queries)``: the boxes of
    the free edges in order, each edge's from Q[a] to Q[b], bit for bit those of
    ``dcc.check``; the queries are those of the midpoints (the endpoints' η are given)."""
    Q = np.ascontiguousarray(Q, dtype=float)
    eta = np.ascontiguousarray(eta, dtype=float)
    pairs = np.ascontiguousarray(pairs, dtype=np.int64).reshape(-1, 2)
    dof = Q.shape[1]
    if len(pairs) and (pairs.min() < 0 or pairs.max() >= len(Q)):
        raise ValueError(f"check_edges: pairs refer to rows outside the {len(Q)} configurations")
    if not len(pairs):
        return np.zeros(0, dtype=bool), np.zeros(0, dtype=np.int64), np.zeros((0, dof)), np.zeros((0, dof)), 0
    if not batch_ready(dcc, Q, eta):
        return _check_one_by_one(dcc, Q, eta, pairs)
    W, margins, eps = _consts(dcc)
    DQ = Q[pairs[:, 1]] - Q[pairs[:, 0]]
    lam = np.array([dcc.motion_channels(dq) for dq in DQ]).reshape(len(pairs), -1)
    free, queries, count, t0, t1, slack = _check_edges(Q, eta, pairs, lam, dcc.min_motion, W, margins, eps)
    edge = np.repeat(np.arange(len(pairs)), count)
    qa, dq = Q[pairs[edge, 0]], DQ[edge]
    A = qa + t0[:, None] * dq
    B = qa + t1[:, None] * dq
    lo, hi = np.minimum(A, B), np.maximum(A, B)
    if dcc.inflate and len(slack):
        grow = dcc._grow_many(slack)
        lo, hi = lo - grow, hi + grow
    lo, hi = dcc._clip(lo, hi)
    return free, count, lo.reshape(-1, dof), hi.reshape(-1, dof), int(queries.sum())


def _check_one_by_one(dcc: Dcc, Q: Array, eta: Array, pairs: Array) -> tuple[Array, Array, Array, Array, int]:
    """The same through ``Dcc.check``, the given η seeding its cache."""
    for i in np.unique(pairs):
        dcc.seed_eta(Q[i], eta[i])
    q0 = dcc.queries
    free = np.zeros(len(pairs), dtype=bool)
    count = np.zeros(len(pairs), dtype=np.int64)
    lo_parts, hi_parts = [], []
    for c, (a, b) in enumerate(pairs):
        res = dcc.check(Q[a], Q[b])
        if res.free:
            free[c] = True
            count[c] = len(res.boxes_lo)
            lo_parts.append(res.boxes_lo)
            hi_parts.append(res.boxes_hi)
    dof = Q.shape[1]
    lo = np.concatenate(lo_parts) if lo_parts else np.zeros((0, dof))
    hi = np.concatenate(hi_parts) if hi_parts else np.zeros((0, dof))
    return free, count, lo, hi, dcc.queries - q0
