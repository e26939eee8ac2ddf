"""Model-predictive image-based visual servoing (paper Sections II-C and III, eq. 9-12).

Decision variables: joint velocities over the control horizon, u = (q̇_0, …, q̇_{Nc−1}),
held after Nc. Prediction (eq. 9): q_i = q_0 + dt·Σ_{k<i} q̇_k, i = 1..H, H = Np − 1.
Error (eq. 10-11, sign as in docs/paper.md): ε_i = P(q_i) − p* + d with d = p_measured − P(q_0),
so the corrected prediction equals the measurement at i = 0. Cost (eq. 12):

    C(u) = ½ Σ_{i=1..H} ( ε_iᵀ Q ε_i + q̇_{i−1}ᵀ W q̇_{i−1} )

with q̇_{i−1} = u_{min(i−1, Nc−1)} the velocity that moves the prediction from step i−1 to
step i: each predicted step's velocity is weighted once (the paper writes the velocity
term with the same index as the error it drives; for Nc = 1 every reading gives H·W).

over the tracked features only (lost ones drop out of the cost). The field of view also
constrains an untracked feature whose model error the caller still knows (``held``: the
last measured one): its prediction is P(q_i) + that error, so a feature that is
momentarily not measured (dropout) cannot be driven out of the image. Constraints
are pieces (``controller.constraints``): joint limits, velocity limits, field of view,
and the certified region.

Solvers:
- ``sqp`` (default): Gauss-Newton SQP. Each iteration linearises P through the analytic
  image Jacobian ∂P/∂q (robot Jacobian ∘ camera twist ∘ interaction matrix) and solves
  the QP  min ½ δᵀ(Σ GᵢᵀQGᵢ + W)δ + gᵀδ  under the pieces' rows with DAQP, then a
  backtracking line search on the ℓ1 merit cost + μ·(field-of-view excess).
- ``slsqp``: scipy's SLSQP on the same cost, gradient and constraints (the baseline);
  ``gradients="fd"`` makes it use finite differences instead of the analytic gradients.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import daqp
import numba
import numpy as np

from controller.constraints import Constraint, FieldOfView, Iterate, JointLimits, RegionLimits, VelocityLimits
from controller.image_model import ImageEval
from controller.task import ServoTask
from planner.cell import MpcSpec
from planner.transforms import Array

_SPEC = MpcSpec()
CELL_FIELDS = ("Np", "Nc", "dt", "Q", "W", "fov_margin_px", "solver", "max_iter")  # the cell's [mpc] values the solver takes


@dataclass(frozen=True)
class MpcSettings:
    """The solver's settings: the cell's ``[mpc]`` (``planner.cell.MpcSpec``, which holds the
    defaults and the bounds) plus solver internals a cell does not set."""

    Np: int = _SPEC.Np
    Nc: int = _SPEC.Nc
    dt: float = _SPEC.dt
    Q: float = _SPEC.Q
    W: float = _SPEC.W
    fov_margin_px: float = _SPEC.fov_margin_px
    solver: str = _SPEC.solver  # "sqp" or "slsqp"
    gradients: str = "analytic"  # or "fd" (slsqp only)
    max_iter: int = _SPEC.max_iter
    tol: float = 1e-5  # rad/s: stop when the step is smaller
    rel_tol: float = 1e-7  # or when the merit improves by less than this fraction
    merit_weight: float = 1e4

    @classmethod
    def from_task(cls, task: ServoTask, **overrides: object) -> MpcSettings:
        """The cell's ``[mpc]`` (``CELL_FIELDS``), then ``overrides``."""
        m = task.cell.mpc
        return replace(cls(**{k: getattr(m, k) for k in CELL_FIELDS}), **overrides)  # type: ignore[arg-type]


@dataclass(kw_only=True)
class MpcResult:
    u: Array
    qdot: Array  # first input, the command
    status: str  # "ok", "max_iter", "infeasible", "no_features"
    iterations: int
    cost: float
    q_pred: Array  # (H + 1, dof), q_0 first
    uv_pred: Array  # (H + 1, n, 2) corrected predicted features, measurement first
    depth_pred: Array  # (H + 1, n)
    active: list[str] = field(default_factory=list)
    fov_excess_px: float = 0.0
    solve_ms: float = 0.0
    disturbance: Array | None = None  # d = measured − P(q_0), (n, 2); untracked: the held error, else 0


class Mpc:
    def __init__(self, task: ServoTask, settings: MpcSettings | None = None) -> None:
        self.task = task
        self.s = settings or MpcSettings.from_task(task)
        s = self.s
        dof = task.robot.dof
        self.dof = dof
        self.H = max(1, s.Np - 1)
        self.nu = dof * s.Nc
        B = np.zeros((self.H, dof, self.nu))
        for i in range(1, self.H + 1):
            for k in range(i):
                blk = min(k, s.Nc - 1)
                B[i - 1, :, blk * dof : (blk + 1) * dof] += s.dt * np.eye(dof)
        self.B = B
        # eq. 12 weights the velocity of each predicted step i = 1..H once: step i runs
        # u_{min(i-1, Nc-1)}, so u_k (k < Nc-1) counts once and the held u_{Nc-1} H-Nc+1 times
        # (with Nc = Np the last input drives no predicted step; weight 1 keeps it at 0)
        reps = np.ones(s.Nc)
        reps[-1] = max(self.H - s.Nc + 1, 1)
        self.w_diag = np.repeat(s.W * reps, dof)
        self._w_mat = np.diag(self.w_diag)
        self.joint = JointLimits(task.robot.lower, task.robot.upper, s.Nc)
        self.velocity = VelocityLimits(task.robot.velocity_limit, s.Nc)

    # ------------------------------------------------------------------ model
    def iterate(self, u: Array, q0: Array, d: Array, tracked: Array, seen: Array | None = None) -> Iterate:
        q = q0 + self.B @ u
        ev = self.task.model.evaluate_batch(q)
        duv = ev.jacobian @ self.B
        return Iterate(u, q0, q, self.B, ev.uv + d, duv, ev.depths, tracked, seen)

    def cost(self, it: Iterate, desired: Array) -> float:
        e = it.uv - desired if it.tracked.all() else (it.uv - desired)[:, it.tracked]
        return 0.5 * (self.s.Q * float((e * e).sum()) + float(self.w_diag @ (it.u * it.u)))

    def _cost_of(self, it: Iterate, desired: Array) -> float:
        """``cost``, the value ``_merit`` last computed when it was for this very iterate and goal."""
        last = getattr(self, "_last_cost", None)
        if last is not None and last[0] is it and last[1] is desired:
            return last[2]
        return self.cost(it, desired)

    def gradient(self, it: Iterate, desired: Array) -> Array:
        keep = np.repeat(it.tracked, 2)
        e = (it.uv - desired).reshape(self.H, -1)[:, keep]
        G = it.duv[:, keep, :]
        return self.s.Q * np.einsum("hr,hrn->n", e, G) + self.w_diag * it.u

    # ----------------------------------------------------------------- solve
    def solve(
        self,
        q0: Array,
        measured: Array,
        region: tuple[Array, Array] | None = None,
        desired: Array | None = None,
        warm: Array | None = None,
        extra: list[Constraint] | None = None,
        held: Array | None = None,
        fov_current: Array | None = None,
        at_q0: ImageEval | None = None,
    ) -> MpcResult:
        """Optimise the inputs from q0 given the measured features (NaN rows: not tracked).

        ``held`` (n, 2): for untracked features, their last known model error (NaN rows:
        unknown); those with one are kept in the field of view like tracked ones.
        ``fov_current`` (n, 2): where the field of view relaxes to for a feature already
        inside the margin (``FieldOfView``); default: the measurement (tracked features).
        ``at_q0``: the image model already evaluated at q0 (one row), when the caller has it."""
        t0 = time.perf_counter()
        task = self.task
        q0 = np.asarray(q0, dtype=float)
        measured = np.asarray(measured, dtype=float)
        desired = task.desired if desired is None else desired
        tracked = np.isfinite(measured).all(axis=1)
        ev0 = task.model.evaluate_batch(q0[None]) if at_q0 is None else at_q0
        d = np.where(tracked[:, None], measured - ev0.uv[0], 0.0)
        seen = None
        if held is not None:
            known = ~tracked & np.isfinite(held).all(axis=1)
            if known.any():
                d = np.where(known[:, None], held, d)
                seen = tracked | known
        first = (ev0.uv[0] + d, ev0.depths[0])  # the corrected prediction at i = 0: the measurement
        current = np.where(tracked[:, None], measured, np.nan) if fov_current is None else np.asarray(fov_current, dtype=float)
        pieces: list[Constraint] = [self.joint, self.velocity, FieldOfView(task.camera.bounds, self.s.fov_margin_px, current)]
        if region is not None:
            pieces.append(RegionLimits(region[0], region[1], self.s.Nc))
        pieces += extra or []
        u = np.zeros(self.nu) if warm is None else np.array(warm, dtype=float)
        if not tracked.any():
            it = self.iterate(np.zeros(self.nu), q0, d, tracked, seen)
            return self._result(it, desired, first, d, "no_features", 0, t0)
        lin = self._linear_iterate(q0, tracked)
        found = [p.bounds(lin) for p in pieces]  # the simple bounds depend on q0 only: fixed over the solve
        lb, ub = self._bounds(pieces, lin, found)
        if (lb > ub + 1e-12).any():
            it = self.iterate(np.zeros(self.nu), q0, d, tracked, seen)
            return self._result(it, desired, first, d, "infeasible", 0, t0, active=[p.name for p in pieces])
        u = np.clip(u, lb, ub)
        solve = self._solve_slsqp if self.s.solver == "slsqp" else self._solve_sqp
        it, status, n_iter = solve(u, q0, d, tracked, desired, pieces, lb, ub, seen)
        return self._result(it, desired, first, d, status, n_iter, t0, pieces=pieces, found=found, bounds=(lb, ub))

    def _linear_iterate(self, q0: Array, tracked: Array) -> Iterate:
        """The prediction at u = 0 without the image model: enough for the linear pieces' bounds."""
        if not hasattr(self, "_no_image"):
            self._no_image = (np.zeros((self.H, 0, 2)), np.zeros((self.H, 0, self.nu)), np.zeros((self.H, 0)))
        uv, duv, depth = self._no_image
        return Iterate(np.zeros(self.nu), q0, q0[None].repeat(self.H, axis=0), self.B, uv, duv, depth, tracked)

    def _bounds(self, pieces: list[Constraint], it: Iterate, found: list | None = None) -> tuple[Array, Array]:
        """The intersection of the pieces' simple bounds (``found``: their ``bounds(it)``, if already asked)."""
        lb = ub = None
        for b in found if found is not None else (p.bounds(it) for p in pieces):
            if b is None:
                continue
            if lb is None:  # max(−inf, x) = x, min(inf, x) = x, NaN included
                lo, hi = np.asarray(b[0], dtype=float), np.asarray(b[1], dtype=float)
                if lo.shape == hi.shape == (self.nu,):
                    lb, ub = lo.copy(), hi.copy()
                    continue
                lb, ub = np.full(self.nu, -np.inf), np.full(self.nu, np.inf)
            lb, ub = np.maximum(lb, b[0]), np.minimum(ub, b[1])
        if lb is None:
            return np.full(self.nu, -np.inf), np.full(self.nu, np.inf)
        return lb, ub

    def _piece_rows(self, pieces: list[Constraint], it: Iterate) -> list:
        """Every piece's ``rows(it)``; kept for the last iterate asked (the SQP asks for the
        accepted trial's rows again in its next iteration, and ``_result`` at the end)."""
        last = getattr(self, "_last_rows", None)
        if last is not None and last[0] is it and last[1] is pieces:
            return last[2]
        rows = [p.rows(it) for p in pieces]
        self._last_rows = (it, pieces, rows)
        return rows

    def _rows(self, pieces: list[Constraint], it: Iterate) -> tuple[Array, Array, Array, list[tuple[str, int]]]:
        A, lo, hi, owners = [], [], [], []
        for p, r in zip(pieces, self._piece_rows(pieces, it)):
            if r is not None and len(r[0]):
                A.append(r[0])
                lo.append(r[1])
                hi.append(r[2])
                owners.append((p.name, len(r[0])))
        if not A:
            return np.zeros((0, self.nu)), np.zeros(0), np.zeros(0), owners
        if len(A) == 1:
            return A[0], lo[0], hi[0], owners
        return np.vstack(A), np.concatenate(lo), np.concatenate(hi), owners

    def _merit(self, it: Iterate, desired: Array, pieces: list[Constraint]) -> float:
        _, lo, hi, _ = self._rows(pieces, it)
        if not len(lo) or (lo.ndim == 1 and hi.shape == lo.shape and not _exceeds(lo, hi)):
            excess = 0.0  # every term max(·, 0) is ±0: the sum adds ±0 to the cost, which is >= +0
        else:
            excess = float(np.maximum(lo, 0.0).sum() + np.maximum(-hi, 0.0).sum())
        cost = self.cost(it, desired)
        self._last_cost = (it, desired, cost)  # ``_result`` asks for the accepted iterate's again
        return cost + self.s.merit_weight * excess

    def _solve_sqp(self, u, q0, d, tracked, desired, pieces, lb, ub, seen=None) -> tuple[Iterate, str, int]:  # noqa: ANN001
        keep = np.repeat(tracked, 2)
        every = bool(keep.all())  # then the row selections below are the whole arrays
        it = self.iterate(u, q0, d, tracked, seen)
        merit = self._merit(it, desired, pieces)
        status, n_iter, sense = "max_iter", 0, None
        for n_iter in range(1, self.s.max_iter + 1):
            G = (it.duv if every else it.duv[:, keep, :]).reshape(-1, self.nu)  # Σ_i G_iᵀ·G_i = GᵀG over the stacked rows
            e = (it.uv - desired).reshape(self.H, -1)
            e = (e if every else e[:, keep]).reshape(-1)
            Hm = self.s.Q * (G.T @ G) + self._w_mat
            g = self.s.Q * (e @ G) + self.w_diag * u
            A, lo, hi, _ = self._rows(pieces, it)
            blo = np.concatenate([lb - u, lo])
            bhi = np.concatenate([ub - u, hi])
            if sense is None or len(sense) != len(blo):
                sense = np.zeros(len(blo), dtype=np.int32)
            delta, _, flag, _ = daqp.solve(Hm, g, A if len(A) else np.zeros((0, self.nu)), bhi, blo, sense)
            if flag < 0 or not np.isfinite(delta).all():
                if n_iter == 1:
                    return it, "infeasible", n_iter
                status = "ok"
                break
            alpha = 1.0
            while True:
                trial = self.iterate(np.clip(u + alpha * delta, lb, ub), q0, d, tracked, seen)
                m = self._merit(trial, desired, pieces)
                if m <= merit + 1e-12 or alpha < 1e-3:
                    break
                alpha *= 0.5
            step = np.abs(trial.u - u).max()
            gain = merit - m
            u, it, merit = trial.u, trial, m
            if step < self.s.tol or gain <= self.s.rel_tol * abs(merit):
                status = "ok"
                break
        return it, status, n_iter

    def _solve_slsqp(self, u, q0, d, tracked, desired, pieces, lb, ub, seen=None) -> tuple[Iterate, str, int]:  # noqa: ANN001
        cache: dict[bytes, Iterate] = {}

        def at(x: Array) -> Iterate:
            k = x.tobytes()
            if k not in cache:
                cache.clear()
                cache[k] = self.iterate(np.array(x), q0, d, tracked, seen)
            return cache[k]

        def cons(x: Array) -> Array:
            _, lo, hi, _ = self._rows(pieces, at(x))
            return np.concatenate([-lo, hi])

        def cons_jac(x: Array) -> Array:
            A, _, _, _ = self._rows(pieces, at(x))
            return np.vstack([A, -A])

        from scipy.optimize import minimize  # the baseline only: importing it costs the service ~1 s of start-up

        analytic = self.s.gradients == "analytic"
        scale = 1.0 / max(self.cost(at(u), desired), 1.0)  # SLSQP's tolerances are absolute
        res = minimize(
            lambda x: scale * self.cost(at(x), desired),
            u,
            jac=(lambda x: scale * self.gradient(at(x), desired)) if analytic else None,
            bounds=list(zip(lb, ub)),
            constraints=[{"type": "ineq", "fun": cons, "jac": cons_jac if analytic else None}],
            method="SLSQP",
            options={"maxiter": 50, "ftol": 1e-10},
        )
        it = self.iterate(np.clip(res.x, lb, ub), q0, d, tracked, seen)
        status = "ok" if res.success else ("infeasible" if res.status in (4, 5, 6) else "max_iter")
        return it, status, int(res.nit)

    def _result(self, it: Iterate, desired: Array, first: tuple[Array, Array], d: Array, status: str, n_iter: int, t0: float,
                pieces: list[Constraint] | None = None, active: list[str] | None = None, found: list | None = None,
                bounds: tuple[Array, Array] | None = None) -> MpcResult:
        """The answer at the final iterate; ``found``: the pieces' simple bounds (they depend on q0
        only), ``bounds``: their intersection (``_bounds``), if already computed."""
        q_pred = np.concatenate([it.q0[None], it.q])
        uv_pred = np.concatenate([first[0][None], it.uv])
        depth_pred = np.concatenate([first[1][None], it.depth])
        excess = 0.0
        act = list(active or [])
        if pieces is not None:
            for p, r in zip(pieces, self._piece_rows(pieces, it)):
                if isinstance(p, FieldOfView):
                    excess = p.excess(r)
            found = found if found is not None else [p.bounds(it) for p in pieces]
            lb, ub = self._bounds(pieces, it, found) if bounds is None else bounds
            tight = _at_bound(it.u, lb, ub)
            if tight.any():
                for p, b in zip(pieces, found):
                    if b is not None and (tight & _at_bound(it.u, b[0], b[1])).any():
                        act.append(p.name)
            A, lo, hi, owners = self._rows(pieces, it)
            start = 0
            for name, n in owners:
                if (np.minimum(-lo[start : start + n], hi[start : start + n]) < 1e-6).any():
                    act.append(name)
                start += n
        return MpcResult(
            u=it.u.copy(),
            qdot=it.u[: self.dof].copy(),
            status=status,
            iterations=n_iter,
            cost=self._cost_of(it, desired),
            q_pred=q_pred,
            uv_pred=uv_pred,
            depth_pred=depth_pred,
            active=sorted(set(act)),
            fov_excess_px=excess,
            solve_ms=(time.perf_counter() - t0) * 1e3,
            disturbance=d,
        )


def _at_bound(u: Array, lo: Array, hi: Array, tol: float = 1e-9) -> Array:
    """(|u − lo| < tol) | (|u − hi| < tol): where u is at one of the bounds."""
    lo, hi = np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)
    if u.ndim == 1 and lo.shape == u.shape and hi.shape == u.shape:
        return _near(u, lo, hi, tol)
    return (np.abs(u - lo) < tol) | (np.abs(u - hi) < tol)


@numba.njit(cache=True, nogil=True)
def _near(u: Array, lo: Array, hi: Array, tol: float) -> Array:
    """``_at_bound`` for vectors of one length, compiled."""
    out = np.empty(u.shape[0], dtype=np.bool_)
    for i in range(u.shape[0]):
        out[i] = abs(u[i] - lo[i]) < tol or abs(u[i] - hi[i]) < tol
    return out


@numba.njit(cache=True, nogil=True)
def _exceeds(lo: Array, hi: Array) -> bool:
    """Any row violated by the step δ = 0 (lo_i > 0 or hi_i < 0), or NaN in either."""
    for i in range(lo.shape[0]):
        if not (lo[i] <= 0.0 and hi[i] >= 0.0):
            return True
    return False
