"""What the arm executes for a command: the cell's execution model (``[execution]``).

A step answered at the cell controller's time t is executed like this (latencies from
the cell): q was read at t − L_q, the image captured at t − L_f; the new command takes
effect at t_e = t + L_c and the previous one is in force until then. From t_e the inner
loop tracks, for one period dt, a reference from the arm's state (p_0, v_0) to
q_ref = q_e + dt·q̇ (q_e: the measured q extrapolated to t_e with the command in force)
arriving with velocity q̇. If no new command has taken effect by ``valid_until`` = t_e + dt
the cell controller brakes; stop answers while it brakes (or holds) continue that brake.

``quintic-pid``: the reference is the quintic with zero acceleration at both ends. With
p_1 = p_0 + v_1·T it is exactly

    r(t) = p_0 + v_1·t + (v_0 − v_1)·T·h(t/T),     h(τ) = τ − 6τ³ + 8τ⁴ − 3τ⁵,

so, with the constants of h on [0, 1] (computed below from the polynomial):

- position: |r(t) − (p_0 + v_1·t)| <= H_POS·T·|v_0 − v_1|, H_POS = max|h| = 16/81;
- velocity: ṙ = v_1 + (v_0 − v_1)·h'(τ) with h' ∈ [H_VEL_MIN, 1], H_VEL_MIN = −0.512, so
  |ṙ| <= max(|v_0|, |v_1 + 0.512·(v_1 − v_0)|): the overshoot a velocity change costs;
- acceleration: |r̈| <= H_ACC·|v_0 − v_1| / T, H_ACC = max|h''| = 3.940.

A brake from velocity v_0 is ṙ = v_0·(1 − s(σ)), s = 10σ³ − 15σ⁴ + 6σ⁵, σ = t / T_b, with
T_b = BRAKE_S1·max_j |v_0,j| / b_j (BRAKE_S1 = max s' = 1.875, so |r̈_j| <= b_j); it
travels v_0·T_b / 2. The brake's peak deceleration is b = (1 − velocity_margin)·a, leaving
the PID the same share of the acceleration limit a as it has of the velocity limit.

``ExecutionModel.budget`` bounds the next command so the reference stays within the
velocity limits less ``velocity_margin`` (kept for the PID's velocity error) and within
the acceleration limits; ``Nominal`` is the commanded motion over time (lines, brakes),
from which the certificate's polyline and the extrapolation are read.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numba
import numpy as np

from planner.cell import Cell, ExecutionSpec
from planner.transforms import Array

_h = np.polynomial.Polynomial([0.0, 1.0, 0.0, -6.0, 8.0, -3.0])


def _extreme(p: np.polynomial.Polynomial, kind: str) -> float:
    d = p.deriv()
    cands = [0.0, 1.0] + [float(r.real) for r in d.roots() if abs(r.imag) < 1e-12 and 0.0 <= r.real <= 1.0]
    vals = np.array([p(x) for x in cands])
    return float(np.max(np.abs(vals))) if kind == "abs" else float(np.min(vals))


H_POS = _extreme(_h, "abs")  # 16/81
H_VEL_MIN = _extreme(_h.deriv(), "min")  # −0.512
H_ACC = _extreme(_h.deriv(2), "abs")  # 3.940
BRAKE_S1 = 1.875
STOP_SHARE = 0.75  # share of the budget's velocity change per period that ExecutionModel.stoppable plans to brake with


def brake_time(v0: Array, accel: Array) -> float:
    """T_b of a brake from v0 whose peak deceleration per joint is ``accel``."""
    v0 = np.asarray(v0)
    return float(BRAKE_S1 * (np.abs(v0) / accel).max()) if v0.any() else 0.0


def brake_accel(accel: Array, velocity_margin: float) -> Array:
    """Peak deceleration of the cell's brake: (1 − velocity_margin)·a."""
    return (1.0 - velocity_margin) * np.asarray(accel, dtype=float)


def brake_fraction(sigma: Array | float) -> tuple[Array, Array]:
    """(∫_0^σ (1 − s), 1 − s(σ)) for σ in [0, 1]: the brake's travelled share of v0·T_b and its velocity share."""
    if type(sigma) is float:  # one σ: np.clip's numbers (NaN and −0 kept) without its per-call cost
        s = 0.0 if sigma < 0.0 else 1.0 if sigma > 1.0 else sigma
    else:
        s = np.clip(sigma, 0.0, 1.0)
    return s - (2.5 * s**4 - 3.0 * s**5 + s**6), 1.0 - (10.0 * s**3 - 15.0 * s**4 + 6.0 * s**5)


@dataclass
class _Piece:
    kind: str  # "line" (constant velocity from t0), "brake" (from t0 over T), "hold"
    t0: float
    q0: Array
    v0: Array
    T: float = 0.0

    def at(self, t: float) -> tuple[Array, Array]:
        tau = t - self.t0
        if self.kind == "line":
            return self.q0 + tau * self.v0, self.v0
        if self.kind == "brake" and self.T > 0:
            p, v = brake_fraction(tau / self.T)
            return self.q0 + self.v0 * self.T * p, self.v0 * v
        return self.q0, np.zeros_like(self.q0)


#: ``Nominal.state`` results kept at most (a step asks for a few times; a session that keeps
#: stopping changes no piece, so without a bound every step would add two)
_STATES_KEPT = 16


@dataclass
class Nominal:
    """The commanded motion as the cell executes it, relative to the measured q.

    Pieces in time: a moving answer adds a line from t_e (velocity q̇ until valid_until)
    followed by a brake; a stop answer adds a brake from t_e unless a brake (or the hold
    after it) is already in force, which then continues. Positions are nominal
    (the reference's straight part); the controller reads differences, measured q plus
    the nominal displacement since the joints were read.
    """

    accel: Array
    pieces: list[_Piece] = field(default_factory=list)
    keep: int = 24
    _states: dict[float, tuple[Array, Array] | None] = field(default_factory=dict, init=False, repr=False, compare=False)  # ``state`` by t, while the pieces stay

    def reset(self) -> None:
        self.pieces.clear()
        self._states.clear()

    def _piece(self, t: float) -> _Piece | None:
        for p in reversed(self.pieces):
            if p.t0 <= t + 1e-12:
                return p
        return None

    def state(self, t: float) -> tuple[Array, Array] | None:
        """(position, velocity) at t, None before the first piece; kept until the pieces change
        (a step asks for the same few times again and again). The arrays are not to be written to."""
        s = self._states.get(t, False)
        if s is False:
            if len(self._states) >= _STATES_KEPT:  # a run of stops changes no piece: the times asked keep coming
                self._states.clear()
            p = self._piece(t)
            s = self._states[t] = None if p is None else p.at(t)
        return s

    def displacement(self, t0: float, t1: float, dof: int) -> Array:
        a, b = self.state(t0), self.state(t1)
        if a is None or b is None:
            return np.zeros(dof)
        return b[0] - a[0]

    def velocity(self, t: float, dof: int) -> Array:
        s = self.state(t)
        return np.zeros(dof) if s is None else s[1]

    def corners(self, t0: float, t1: float) -> list[float]:
        """Times in (t0, t1) where the nominal motion changes piece."""
        return [p.t0 for p in self.pieces if t0 < p.t0 < t1]

    def move(self, t_e: float, q_e: Array, qdot: Array, dt: float) -> None:
        self._cut(t_e)
        self.pieces.append(_Piece("line", t_e, q_e.copy(), qdot.copy()))
        self._states.clear()
        self._brake(t_e + dt)

    def stop(self, t_e: float) -> None:
        """A stop taking effect at t_e brakes from the motion in force; if that is already a
        brake (or the hold after one) it continues, as the cell controller does."""
        p = self._piece(t_e)
        if p is not None and p.kind in ("brake", "hold"):
            return
        self._brake(t_e)

    def _brake(self, t: float) -> None:
        s = self.state(t)
        self._cut(t)
        if s is None:
            return
        q, v = s
        T = brake_time(v, self.accel)
        self.pieces.append(_Piece("brake", t, q, v.copy(), T) if T > 0 else _Piece("hold", t, q, np.zeros_like(v)))
        self.pieces.append(_Piece("hold", t + T, q + v * T / 2.0, np.zeros_like(v)))
        self._states.clear()

    def _cut(self, t: float) -> None:
        self.pieces = [p for p in self.pieces if p.t0 < t - 1e-12][-self.keep :]
        self._states.clear()


@dataclass
class ExecutionModel:
    """The cell's ``[execution]`` as numbers per joint, for the MPC period ``dt``."""

    dt: float
    q_latency: float
    feature_latency: float
    command_latency: float
    pid: bool
    tolerance: Array  # (dof,) rad
    q_noise: float
    accel: Array  # (dof,) rad/s²
    velocity_limit: Array  # (dof,) rad/s
    velocity_margin: float

    @classmethod
    def from_cell(cls, cell: Cell, velocity_limit: Array, dt: float) -> ExecutionModel:
        return cls.from_spec(cell.execution, velocity_limit, dt)

    @classmethod
    def from_spec(cls, ex: ExecutionSpec, velocity_limit: Array, dt: float) -> ExecutionModel:
        dof = len(velocity_limit)
        return cls(
            float(dt), ex.q_latency_s, ex.feature_latency_s, ex.command_latency_s, ex.inner_loop == "quintic-pid",
            ex.tolerance(dof), ex.q_noise_rad, ex.accel(dof), np.asarray(velocity_limit, dtype=float), ex.velocity_margin,
        )

    @property
    def lead(self) -> float:
        """From reading q to the command taking effect: L_q + L_c."""
        return self.q_latency + self.command_latency

    def budget(self, qp: Array) -> tuple[Array, Array]:
        """Bounds (lo, hi) on the next command q̇ given the velocity in force qp, so that the
        executed reference keeps |ṙ| <= (1 − margin)·limit and |r̈| <= (1 − margin)·a.

        From the module docstring: |v_1 + κ·(v_1 − v_0)| <= v with κ = −H_VEL_MIN, i.e.
        (−v + κ·qp)/(1 + κ) <= v_1 <= (v + κ·qp)/(1 + κ), and |v_1 − qp| <= (1 − margin)·a·dt / H_ACC.
        qp itself is inside whenever |qp| <= v, so the bounds are never empty then."""
        v, nv, dv = self._consts()[:3]
        if not self.pid:
            return -v, v
        return _budget(np.asarray(qp, dtype=float), v, nv, dv, -H_VEL_MIN)

    def _consts(self) -> tuple[Array, Array, Array, Array, Array]:
        """What ``budget``, ``stoppable`` and the brake compute from the fields alone:
        (v, −v, the largest velocity change dv, the stopping step δ, the brake's deceleration),
        kept while the fields they come from are the same objects."""
        key = (self.velocity_limit, self.accel, self.velocity_margin, self.dt)
        cached = self.__dict__.get("_const_cache")
        if cached is not None and all(a is b for a, b in zip(cached[0], key)):
            return cached[1]
        v = (1.0 - self.velocity_margin) * self.velocity_limit
        dv = (1.0 - self.velocity_margin) * self.accel * self.dt / H_ACC
        delta = STOP_SHARE * (1.0 - self.velocity_margin) * self.accel * self.dt / H_ACC
        consts = (v, -v, dv, delta, brake_accel(self.accel, self.velocity_margin))
        self.__dict__["_const_cache"] = (key, consts)
        self.__dict__.pop("_ramp_cache", None)
        return consts

    def _ramp(self, H: int) -> tuple[Array, Array]:
        """``stoppable``'s (ramp δ·(H·k + k(k−1)/2), H + k) over k = 0, 1, …, (K, 1), for horizon H."""
        delta = self._consts()[3]
        cached = self.__dict__.get("_ramp_cache")
        if cached is not None and cached[0] == H and cached[1] is delta:
            return cached[2]
        k = np.arange(int(np.ceil(np.max(self.velocity_limit / delta))) + 2, dtype=float)[:, None]
        ramp = (delta * (H * k + k * (k - 1.0) / 2.0), H + k)
        self.__dict__["_ramp_cache"] = (H, delta, ramp)
        return ramp

    def stoppable(self, q: Array, lo_q: Array, hi_q: Array, lo: Array, hi: Array, horizon: int) -> tuple[Array, Array]:
        """The command bounds (lo, hi) tightened so that, from q, the arm can keep a
        ``horizon``-step constant-input prediction inside [lo_q, hi_q] at every later period
        while it lowers its command by δ = STOP_SHARE·(1 − margin)·a·dt / H_ACC per period
        (a share of the budget's largest change, so every later budget allows it).

        A period's reference travels exactly dt·v_1 (h(1) = 0). Toward a bound at distance d,
        commands v, v − δ, v − 2δ, … are at distance d_k = d − dt·(k·v − δ·k(k−1)/2) before
        the k-th, and the MPC's constraint at that period, H·dt·(v − kδ) <= d_k, reads
        v <= g_k(d) = (d/dt + δ·(H·k + k(k−1)/2)) / (H + k); for k past the stop (v − kδ < 0)
        it holds by itself. So v <= B(d) = min_k g_k(d) (k = 0 is the horizon constraint
        itself) makes the whole sequence feasible, and after the command v the sequence's
        tail shows B(d − dt·v) >= v − δ: the bound is recursively feasible, and the
        arm never has to leave the bounds to brake, however short the horizon (a cell at
        100 Hz with Np = 5 sees 0.04 s, less than a brake). A narrower box than the
        budget's is never asked for (the bounds are clipped into [lo, hi]). Without the PID
        loop (``ideal``) any command can stop at once: (lo, hi) unchanged."""
        if not self.pid:
            return lo, hi
        ramp, Hk = self._ramp(max(int(horizon), 1))
        f = lambda x: np.asarray(x, dtype=float)  # noqa: E731
        return _stoppable(f(q), f(lo_q), f(hi_q), f(lo), f(hi), ramp, Hk, float(self.dt))

    def shape(self, qdot: Array, qp: Array, budget: tuple[Array, Array] | None = None) -> tuple[Array, float]:
        """The command within ``budget`` (``budget(qp)`` unless given): qp + s·(q̇ − qp) with the
        largest s in [0, 1] (a blend from the velocity in force, so the direction changes
        smoothly), and s."""
        lo, hi = self.budget(qp) if budget is None else budget
        return _shape(np.asarray(qdot, dtype=float), np.asarray(qp, dtype=float), lo, hi)

    def inflation(self, qp: Array, qdot: Array) -> Array:
        """Per-joint half-width added around the nominal polyline: encoder error, tracking
        tolerance and the quintic's blend from qp to q̇ (H_POS·dt·|qp − q̇|)."""
        w = self.q_noise + self.tolerance
        if self.pid:
            w = w + H_POS * self.dt * np.abs(qp - qdot)
        return w

    @property
    def brake_accel(self) -> Array:
        return self._consts()[4]

    def brake_travel(self, v: Array) -> Array:
        """Nominal displacement of a brake from v: v·T_b / 2 (``brake_time``)."""
        v = np.asarray(v, dtype=float)
        accel = self.brake_accel
        if v.ndim != 1 or accel.shape != v.shape:
            return v * brake_time(v, accel) / 2.0
        return _brake_travel(v, accel, BRAKE_S1)


# Compiled forms of the per-joint arithmetic above: the same operations in the same order
# on each joint (numpy's elementwise maximum, minimum and clip, NaN propagating), so the
# results are numpy's bit for bit, without its per-call overhead on 6-vectors.


@numba.njit(cache=True, inline="always")
def _mx(a: float, b: float) -> float:
    return a if (a >= b or a != a) else b


@numba.njit(cache=True, inline="always")
def _mn(a: float, b: float) -> float:
    return a if (a <= b or a != a) else b


@numba.njit(cache=True, inline="always")
def _clip1(x: float, lo: float, hi: float) -> float:
    m = lo if x < lo else x
    return hi if m > hi else m


@numba.njit(cache=True, nogil=True)
def _brake_travel(v: Array, accel: Array, s1: float) -> Array:
    """``ExecutionModel.brake_travel`` of one velocity: T = s1·max_j |v_j| / a_j (NaN
    propagating, as numpy's max) if any v_j is nonzero, else 0; v·T / 2."""
    n = v.shape[0]
    moving = False
    m = 0.0
    for j in range(n):
        if v[j] != 0.0:
            moving = True
        x = abs(v[j]) / accel[j]
        if j == 0 or (m == m and (x > m or x != x)):
            m = x
    T = s1 * m if moving else 0.0
    out = np.empty(n)
    for j in range(n):
        out[j] = v[j] * T / 2.0
    return out


@numba.njit(cache=True, nogil=True)
def _budget(qp: Array, v: Array, nv: Array, dv: Array, k: float) -> tuple[Array, Array]:
    """``ExecutionModel.budget`` (pid): lo = max(max(−v, (−v + κ·qp)/(1 + κ)), qp − dv),
    hi = min(min(v, (v + κ·qp)/(1 + κ)), qp + dv), qp clipped to [−v, v]."""
    n = qp.shape[0]
    lo = np.empty(n)
    hi = np.empty(n)
    for j in range(n):
        x = _clip1(qp[j], nv[j], v[j])
        lo[j] = _mx(_mx(nv[j], (nv[j] + k * x) / (1.0 + k)), x - dv[j])
        hi[j] = _mn(_mn(v[j], (v[j] + k * x) / (1.0 + k)), x + dv[j])
    return lo, hi


@numba.njit(cache=True, nogil=True)
def _shape(qdot: Array, qp: Array, lo: Array, hi: Array) -> tuple[Array, float]:
    """``ExecutionModel.shape`` within the budget [lo, hi]: base = clip(qp), d = q̇ − base,
    s = clip(min(min_{d_j > 0} (hi_j − base_j)/d_j, min_{d_j < 0} (lo_j − base_j)/d_j, 1), 0, 1)."""
    n = qp.shape[0]
    base = np.empty(n)
    d = np.empty(n)
    s_hi = np.inf
    s_lo = np.inf
    for j in range(n):
        base[j] = _clip1(qp[j], lo[j], hi[j])
        d[j] = qdot[j] - base[j]
    for j in range(n):
        x = (hi[j] - base[j]) / d[j] if d[j] > 0 else np.inf
        s_hi = x if (x < s_hi or x != x) else s_hi
        y = (lo[j] - base[j]) / d[j] if d[j] < 0 else np.inf
        s_lo = y if (y < s_lo or y != y) else s_lo
    s = s_hi
    if s_lo < s:
        s = s_lo
    if 1.0 < s:
        s = 1.0
    s = 0.0 if s < 0.0 else s
    s = 1.0 if s > 1.0 else s
    out = np.empty(n)
    for j in range(n):
        out[j] = base[j] + s * d[j]
    return out, s


@numba.njit(cache=True, nogil=True)
def _stoppable(q: Array, lo_q: Array, hi_q: Array, lo: Array, hi: Array, ramp: Array, Hk: Array, dt: float) -> tuple[Array, Array]:
    """``ExecutionModel.stoppable`` (pid): B(d) = min_k (max(d, 0)/dt + ramp_k)/(H + k) toward
    each bound, the command bounds clipped by it into [lo, hi]."""
    n = q.shape[0]
    out_lo = np.empty(n)
    out_hi = np.empty(n)
    for j in range(n):
        a = _mx(q[j] - lo_q[j], 0.0) / dt
        b = _mx(hi_q[j] - q[j], 0.0) / dt
        v_lo = np.inf
        v_hi = np.inf
        for k in range(ramp.shape[0]):
            x = (a + ramp[k, j]) / Hk[k, 0]
            v_lo = x if (x < v_lo or x != x) else v_lo
            y = (b + ramp[k, j]) / Hk[k, 0]
            v_hi = y if (y < v_hi or y != y) else v_hi
        out_lo[j] = _mn(_mx(lo[j], -v_lo), hi[j])
        out_hi[j] = _mx(_mn(hi[j], v_hi), lo[j])
    return out_lo, out_hi
