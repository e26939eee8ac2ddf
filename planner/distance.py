"""Exact distances between swept-sphere shapes and the cell's obstacles (numba kernels).

The robot is modelled by swept spheres: a capsule is the set of points within r of a
segment [p0, p1], a sphere is a capsule whose segment is a point. So every distance the
collision world needs is a *segment* against a convex *core*, minus the radii:

    dist(capsule(p0, p1, r), C ⊕ B(ρ)) = min_{t ∈ [0, 1]} sd_C(p0 + t·(p1 − p0)) − r − ρ

with sd_C the signed distance to the convex set C: a box or a solid cylinder, or a point
or a segment for sphere and capsule obstacles (inflated by their radius ρ). sd_C is convex
and 1-Lipschitz in the point, so f(t) = sd_C(p(t)) is convex in t. A positive value is the
Euclidean distance between the two solids; a value <= 0 means they touch or overlap (then
it is minus the depth of the segment's deepest point, minus r + ρ: not the translational
penetration depth). Either way the value is 1-Lipschitz in the motion of the two shapes,
which is what DCC uses.

Methods and error (ε_num is floating-point rounding, ~1e-15 m at the scale of a cell):

- **point / segment vs segment** (sphere and capsule obstacles, self-collision): the
  minimum of the convex quadratic |a(s) − b(t)|² over [0, 1]² is either at its stationary
  point, where it is the distance between the two lines, |r·(u×v)| / |u×v| (needs no s, t),
  or on one of the square's four edges, each a point-segment projection clamped to the
  segment. The line distance is a lower bound everywhere, so admitting it when (s, t) is
  inside the square up to 1e-9 can only lower the result. Segments closer to parallel than
  sin θ = 1e-8 use the edges only (there the edges attain the minimum up to |u|·sin θ).
  Error <= 1e-8 m.
- **segment vs box**: the six face planes split [0, 1] into at most 7 intervals, on each
  of which the set of clamped coordinates is fixed, so sd² is one convex quadratic there;
  its minimiser clamped to the interval is a closed form. Exact up to ε_num. If the segment
  reaches into the box, sd = max_i(|x_i| − h_i) is convex piecewise linear there and is
  minimised exactly over its kinks (x_i = 0; |x_i| − h_i = |x_j| − h_j) and the ends.
- **segment vs cylinder**: the rim makes sd non-polynomial, so f is minimised by golden
  section, which keeps a minimiser of a convex function inside its bracket [a, b]. With
  L = |p1 − p0|, f(t*) >= f(c) − L·(b − a) for the final inner point c; the kernel returns
  min f(evaluated) − L·(b − a), a certified lower bound within ``CYLINDER_TOLERANCE``.

So every distance here is at most ``ERROR_BOUND`` above the truth (and, but for the
cylinder's bracket, at most ε_num below it). The kernels are compiled once by numba
(cached on disk) and loop over pairs; measured in ``servoplan bench --only distance``.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from planner.transforms import Array

CYLINDER_TOLERANCE = 1e-7  # m: golden section stops when L·(b − a) is below this
ERROR_BOUND = 1e-6  # m: what a distance here may exceed the truth by (10x the largest error above)

KIND_BOX, KIND_CYLINDER, KIND_SEGMENT = 0, 1, 2  # obstacle cores; sphere and capsule are segments

_INV_PHI = (math.sqrt(5.0) - 1.0) / 2.0
_PARALLEL = 1e-16  # sin² θ below which two segments count as parallel
_SLACK = 1e-9

_jit = numba.njit(cache=True, nogil=True, error_model="numpy")


# ------------------------------------------------------------------ scalar kernels


@_jit
def _pt_seg(px: float, py: float, pz: float, ax: float, ay: float, az: float, bx: float, by: float, bz: float) -> float:
    ux, uy, uz = bx - ax, by - ay, bz - az
    uu = ux * ux + uy * uy + uz * uz
    t = 0.0
    if uu > 0.0:
        t = ((px - ax) * ux + (py - ay) * uy + (pz - az) * uz) / uu
        t = min(max(t, 0.0), 1.0)
    dx, dy, dz = px - (ax + t * ux), py - (ay + t * uy), pz - (az + t * uz)
    return math.sqrt(dx * dx + dy * dy + dz * dz)


@_jit
def _seg_seg(a0: Array, a1: Array, b0: Array, b1: Array) -> float:
    d = min(
        min(_pt_seg(a0[0], a0[1], a0[2], b0[0], b0[1], b0[2], b1[0], b1[1], b1[2]), _pt_seg(a1[0], a1[1], a1[2], b0[0], b0[1], b0[2], b1[0], b1[1], b1[2])),
        min(_pt_seg(b0[0], b0[1], b0[2], a0[0], a0[1], a0[2], a1[0], a1[1], a1[2]), _pt_seg(b1[0], b1[1], b1[2], a0[0], a0[1], a0[2], a1[0], a1[1], a1[2])),
    )
    ux, uy, uz = a1[0] - a0[0], a1[1] - a0[1], a1[2] - a0[2]
    vx, vy, vz = b1[0] - b0[0], b1[1] - b0[1], b1[2] - b0[2]
    rx, ry, rz = a0[0] - b0[0], a0[1] - b0[1], a0[2] - b0[2]
    nx, ny, nz = uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx
    nn = nx * nx + ny * ny + nz * nz
    uu = ux * ux + uy * uy + uz * uz
    vv = vx * vx + vy * vy + vz * vz
    if nn > _PARALLEL * uu * vv and nn > 0.0:
        uv = ux * vx + uy * vy + uz * vz
        ru = rx * ux + ry * uy + rz * uz
        rv = rx * vx + ry * vy + rz * vz
        den = uu * vv - uv * uv
        if den > 0.0:
            s = (uv * rv - vv * ru) / den
            t = (uu * rv - uv * ru) / den
            if -_SLACK <= s <= 1.0 + _SLACK and -_SLACK <= t <= 1.0 + _SLACK:
                line = abs(rx * nx + ry * ny + rz * nz) / math.sqrt(nn)
                d = min(d, line)
    return d


@_jit
def _pt_box(x: float, y: float, z: float, hx: float, hy: float, hz: float) -> float:
    qx, qy, qz = abs(x) - hx, abs(y) - hy, abs(z) - hz
    ox, oy, oz = max(qx, 0.0), max(qy, 0.0), max(qz, 0.0)
    return math.sqrt(ox * ox + oy * oy + oz * oz) + min(max(qx, max(qy, qz)), 0.0)


@_jit
def _pt_cyl(x: float, y: float, z: float, r: float, hz: float) -> float:
    qa = math.sqrt(x * x + y * y) - r
    qb = abs(z) - hz
    oa, ob = max(qa, 0.0), max(qb, 0.0)
    return math.sqrt(oa * oa + ob * ob) + min(max(qa, qb), 0.0)


@_jit
def _seg_box(p: Array, d: Array, h: Array) -> float:
    """min over t ∈ [0, 1] of sd_box(p + t·d); p, d, h (3,) in the box frame."""
    ts = np.empty(8)
    ts[0], ts[7] = 0.0, 1.0
    for i in range(3):
        for k in range(2):
            t = 0.0
            if d[i] != 0.0:
                t = ((h[i] if k else -h[i]) - p[i]) / d[i]
                t = min(max(t, 0.0), 1.0)
            ts[1 + 2 * i + k] = t
    for i in range(2, 8):  # insertion sort of the six breakpoints between 0 and 1
        v = ts[i]
        j = i - 1
        while j >= 1 and ts[j] > v:
            ts[j + 1] = ts[j]
            j -= 1
        ts[j + 1] = v
    best = min(_pt_box(p[0], p[1], p[2], h[0], h[1], h[2]), _pt_box(p[0] + d[0], p[1] + d[1], p[2] + d[2], h[0], h[1], h[2]))
    for k in range(7):
        lo, hi = ts[k], ts[k + 1]
        if hi <= lo:
            continue
        mid = 0.5 * (lo + hi)
        num = 0.0
        den = 0.0
        for i in range(3):
            x = p[i] + mid * d[i]
            if x > h[i]:
                num += (p[i] - h[i]) * d[i]
                den += d[i] * d[i]
            elif x < -h[i]:
                num += (p[i] + h[i]) * d[i]
                den += d[i] * d[i]
        t = lo
        if den > 0.0:
            t = min(max(-num / den, lo), hi)
        v = _pt_box(p[0] + t * d[0], p[1] + t * d[1], p[2] + t * d[2], h[0], h[1], h[2])
        best = min(best, v)
    if best <= 0.0:
        for i in range(3):
            if d[i] != 0.0:
                t = min(max(-p[i] / d[i], 0.0), 1.0)
                best = min(best, _pt_box(p[0] + t * d[0], p[1] + t * d[1], p[2] + t * d[2], h[0], h[1], h[2]))
            for j in range(i + 1, 3):
                for si in (-1.0, 1.0):
                    for sj in (-1.0, 1.0):
                        den = si * d[i] - sj * d[j]
                        if den != 0.0:
                            t = (h[i] - h[j] - si * p[i] + sj * p[j]) / den
                            t = min(max(t, 0.0), 1.0)
                            best = min(best, _pt_box(p[0] + t * d[0], p[1] + t * d[1], p[2] + t * d[2], h[0], h[1], h[2]))
    return best


@_jit
def _seg_cyl(p: Array, d: Array, r: float, hz: float, tol: float) -> float:
    """A lower bound, within tol, on min over t ∈ [0, 1] of sd_cyl(p + t·d) (cylinder frame)."""
    L = math.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
    best = min(_pt_cyl(p[0], p[1], p[2], r, hz), _pt_cyl(p[0] + d[0], p[1] + d[1], p[2] + d[2], r, hz))
    if L <= tol:
        return best - L
    a, b = 0.0, 1.0
    c, e = b - _INV_PHI, _INV_PHI
    fc = _pt_cyl(p[0] + c * d[0], p[1] + c * d[1], p[2] + c * d[2], r, hz)
    fe = _pt_cyl(p[0] + e * d[0], p[1] + e * d[1], p[2] + e * d[2], r, hz)
    while L * (b - a) > tol:
        if fc <= fe:  # a minimiser lies in [a, e]
            b, e, fe = e, c, fc
            c = b - _INV_PHI * (b - a)
            fc = _pt_cyl(p[0] + c * d[0], p[1] + c * d[1], p[2] + c * d[2], r, hz)
        else:  # in [c, b]
            a, c, fc = c, e, fe
            e = a + _INV_PHI * (b - a)
            fe = _pt_cyl(p[0] + e * d[0], p[1] + e * d[1], p[2] + e * d[2], r, hz)
        best = min(best, min(fc, fe))
    return best - L * (b - a)


@_jit
def _core_point(kind: int, x: Array, R: Array, t: Array, par: Array) -> float:
    """sd of the obstacle's core at the world point x (no inflation)."""
    if kind == KIND_SEGMENT:
        half = par[1]
        return _pt_seg(x[0], x[1], x[2], t[0] - R[0, 2] * half, t[1] - R[1, 2] * half, t[2] - R[2, 2] * half,
                       t[0] + R[0, 2] * half, t[1] + R[1, 2] * half, t[2] + R[2, 2] * half)
    lx = (x[0] - t[0]) * R[0, 0] + (x[1] - t[1]) * R[1, 0] + (x[2] - t[2]) * R[2, 0]
    ly = (x[0] - t[0]) * R[0, 1] + (x[1] - t[1]) * R[1, 1] + (x[2] - t[2]) * R[2, 1]
    lz = (x[0] - t[0]) * R[0, 2] + (x[1] - t[1]) * R[1, 2] + (x[2] - t[2]) * R[2, 2]
    if kind == KIND_BOX:
        return _pt_box(lx, ly, lz, par[0], par[1], par[2])
    return _pt_cyl(lx, ly, lz, par[0], par[1])


@_jit
def _core_segment(kind: int, p0: Array, p1: Array, R: Array, t: Array, par: Array, tol: float) -> float:
    """min over the segment [p0, p1] (world) of sd of the obstacle's core."""
    if kind == KIND_SEGMENT:
        half = par[1]
        b0 = np.empty(3)
        b1 = np.empty(3)
        for i in range(3):
            b0[i] = t[i] - R[i, 2] * half
            b1[i] = t[i] + R[i, 2] * half
        return _seg_seg(p0, p1, b0, b1)
    lp = np.empty(3)
    ld = np.empty(3)
    for i in range(3):
        lp[i] = (p0[0] - t[0]) * R[0, i] + (p0[1] - t[1]) * R[1, i] + (p0[2] - t[2]) * R[2, i]
        ld[i] = (p1[0] - p0[0]) * R[0, i] + (p1[1] - p0[1]) * R[1, i] + (p1[2] - p0[2]) * R[2, i]
    if kind == KIND_BOX:
        return _seg_box(lp, ld, par)
    return _seg_cyl(lp, ld, par[0], par[1], tol)


# ------------------------------------------------------------------- array kernels


@_jit
def pair_matrix(P0: Array, P1: Array, rad: Array, kind: Array, oR: Array, ot: Array, opar: Array, orad: Array) -> Array:
    """(S, O) signed distances of every robot swept sphere (P0[s], P1[s], rad[s]) to every obstacle."""
    S, O = P0.shape[0], kind.shape[0]
    out = np.empty((S, O))
    for s in range(S):
        for o in range(O):
            out[s, o] = _core_segment(kind[o], P0[s], P1[s], oR[o], ot[o], opar[o], CYLINDER_TOLERANCE) - rad[s] - orad[o]
    return out


@_jit
def body_minima(
    P0: Array, P1: Array, rad: Array, body: Array, n_bodies: int,
    kind: Array, oR: Array, ot: Array, opar: Array, orad: Array,
    pa: Array, pb: Array, pbody: Array, prune: bool,
) -> Array:
    """Per body, the smallest signed distance over its obstacle pairs and self pairs (inf if none).

    Rows of P0, P1, rad beyond ``len(body)`` are fixed (base) shapes, met by self pairs
    only. Self pair i is the segment pair (pa[i], pb[i]), counted for body pbody[i]. With
    ``prune``, an obstacle pair is computed exactly only when its cheap lower bound
    sd(midpoint) − r − ρ − |p1 − p0|/2 is below the body's best upper bound so far,
    sd(midpoint) − r − ρ over its pairs; the minimum is the same.
    """
    S, O = body.shape[0], kind.shape[0]
    best = np.full(n_bodies, np.inf)
    if O:
        lb = np.empty((S, O))
        mid = np.empty(3)
        for s in range(S):
            b = body[s]
            half = 0.0
            for i in range(3):
                mid[i] = 0.5 * (P0[s, i] + P1[s, i])
                half += (P1[s, i] - P0[s, i]) ** 2
            half = 0.5 * math.sqrt(half)
            for o in range(O):
                ub = _core_point(kind[o], mid, oR[o], ot[o], opar[o]) - rad[s] - orad[o]
                lb[s, o] = ub - half
                if ub < best[b]:
                    best[b] = ub
        for s in range(S):
            b = body[s]
            for o in range(O):
                if prune and lb[s, o] >= best[b]:
                    continue
                d = _core_segment(kind[o], P0[s], P1[s], oR[o], ot[o], opar[o], CYLINDER_TOLERANCE) - rad[s] - orad[o]
                if d < best[b]:
                    best[b] = d
    for i in range(pa.shape[0]):
        a, c = pa[i], pb[i]
        d = _seg_seg(P0[a], P1[a], P0[c], P1[c]) - rad[a] - rad[c]
        if d < best[pbody[i]]:
            best[pbody[i]] = d
    return best


@_jit
def segment_box(p0: Array, p1: Array, h: Array) -> Array:
    """(N,) min over each segment [p0, p1] (N, 3) of the signed distance to the box |x_i| <= h_i (N, 3), box frame."""
    n = p0.shape[0]
    out = np.empty(n)
    for k in range(n):
        out[k] = _seg_box(p0[k], p1[k] - p0[k], h[k])
    return out


@_jit
def segment_cylinder(p0: Array, p1: Array, r: Array, hz: Array) -> Array:
    """(N,) certified lower bounds on min over each segment of the signed distance to the
    cylinder of radius r, half height hz, axis z (cylinder frame)."""
    n = p0.shape[0]
    out = np.empty(n)
    for k in range(n):
        out[k] = _seg_cyl(p0[k], p1[k] - p0[k], r[k], hz[k], CYLINDER_TOLERANCE)
    return out


@_jit
def segment_segment(a0: Array, a1: Array, b0: Array, b1: Array) -> Array:
    """(N,) distances between the segments [a0, a1] and [b0, b1] (each (N, 3))."""
    n = a0.shape[0]
    out = np.empty(n)
    for k in range(n):
        out[k] = _seg_seg(a0[k], a1[k], b0[k], b1[k])
    return out
