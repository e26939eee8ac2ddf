"""One MPC servo step that obeys the safety invariant: what the arm executes is certified
(docs/certificate.md).

Given the measured q and features at the cell controller's time t (``[execution]``:
q read at t − L_q, image captured at t − L_f, the command effective at t_e = t + L_c):

1. extrapolate: q_e = q + the commanded motion in force from t − L_q to t_e (``Nominal``),
   and bring the features forward to q_e with the image model (they were seen at the q
   of t − L_f);
2. recovery: a q past a joint limit by at most ``recovery_limit`` (0.05 rad), or with a
   body inside the margin, gets a certified retreat (status ``recovering``, see
   ``_recover``; it needs no features); farther out: stop ``out_of_limits``. Stop on too
   few features, or when converged. Stops answer the measured q (never clipped) and q̇ = 0;
3. plan: solve the MPC from q_e with the first input inside the execution budget
   (velocity and acceleration the quintic-PID loop can follow) and one the arm can still
   brake from before the joint limits' inset (``ExecutionModel.stoppable``: a horizon of
   Np·dt shorter than the brake cannot see it). If DCC certifies the
   predicted motion (the polyline q_0 → q_1 → … → q_Nc → q_H: the inputs change at
   q_1 … q_Nc and are held after), keep it; otherwise collect certified boxes that contain
   q_e (roadmap boxes, DCC's bisection along the prediction, the box from q_e's clearance),
   choose the one that keeps most of the prediction and solve again inside it. This is
   planning: nothing below rests on it;
4. certify what is executed: the command q̇ (shaped to the budget), q_ref = q_e + dt·q̇,
   and the box cover (``Dcc.certify_polyline``) of the polyline q → q_e → q_ref →
   q_ref + brake travel, inflated per joint by encoder error + tracking tolerance + the
   quintic's blend H_POS·dt·|q̇_in_force − q̇|. That cover holds every configuration the
   arm occupies from now until ``valid_until`` = t_e + dt and while it brakes after it, and
   lies inside the joint limits. If it fails, the command is shortened (λ·q̇, λ = ½, ¼, 0,
   each shaped to the budget) or the step stops with ``not_certified``. The image is
   checked along the executed motion q_e → q_ref → q_ref + brake travel (``_in_view``):
   every feature, tracked or not, stays inside the MPC's field-of-view bounds (image less
   ``fov_margin_px``) or no farther out than it is now, within ``VIEW_TOLERANCE_PX``;
   otherwise shorter commands, else stop ``infeasible``.

Field of view (``_image_state``): each feature's image is estimated as the model's
prediction plus its model error e_j = measured − model, the last measured one when the
feature is not tracked now (dropout: 1 % of the frames in the campaigns), so untracked
features are constrained like tracked ones by the MPC (``Mpc.solve(held=...)``), the
corridor step and the check above. A feature inside the margin band is held to a ceiling
that never moves outward while it stays there: "no worse than now" at every step let the
model's one-step error (its image Jacobian is not the camera's: the target and camera are
known only roughly) walk features out of the image a pixel or two per step. Under the
assumption that the model errs by less than about half the margin over one step, a feature
in view stays in the real image; the campaigns check it against the real camera at 1 kHz.

The cell controller must stop the arm (brake) if no new command has taken effect by
``valid_until``; the brake from the commanded velocity is inside the certified boxes.

Corridor (``planner.corridor``): with a roadmap and a goal configuration the servo plans,
at creation (``plan``, which the service calls) or its first step after ``reset``, a
corridor of certified boxes from q through the roadmap's milestones whose image keeps
every feature in view (``_admissible``) to the goal, unless DCC certifies the straight
segment q → goal (then it servos as without a roadmap). Following it (``_follow``): a
joint-space step towards the corridor point ``lookahead`` [rad] ahead of q's projection
on the corridor's path, inside the furthest corridor box that holds q, certified and
image-checked like every step (stricter: no feature beyond the margin or its ceiling); if
that step cannot be certified or would take a feature into the margin, the MPC solves on the image of that point (the features there plus the
present model error) with the corridor box that holds q as its region. Once the point
ahead is the goal the final image goal takes over. The arm farther than
``leave_tolerance`` from the path, or no progress along it for ``stall_steps``, replans
from q (at most ``max_replans`` times, then the final image goal; after no progress,
through the roadmap before the straight segment). Each step first tries
to skip the next waypoint (``planner.corridor.shortcut``: DCC certifies the straight
segment from q to the waypoint after it, the features stay in view along it and its boxes
are no narrower than those it replaces). Without a planned corridor a stall (the error
stops falling over ``stall_steps``, or the descent is blocked: each of the last
``blocked_steps`` predictions needed a region and the error fell by < 10 %) plans one from
q, the straight segment to the goal included: the after-a-stall corridor.

Grown regions (``planner.grown_regions``, opt-in: ``Regions(..., grown=store)``): the
boxes DCC certifies in step 3 (the pieces of a checked prediction, of the bisection along
it, the box from q_e's clearance) are kept in a bounded store of the cell's scene
certificate, and later steps (of this servo, or of any other sharing the store) look them
up beside the roadmap's: grown boxes whose union covers the predicted polyline certify it
without a distance query (the step keeps the free solution, as when DCC certifies the
polyline), and grown boxes that contain q_e are candidates for the MPC's region. A
box certified once stays certified while the cell does not change; the store's certificate
says which cell. Without a store every step is as before, bit for bit.
"""

from __future__ import annotations

import math
import time
from collections import deque
from typing import Any

import numba
import numpy as np

from controller.constraints import JointLimits, image_bounds
from controller.execution import ExecutionModel, Nominal
from controller.image_model import ImageEval
from controller.mpc import Mpc, MpcResult, MpcSettings
from controller.step import StepResult
from controller.task import ServoTask
from planner.dcc import BoxCover, Dcc
from planner.corridor import Corridor, plan_corridor, shortcut
from planner.regions import Region, Regions
from planner.transforms import Array

NO_PROGRESS = "no progress along the corridor"  # ``plan``'s reason for a replan after a stall on the corridor
VIEW_TOLERANCE_PX = 1.0  # what the MPC's executed command may exceed its field-of-view bounds by (the SQP's linearisation)
_QUARTERS = np.linspace(0.25, 1.0, 4)[:, None]  # where ``_in_view`` checks each segment

def follow_speed(dq: Array, lo: Array, hi: Array, dt: float) -> float:
    """The factor s >= 0 of the follower's command v = s·dq towards its target point dq away:

        s = min(1/dt, min_{j: dq_j > 0, hi_j >= 0} hi_j/dq_j, min_{j: dq_j < 0, lo_j <= 0} lo_j/dq_j),

    the largest speed along dq the execution budget [lo, hi] allows (no faster than reaching
    the point in one period). A joint whose budget lies wholly on the other side of 0 from
    dq_j (its velocity in force cannot reverse within one period: at 100 Hz, a joint moving
    faster than one period's velocity change) bounds no speed along dq; the command is
    shaped from that velocity within the budget when it is executed. Its ratio is negative
    and, taken as the minimum, would point the whole command away from the target."""
    with np.errstate(divide="ignore", invalid="ignore"):
        scale = np.where(dq > 0, hi / dq, np.where(dq < 0, lo / dq, np.inf))
    return float(min(np.min(np.where(scale < 0.0, np.inf, scale)), 1.0 / dt))


def kept_fraction(q: Array, q_end: Array, lo: Array, hi: Array) -> float:
    """Largest t in [0, 1] with q + t·(q_end − q) inside [lo, hi] (q inside)."""
    dq = q_end - q
    with np.errstate(divide="ignore", invalid="ignore"):
        t_hi = np.where(dq > 0, (hi - q) / dq, np.inf)
        t_lo = np.where(dq < 0, (lo - q) / dq, np.inf)
    return float(np.clip(min(t_hi.min(), t_lo.min(), 1.0), 0.0, 1.0))


def _best_grown(q: Array, q_end: Array, lo: Array, hi: Array) -> list[Region]:
    """The first of the boxes ``[lo[b], hi[b]]`` with the largest (kept fraction of
    q → q_end, log volume), the score ``_choose_region`` ranks by, computed for all at once
    (a store may hold hundreds of boxes around a q the arm lingers at); [] if none."""
    if not len(lo):
        return []
    dq = q_end - q
    with np.errstate(divide="ignore", invalid="ignore"):
        t_hi = np.where(dq > 0, (hi - q) / dq, np.inf)
        t_lo = np.where(dq < 0, (lo - q) / dq, np.inf)
    kept = np.clip(np.minimum(np.minimum(t_hi.min(axis=1), t_lo.min(axis=1)), 1.0), 0.0, 1.0)
    vol = np.sum(np.log(np.maximum(hi - lo, 1e-12)), axis=1)
    best = np.flatnonzero(kept == kept.max())
    b = int(best[np.argmax(vol[best])])
    return [Region(lo[b], hi[b], "grown")]


@numba.njit(cache=True, nogil=True)
def _view_ok(uv: Array, depths: Array, err: Array, lo: Array, hi: Array, allow: Array, tol: float) -> bool:
    """``MpcServo._in_view``'s test over the model's pixels uv (M, n, 2) and depths (M, n): for
    every feature j whose error e_j is finite, uv + e_j within [min(lo, allow_j) − tol,
    max(hi, allow_j) + tol] and depth > 0 at every row (NaN fails, as numpy's comparisons)."""
    for j in range(uv.shape[1]):
        if not (np.isfinite(err[j, 0]) and np.isfinite(err[j, 1])):
            continue
        for c in range(2):
            r = allow[j, c]
            lower = (lo[c] if (lo[c] <= r or lo[c] != lo[c]) else r) - tol
            upper = (hi[c] if (hi[c] >= r or hi[c] != hi[c]) else r) + tol
            for m in range(uv.shape[0]):
                x = uv[m, j, c] + err[j, c]
                if not (x >= lower and x <= upper):
                    return False
        for m in range(uv.shape[0]):
            if not depths[m, j] > 0.0:
                return False
    return True


@numba.njit(cache=True, nogil=True)
def _first_containing(lo: Array, hi: Array, q: Array) -> int:
    """The first row b with lo[b] <= q <= hi[b] (every joint), −1 if none."""
    for b in range(lo.shape[0]):
        inside = True
        for j in range(q.shape[0]):
            if not (lo[b, j] <= q[j] and q[j] <= hi[b, j]):
                inside = False
                break
        if inside:
            return b
    return -1


@numba.njit(cache=True, nogil=True)
def _view_points(q_e: Array, q_ref: Array, q_b: Array, quarters: Array) -> Array:
    """The configurations ``_in_view`` checks, (2K, dof): q_e + f_i·(q_ref − q_e), then
    q_ref + f_i·(q_b − q_ref), for the K fractions f (K, 1)."""
    K, n = quarters.shape[0], q_e.shape[0]
    out = np.empty((2 * K, n))
    for i in range(K):
        f = quarters[i, 0]
        for j in range(n):
            out[i, j] = q_e[j] + f * (q_ref[j] - q_e[j])
            out[K + i, j] = q_ref[j] + f * (q_b[j] - q_ref[j])
    return out


@numba.njit(cache=True, nogil=True)
def _update_rows(model_error: Array, feats: Array, model: Array, tracked: Array) -> None:
    """``model_error[tracked] = feats[tracked] − model[tracked]``, in place."""
    for j in range(feats.shape[0]):
        if tracked[j]:
            for c in range(feats.shape[1]):
                model_error[j, c] = feats[j, c] - model[j, c]


@numba.njit(cache=True, nogil=True)
def _estimate(feats: Array, model: Array, err: Array, tracked: Array, prev: Array, lo: Array, hi: Array) -> tuple[Array, Array, Array]:
    """``MpcServo._image_state``'s elementwise part, numpy's operations in numpy's order: the
    estimate ŝ = s (tracked) or s_model + e; the ceiling, for a coordinate above hi
    min(ŝ, the previous ceiling if it was above hi, else inf), below lo max(ŝ, the previous
    ceiling if it was below lo, else −inf), else NaN; the relaxation: the ceiling where
    finite, else ŝ."""
    n, k = feats.shape
    est = np.empty((n, k))
    ceil = np.empty((n, k))
    relax = np.empty((n, k))
    for j in range(n):
        for c in range(k):
            e = feats[j, c] if tracked[j] else model[j, c] + err[j, c]
            x = np.nan
            if e > hi[c]:
                p = prev[j, c] if prev[j, c] > hi[c] else np.inf
                x = e if (e <= p or e != e) else p
            if e < lo[c]:
                p = prev[j, c] if prev[j, c] < lo[c] else -np.inf
                x = e if (e >= p or e != e) else p
            est[j, c] = e
            ceil[j, c] = x
            relax[j, c] = x if np.isfinite(x) else e
    return est, ceil, relax


class _FirstInput:
    """Bounds on the first (executed) input: the execution budget (``ExecutionModel.budget``)."""

    name = "execution"

    def __init__(self, lo: Array, hi: Array, nc: int) -> None:
        if nc == 1:
            self.lb, self.ub = lo, hi
            return
        pad = np.full(len(lo) * (nc - 1), np.inf)
        self.lb, self.ub = np.concatenate([lo, -pad]), np.concatenate([hi, pad])

    def bounds(self, it: object) -> tuple[Array, Array]:
        return self.lb, self.ub

    def rows(self, it: object) -> None:
        return None


class MpcServo:
    name = "mpc"

    def __init__(
        self,
        task: ServoTask,
        regions: Regions | None = None,
        settings: MpcSettings | None = None,
        goal_q: Array | None = None,
        min_features: int = 3,
        stall_steps: int = 40,
        recovery_limit: float = 0.05,
        recovery_tolerance: float = 1e-3,
        max_boxes: int = 8,
        lookahead: float = 0.1,
        leave_tolerance: float = 0.25,
        max_replans: int = 3,
        clearance_weight: float = 1.0,
        shortcuts: bool = True,
        blocked_steps: int = 10,
    ) -> None:
        self.task = task
        self.regions = regions or Regions(Dcc(task.world))
        self.dcc = self.regions.dcc
        self.mpc = Mpc(task, settings)
        self.dt = self.mpc.s.dt  # the one period the MPC predicts with and the certificate covers
        self.execution = ExecutionModel.from_cell(task.cell, task.robot.velocity_limit, self.dt)
        self.goal_q = goal_q
        self.min_features = min_features
        self.stall_steps = stall_steps
        self.recovery_limit = float(recovery_limit)
        self.recovery_tolerance = float(recovery_tolerance)
        self.max_boxes = int(max_boxes)
        self.lookahead = float(lookahead)
        self.leave_tolerance = float(leave_tolerance)
        self.max_replans = int(max_replans)
        self.clearance_weight = float(clearance_weight)
        self.shortcuts = bool(shortcuts)
        self.blocked_steps = int(blocked_steps)
        self.nominal = Nominal(self.execution.brake_accel)
        self.limit_inset = self._limit_inset()
        self.reset()

    def _limit_inset(self) -> Array:
        """How far inside the joint limits the MPC keeps its prediction, so the execution
        cover stays inside them: the inflation at the largest blend the budget allows plus
        the brake travel from the velocity limit."""
        ex = self.execution
        v = self.task.robot.velocity_limit
        lo, hi = ex.budget(np.zeros_like(v))
        return ex.inflation(np.zeros_like(v), 2.0 * hi) + np.abs(ex.brake_travel(v))

    def reset(self) -> None:
        self._warm: Array | None = None
        self._errors: deque[float] = deque(maxlen=self.stall_steps)
        self._steps = 0  # final-image-goal steps (``_subgoal``)
        self._blocked: deque[int] = deque(maxlen=max(self.blocked_steps, 1))  # of those, the last that needed a region (``_choose_region``)
        self._corridor: Corridor | None = None
        self._plan_pending = self.regions.roadmap is not None
        self._progress = 0.0
        self._progress_log: deque[float] = deque(maxlen=self.stall_steps)
        self._replans = 0
        self._corridor_box: int | None = None
        self._model_error: Array | None = None  # (n, 2) last measured features − model, per feature
        self._ceiling: Array | None = None  # (n, 2) field-of-view ceiling of features inside the margin band
        self.corridor_events: list[str] = []
        self.planned: list[Corridor] = []
        self._reported = (0, 0)  # (corridors, events) already handed out in answers
        self.nominal.reset()

    # ----------------------------------------------------------------- helpers
    @property
    def corridor(self) -> Corridor | None:
        """The corridor being followed (None: servoing straight to the final image)."""
        return self._corridor

    def corridor_state(self) -> dict[str, Any] | None:
        """The corridor being followed as plain data (its boxes and waypoints, the box in use,
        the progress along it [rad], the planning events so far); None when there is none."""
        c = self._corridor
        if c is None:
            return None
        return {**c.describe(), "box_in_use": self._corridor_box, "progress_rad": float(self._progress), "events": list(self.corridor_events)}

    def _admissible(self, Q: Array) -> Array:
        """(M,) bool: every feature in the image by ``fov_margin_px`` + 10 px, depth > 5 cm (this task's model)."""
        P = self.task.model.points_in_camera_batch(np.atleast_2d(Q))
        uv = self.task.camera.project(P)
        inside = self.task.camera.in_image(uv, self.mpc.s.fov_margin_px + 10.0) & (P[..., 2] > 0.05)
        return np.all(inside, axis=1)

    def _image_state(self, q_e: Array, feats: Array, tracked: Array, model: Array | None = None) -> tuple[Array, Array, Array]:
        """The image as far as it is known at q_e: (model error e (n, 2), image estimate
        ŝ(q_e) (n, 2), field-of-view relaxation r (n, 2)), and the state behind them updated.

        e_j = s_j − s_model,j(q_e) for a tracked feature; an untracked one keeps its last
        measured e_j (a feature never measured takes the mean of the known ones): the
        image estimate is ŝ_j(q) = s_model,j(q) + e_j, for every feature.

        r is where the field of view relaxes to (``FieldOfView``) for a coordinate of ŝ_j(q_e)
        inside the margin band (closer than ``fov_margin_px`` to the image bounds): the
        *ceiling*, the least outward value of ŝ_j(q_e) since it entered the band (it never
        moves outward while the coordinate stays in the band), elsewhere ŝ_j(q_e). Relaxing
        to the present value instead lets the model's one-step error (the model's image
        Jacobian is not the camera's) walk a feature out step by step: each step is "no
        worse than now" in the model and a few pixels worse in the camera. ``model``: s_model(q_e)
        (n, 2), if the caller has it."""
        if model is None:
            model = self.task.model.evaluate_batch(q_e[None]).uv[0]
        if self._model_error is None or self._model_error.shape != model.shape:
            self._model_error = np.full_like(model, np.nan)
            self._ceiling = np.full_like(model, np.nan)
        feats = np.asarray(feats, dtype=float)
        _update_rows(self._model_error, feats, model, tracked)
        err = self._model_error.copy()
        known = np.isfinite(err).all(axis=1)
        if known.any() and not known.all():
            err[~known] = err[known].mean(axis=0)
        lo, hi = self._fov_bounds()
        est, self._ceiling, relax = _estimate(feats, model, err, tracked, self._ceiling, lo, hi)
        return err, est, relax

    def _fov_bounds(self) -> tuple[Array, Array]:
        """(lower, upper) pixel bounds (2,) of the image less ``fov_margin_px``."""
        key = (self.task.camera.bounds, self.mpc.s.fov_margin_px)
        cached = getattr(self, "_fov_cache", None)
        if cached is None or cached[0] != key:
            cached = self._fov_cache = (key, *image_bounds(*key))
        return cached[1], cached[2]

    def _in_view(self, q_e: Array, q_ref: Array, q_b: Array, err: Array, allow: Array, tol: float) -> tuple[Array, Array] | None:
        """Every feature's image estimate ŝ_j = s_model,j + e_j (``_image_state``) inside the
        image less the margin, or no farther out than ``allow``_j, with ``tol`` [px] to spare,
        and in front of the camera, at 4 points of each segment of the motion q_e → q_ref →
        q_b = q_ref + brake travel (the executed motion this command can cause). ``allow``: the
        ceilings r (a corridor step) or the present estimate ŝ(q_e) (the MPC's command, whose
        own bounds are the ceilings; a command that stands still always passes). In view: the
        model's (pixels (n, 2), depths (n,)) at q_ref; else None."""
        ev = self.task.model.evaluate_batch(_view_points(q_e, q_ref, q_b, _QUARTERS))
        lo, hi = self._fov_bounds()
        if not _view_ok(ev.uv, ev.depths, np.asarray(err, dtype=float), lo, hi, np.asarray(allow, dtype=float), float(tol)):
            return None
        return ev.uv[3], ev.depths[3]  # t = 1 of the first segment: q_ref

    def _image_goals(self, k: int = 3) -> Array:
        """(≤ k, dof) the roadmap's admissible milestones whose model image is nearest the
        desired image (mean pixel distance), nearest first; computed once per roadmap."""
        rm = self.regions.roadmap
        cached = getattr(self, "_image_goal_cache", None)
        if cached is not None and cached[0] is rm:
            return cached[1]
        M = rm.milestones
        uv = self.task.camera.project(self.task.model.points_in_camera_batch(M))
        err = np.where(self._admissible(M), np.mean(np.linalg.norm(uv - self.task.desired, axis=2), axis=1), np.inf)
        order = np.argsort(err, kind="stable")[:k]
        self._image_goal_cache = (rm, M[order[np.isfinite(err[order])]])
        return self._image_goal_cache[1]

    def plan(self, q: Array, why: str = "start") -> Corridor | None:
        """Plan the corridor from q through the roadmap (``plan_corridor``) and follow it: to
        ``goal_q``, or, when there is none (no IK solution: the desired camera pose for the
        *estimated* target is in collision or past a joint limit) or no corridor reaches it
        (an IK branch far from the roadmap's), to the first of the ``_image_goals`` one
        reaches (the final image goal takes over at its last box, as at ``goal_q``'s). A
        direct (certified straight) corridor is followed only when planned after a stall
        (``why`` other than "start"): at the start the final image goal leads there as
        without a roadmap. After no progress along a corridor (``why`` = ``NO_PROGRESS``)
        every goal is tried through the roadmap first, and the straight segments only when
        the roadmap has no route to any: replanning from where the arm stalled would
        otherwise give the segment it made no progress along again."""
        self._plan_pending = False
        rm = self.regions.roadmap
        goals = [] if self.goal_q is None else [self.goal_q]
        if rm is not None and len(rm.milestones):
            goals += list(self._image_goals())
        c = None
        speed = (1.0 - self.execution.velocity_margin) * self.task.robot.velocity_limit
        if why == NO_PROGRESS:  # every goal through the roadmap, then the straight segments alone
            attempts = [(i, g, False, rm) for i, g in enumerate(goals)] + [(i, g, True, None) for i, g in enumerate(goals)]
        else:
            attempts = [(i, g, True, rm) for i, g in enumerate(goals)]
        chosen = -1
        for i, g, direct, roadmap in attempts:
            c = plan_corridor(q, g, self.dcc, roadmap, admissible=self._admissible, clearance_weight=self.clearance_weight,
                              joint_speed=speed, direct=direct)
            if c is not None:
                chosen = i
                break
        if c is not None:
            self.planned.append(c)
        fallback = c is not None and (self.goal_q is None or chosen > 0)
        self.corridor_events.append(f"{why}: " + ("none" if c is None else "direct" if not c.milestones else f"{len(c.milestones)} milestones, {len(c.boxes_lo)} boxes, {c.plan_ms:.1f} ms")
                                    + (" (to the milestone nearest the desired image)" if fallback else ""))
        # a straight corridor is followed only after the image descent stalled (at the start the MPC leads there as without a roadmap)
        self._corridor = c if c is not None and (c.milestones or why != "start") else None
        self._progress = 0.0
        self._progress_log.clear()
        self._errors.clear()
        return self._corridor

    def _subgoal(self, q: Array, error: float, features: Array, model: Array) -> tuple[Array, str]:
        """The image goal: the final one, or the features at the corridor point q_c ``lookahead``
        ahead of q, as this camera would see them: s_model(q_c) + (features − s_model(q)) (the
        present model error carried over, so the goal leads to q_c, not to where the model's
        image of q_c would be seen). ``model``: s_model(q) (n, 2)."""
        if self._plan_pending:
            self.plan(q)
        c = self._corridor
        if c is not None:
            s, dist = c.project(q)
            self._progress = max(self._progress, s)
            self._progress_log.append(self._progress)
            lost = dist > self.leave_tolerance
            stuck = len(self._progress_log) == self._progress_log.maxlen and self._progress_log[-1] - self._progress_log[0] < 0.01
            if (lost or stuck) and self._progress + self.lookahead < c.length:
                if self._replans < self.max_replans:
                    self._replans += 1
                    c = self.plan(q, "left the corridor" if lost else NO_PROGRESS)
                else:
                    self._corridor = c = None
                    self.corridor_events.append("given up: final image goal")
            if c is not None and self.shortcuts:
                cut = shortcut(c, q, self._progress, self.dcc, self._admissible)
                if cut is not None:
                    self.corridor_events.append(f"shortcut: {len(c.waypoints) - len(cut.waypoints) + 1} waypoint(s) skipped, {cut.plan_ms:.1f} ms")
                    self.planned.append(cut)
                    self._corridor = c = cut
                    self._progress = 0.0
                    self._progress_log.clear()
            if c is not None:
                target = self._progress + self.lookahead
                if target < c.length:
                    seg = int(np.searchsorted(c.cumulative, target, side="right") - 1)
                    ahead = self.task.model.evaluate_batch(c.point_at(target)[None]).uv[0]
                    return ahead + np.nan_to_num(features - model), f"corridor:{seg}"
                self._corridor = None
                self.corridor_events.append("final image goal at the last box")
                self._errors.clear()
        self._errors.append(error)
        self._steps += 1
        stalled = len(self._errors) == self._errors.maxlen and self._errors[0] - self._errors[-1] < 0.02 * max(self._errors[0], 1.0)
        k = self.blocked_steps
        if 0 < k < len(self._errors) and len(self._blocked) == k and self._blocked[0] == self._steps - k:
            # blocked: each of the last k predictions met an obstacle (a region had to hold it) and the error fell by < 10 %
            stalled = stalled or self._errors[-1 - k] - self._errors[-1] < 0.1 * self._errors[-1 - k]
        if stalled and self.regions.roadmap is not None and self._replans < self.max_replans:
            self._replans += 1
            if self.plan(q, "stalled") is not None:
                return self._subgoal(q, error, features, model)
        return self.task.desired, "final"

    def _choose_region(self, q: Array, free: MpcResult) -> tuple[Region | None, int]:
        if not self._blocked or self._blocked[-1] != self._steps:
            self._blocked.append(self._steps)
        q_end = free.q_pred[-1]
        c = self._corridor
        if c is not None:
            inside = c.containing(q)
            if len(inside):
                kept = [kept_fraction(q, q_end, c.boxes_lo[b], c.boxes_hi[b]) for b in inside]
                b = int(inside[max(range(len(inside)), key=lambda i: (kept[i], i))])
                self._corridor_box = b
                return Region(c.boxes_lo[b], c.boxes_hi[b], "corridor", box=b), 0
        candidates = list(self.regions.containing(q))
        if self.regions.grown is not None:
            candidates += _best_grown(q, q_end, *self.regions.grown.containing(q))
        queries = 0
        along = self.dcc.check(q, q_end, prefix=True)
        queries += along.queries
        for lo, hi in zip(along.boxes_lo, along.boxes_hi):
            if np.all(lo <= q) and np.all(q <= hi):
                candidates.append(Region(lo, hi, "bisection"))
        clear = self.dcc.box_at(q)
        if clear is not None:
            candidates.append(Region(clear[0], clear[1], "clearance"))
        if self.regions.grown is not None:
            self.regions.grow(along.boxes_lo, along.boxes_hi)
            if clear is not None:
                self.regions.grow(clear[0], clear[1])
        if not candidates:
            return None, queries
        score = [(kept_fraction(q, q_end, r.lo, r.hi), float(np.sum(np.log(np.maximum(r.hi - r.lo, 1e-12))))) for r in candidates]
        return candidates[max(range(len(candidates)), key=lambda i: score[i])], queries

    def _predicted_path(self, q_pred: Array) -> tuple[Region | None, int]:
        """DCC on the predicted motion's polyline q_0 → q_1 → … → q_Nc → q_H; the certified
        DCC box that contains q_0 if every segment is free, else None. With grown regions,
        first: every segment covered by the union of grown boxes (``GrownRegions.covering``)
        certifies the polyline without a distance query, the region is the grown box that
        holds q_0 and reaches farthest along the first segment; otherwise the DCC boxes
        found are kept."""
        nc = self.mpc.s.Nc
        corners = q_pred if nc >= len(q_pred) - 1 else np.vstack([q_pred[: nc + 1], q_pred[-1:]])
        grow = self.regions.grown is not None
        if grow:
            first = None
            for i in range(len(corners) - 1):
                held = self.regions.grown_covering(corners[i], corners[i + 1])
                if held is None:
                    break
                first = first or held
            else:
                return first, 0
        queries = 0
        first: Region | None = None
        for a, b in zip(corners[:-1], corners[1:]):
            res = self.dcc.check(a, b)
            queries += res.queries
            if grow:
                self.regions.grow(res.boxes_lo, res.boxes_hi)
            if not res.free:
                return None, queries
            if first is None:
                i = _first_containing(res.boxes_lo, res.boxes_hi, np.asarray(q_pred[0], dtype=float))
                first = Region(res.boxes_lo[i], res.boxes_hi[i], "certified-path") if i >= 0 else None
        return first, queries

    def _stop(self, q: Array, t_e: float, reason: str, detail: str, error: float, **kw: object) -> StepResult:
        """A stop answer: q̇ = 0, q_ref = the measured q; the cell brakes, inside the last certificate."""
        self.nominal.stop(t_e)
        self._warm = None
        return StepResult.stop(q, reason, detail, error, **kw)  # type: ignore[arg-type]

    def _execute(self, q: Array, pre: list[Array], q_e: Array, qp: Array, qdot: Array, floor: Array | None,
                 lambdas: tuple[float, ...], limits: bool | str, view: tuple[Array, Array, float] | None = None,
                 budget: tuple[Array, Array] | None = None) -> tuple[tuple[Array, BoxCover, float, int, tuple[Array, Array] | None] | None, bool]:
        """The largest shortening λ·q̇ (shaped to the budget, ``ExecutionModel.budget(qp)`` unless
        given) whose execution cover is certified, inside the joint limits when ``limits``, and
        keeping every feature in view when ``view`` = (model error, relaxation, tolerance), see
        ``_in_view``: ((q̇, cover, λ, queries, the model at q_ref from ``_in_view`` or None without
        ``view``) or None when no λ passes, whether some certified λ failed only the view check).
        ``limits="now"`` (a margin retreat): inside them except where the cover's own box around
        the measured q (q ± the inflation w) already reaches past a limit, and there no farther
        out than q ∓ w: the retreat never takes a joint farther out than where the arm may be now."""
        ex = self.execution
        robot = self.task.robot
        queries = 0
        blocked = False
        budget = ex.budget(qp) if budget is None else budget
        for lam in lambdas:
            cmd, _ = ex.shape(lam * qdot, qp, budget)
            q_ref = q_e + self.dt * cmd
            q_b = q_ref + ex.brake_travel(cmd)
            pts = np.vstack(pre + [q_ref, q_b])
            w = ex.inflation(qp, cmd)
            cover = self.dcc.certify_polyline(pts, w, self.max_boxes, floor)
            queries += cover.queries
            if not cover.ok:
                continue
            lo, hi = robot.lower, robot.upper
            if limits == "now":
                lo, hi = np.minimum(lo, q - w), np.maximum(hi, q + w)
            if limits and ((cover.boxes_lo < lo).any() or (cover.boxes_hi > hi).any()):
                continue
            at_ref = None
            if view is not None:
                at_ref = self._in_view(q_e, q_ref, q_b, *view)
                if at_ref is None:
                    blocked = True
                    continue
            return (cmd, cover, lam, queries, at_ref), blocked
        return None, blocked

    def _answer(self, status: str, reason: str, q_e: Array, cmd: Array, cover: BoxCover, t_e: float, error: float,
                lam: float, region: Region | None, res: MpcResult | None, timings: dict[str, float], extra: dict) -> StepResult:
        self.nominal.move(t_e, q_e, cmd, self.dt)
        q_ref = q_e + self.dt * cmd
        r = region or Region(cover.boxes_lo[0], cover.boxes_hi[0], "execution")
        return StepResult(
            qdot=cmd,
            q_ref=q_ref,
            status=status,
            reason=reason,
            error_px=error,
            region=(r.lo, r.hi),
            region_source=r.source,
            prediction_q=None if res is None else res.q_pred,
            prediction_uv=None if res is None else res.uv_pred,
            cost=float("nan") if res is None else res.cost,
            iterations=0 if res is None else res.iterations,
            certified_fraction=lam,
            timings=timings,
            extra={**extra, "certificate_slack_m": cover.slack, "boxes": len(cover.boxes_lo)},
            boxes=(cover.boxes_lo, cover.boxes_hi),
            valid_until=t_e + self.dt,
            q_start=q_e,
        )

    # ---------------------------------------------------------------- recovery
    def _recover(self, q: Array, pre: list[Array], q_e: Array, qp: Array, t_e: float, error: float, eta_q: Array,
                 outside: bool, timings: dict[str, float], t0: float) -> StepResult:
        """A certified retreat, status ``recovering``.

        Past a joint limit (by at most ``recovery_limit``): q̇ drives the offending joints
        back inside (to 1 mrad within the limit) and holds the others; accepted when the
        largest violation at q_ref is smaller than now. Inside the margin (some η_k(q) <= 0):
        q̇ follows the finite-difference gradient of min_k η_k at q_e, without the components
        that point out of a joint limit the joint is within ``limit_inset`` of (the clearance
        gradient may point out of a limit: a retreat that left the limits would trade one
        violation for another); accepted when the exact distances give
        min_k η_k(q_ref) > min_k η_k(q) (the clearance strictly increases over the step).

        Either way the execution cover is certified with ``Dcc.certify_box`` against a floor,
        and a margin retreat's cover lies inside the joint limits as every moving answer's does,
        except where the box around the measured q already reaches past one (``_execute``'s
        ``limits="now"``); a joint-limit retreat's cannot: it starts outside them:
        a body outside the margin (by more than τ_k) keeps it; a body inside it, or within
        τ_k of it, stays farther from the obstacles than its present distance less τ_k = Σ_j R[j, k]·2·w_j + ``recovery_tolerance``
        (w: the execution inflation, which no certificate can beat) and never closer than
        1 mm. Shorter retreats are tried (λ = 1, ½, …, 1/32); none certified: stop
        (``out_of_limits`` or ``no_region``). A retreat needs no features and does not
        check the image: safety comes first.
        """
        robot = self.task.robot
        ex = self.execution
        inside = eta_q <= 0.0
        if outside:
            target = np.clip(q_e, robot.lower + 1e-3, robot.upper - 1e-3)
            want = (target - q_e) / self.dt
            kind = "joint_limits"
        else:
            h = 1e-3
            grad = np.zeros(robot.dof)
            for j in range(robot.dof):
                e = np.zeros(robot.dof)
                e[j] = h
                grad[j] = (np.min(self.dcc.eta(q_e + e)) - np.min(self.dcc.eta(q_e - e))) / (2 * h)
            out_lo = (q_e - robot.lower < self.limit_inset) & (grad < 0.0)
            out_hi = (robot.upper - q_e < self.limit_inset) & (grad > 0.0)
            grad = np.where(out_lo | out_hi, 0.0, grad)
            if not np.any(grad):
                return self._stop(q, t_e, "no_region", "inside the margin and no direction within the joint limits increases the clearance", error)
            lim = ex.budget(np.zeros(robot.dof))[1]
            want = grad * float(np.min(lim / np.maximum(np.abs(grad), 1e-12)))
            kind = "margin"
        w = ex.inflation(qp, want)
        tau = self.dcc.motion(2.0 * w) + self.recovery_tolerance
        inside = inside | (eta_q < tau)  # bodies so near the margin that no certificate can keep it
        floor = np.where(inside, np.maximum(eta_q - tau, -(self.dcc.min_margin - 1e-3)), 0.0)
        floor = np.minimum(floor, 0.0)
        queries = 0
        for lam in (1.0, 0.5, 0.25, 0.125, 0.0625, 0.03125):
            got, _ = self._execute(q, pre, q_e, qp, want, floor, (lam,), limits=False if outside else "now")
            if got is None:
                continue
            cmd, cover, _, n, _ = got
            queries += n
            q_ref = q_e + self.dt * cmd
            if outside:
                before = np.max(np.maximum(robot.lower - q, q - robot.upper))
                after = np.max(np.maximum(robot.lower - q_ref, q_ref - robot.upper))
                better = after < before
            else:
                better = float(np.min(self.dcc.eta(q_ref))) > float(np.min(eta_q))
            if better:
                timings["total_ms"] = (time.perf_counter() - t0) * 1e3
                return self._answer("recovering", kind, q_e, cmd, cover, t_e, error, lam, None, None, timings, {"dcc_queries": queries})
        reason = "out_of_limits" if outside else "no_region"
        return self._stop(q, t_e, reason, f"no certified retreat ({kind})", error)

    # ----------------------------------------------------------------- corridor
    def _follow(self, q: Array, pre: list[Array], q_e: Array, qp: Array, t_e: float, err: Array, relax: Array,
                error: float, timings: dict[str, float], t0: float, goal_kind: str) -> StepResult | None:
        """One step along the corridor in joint space: towards q_c, the corridor point
        ``lookahead`` ahead of q's progress, at the largest speed the execution budget allows
        (no faster than reaching q_c in one period), kept inside the corridor box that
        contains q_e and keeps most of the step; certified like every step (``_execute``)
        and every feature's image estimate, tracked or not, kept inside the MPC's
        field-of-view bounds (margin included, ceilings of features in the band: ``_in_view``
        with no tolerance) along the executed motion. None (the caller solves the MPC on the
        corridor's image subgoal instead) when no corridor box contains q_e, or no motion
        that is certified keeps every feature in view.

        Why not the image MPC on the subgoal alone: far from the target the image of the
        few target points barely tells a camera translation from a rotation, and the
        descent settles on subgoal images a few pixels away from q_c while q stays put."""
        c = self._corridor
        assert c is not None
        ex = self.execution
        inside = c.containing(q_e)
        q_c = c.point_at(self._progress + self.lookahead)
        if len(inside):
            # along the path: towards q_c within the furthest box holding q_e, into its overlap with the next
            b = int(inside[-1])
            lo, hi = c.boxes_lo[b], c.boxes_hi[b]
            if b + 1 < len(c.boxes_lo):
                lo2, hi2 = np.maximum(lo, c.boxes_lo[b + 1]), np.minimum(hi, c.boxes_hi[b + 1])
                if np.all(lo2 <= hi2):
                    lo, hi = lo2, hi2
        else:
            # back into the nearest box
            b = int(np.argmin(np.linalg.norm(np.clip(q_e, c.boxes_lo, c.boxes_hi) - q_e, axis=1)))
            lo, hi = c.boxes_lo[b], c.boxes_hi[b]
        inset = np.minimum(0.25 * (hi - lo), 2e-3)
        dq = np.clip(q_c, lo + inset, hi - inset) - q_e
        self._corridor_box = b
        blo, bhi = ex.budget(qp)
        v = dq * follow_speed(dq, blo, bhi, self.dt)
        if not np.any(v):
            return None
        tx = time.perf_counter()
        got, _ = self._execute(q, pre, q_e, qp, v, None, (1.0, 0.5, 0.25), limits=True, view=(err, relax, 0.0), budget=(blo, bhi))
        timings["certify_ms"] = (time.perf_counter() - tx) * 1e3
        if got is None:
            return None
        cmd, cover, lam, n, _ = got
        self._warm = None
        region = Region(c.boxes_lo[b], c.boxes_hi[b], "corridor", box=b)
        timings["total_ms"] = (time.perf_counter() - t0) * 1e3
        extra = {"goal": goal_kind, "corridor_box": b, "corridor_progress_rad": self._progress, "corridor_length_rad": c.length, "dcc_queries": n}
        return self._answer("moving", "shortened_to_certified" if lam < 1.0 else "", q_e, cmd, cover, t_e, error, lam, region, None, timings, extra)

    # -------------------------------------------------------------------- step
    def step(self, q: Array, features: Array, t: float = 0.0, features_t: float | None = None) -> StepResult:
        """One servo step (module docstring). ``features_t``: when the image was captured, in
        the clock of ``t`` (at most t); without it, t − ``feature_latency_s``. At 30 fps the
        newest frame's age varies by a frame period between steps, and the features are
        moved to q_e by the model over the age, so a cell controller that knows the capture
        time (the camera's timestamp) should send it. For the session's record, the answer's
        ``extra`` also carries ``corridor_new`` (the waypoints (W, dof) of the corridor being
        followed when it was planned since the last answer, at creation or in this step) and
        ``corridor_events`` (the planning events since the last answer)."""
        t0 = time.perf_counter()
        if features_t is not None and not (math.isfinite(features_t) and features_t <= t):
            raise ValueError(f"features_t must be finite and at most t ({t}), got {features_t}")
        r = self._step(q, features, t, features_t)
        n_planned, n_events = self._reported
        if len(self.planned) > n_planned and self._corridor is not None and self._corridor is self.planned[-1]:
            r.extra["corridor_new"] = self._corridor.waypoints
        if len(self.corridor_events) > n_events:
            r.extra["corridor_events"] = list(self.corridor_events[n_events:])
        self._reported = (len(self.planned), len(self.corridor_events))
        if "total_ms" in r.timings:  # the whole step: the model of the motion in force and the answer built after _step's own clock
            r.timings["total_ms"] = (time.perf_counter() - t0) * 1e3
        return r

    def _step(self, q: Array, features: Array, t: float, features_t: float | None = None) -> StepResult:
        t0 = time.perf_counter()
        task = self.task
        robot = task.robot
        ex = self.execution
        q = np.asarray(q, dtype=float)
        features = np.asarray(features, dtype=float)
        tracked = np.isfinite(features).all(axis=1)
        error = task.image_error(features)
        timings: dict[str, float] = {}
        t_read, t_e = t - ex.q_latency, t + ex.command_latency
        dof = robot.dof
        qp = self.nominal.velocity(t_e, dof)
        pre = [q] + [q + self.nominal.displacement(t_read, c, dof) for c in self.nominal.corners(t_read, t_e)]
        q_e = q + self.nominal.displacement(t_read, t_e, dof)
        pre.append(q_e)
        over = float(np.maximum(robot.lower - q, q - robot.upper).max())
        if over > self.recovery_limit:
            return self._stop(q, t_e, "out_of_limits", f"measured joints {over:.3g} rad outside the joint limits (recovery up to {self.recovery_limit:g} rad)", error)
        eta_q = self.dcc.eta(q)
        if over > 0.0 or (eta_q <= 0.0).any():  # recovery needs no features
            return self._recover(q, pre, q_e, qp, t_e, error, eta_q, over > 0.0, timings, t0)
        if tracked.sum() < self.min_features:
            return self._stop(q, t_e, "lost_features", f"{int(tracked.sum())} features tracked, need {self.min_features}", error)
        if error < task.cell.mpc.converged_px:
            return self._stop(q, t_e, "converged", f"mean error {error:.2f} px", error)
        feats = features
        at_e: ImageEval | None = None  # the image model at q_e, evaluated once for the step
        t_feat = t - ex.feature_latency if features_t is None else features_t
        if t_feat != t_e:
            q_f = q + self.nominal.displacement(t_read, t_feat, dof)
            if (q_f != q_e).any():
                ev = task.model.evaluate_batch(np.vstack([q_e, q_f]))
                feats = features + (ev.uv[0] - ev.uv[1])
                at_e = ImageEval(ev.uv[:1], ev.jacobian[:1], ev.depths[:1])
        if at_e is None:
            at_e = task.model.evaluate_batch(q_e[None])
        err, est, relax = self._image_state(q_e, feats, tracked, at_e.uv[0])
        desired, goal_kind = self._subgoal(q_e, error, feats, at_e.uv[0])
        if goal_kind.startswith("corridor"):
            followed = self._follow(q, pre, q_e, qp, t_e, err, relax, error, timings, t0, goal_kind)
            if followed is not None:
                return followed
        # the prediction stays limit_inset inside the limits; a joint already in that band may not go farther out
        lo_q, hi_q = np.minimum(robot.lower + self.limit_inset, q_e), np.maximum(robot.upper - self.limit_inset, q_e)
        self.mpc.joint = JointLimits(lo_q, hi_q, self.mpc.s.Nc)
        # and the first input is one the arm can still brake from before those bounds (a short horizon cannot see it)
        budget = [_FirstInput(*ex.stoppable(q_e, lo_q, hi_q, *ex.budget(qp), self.mpc.H), self.mpc.s.Nc)]
        free = self.mpc.solve(q_e, feats, None, desired, self._warm, extra=budget, held=err, fov_current=relax, at_q0=at_e)
        timings["solve_free_ms"] = free.solve_ms
        if free.status == "infeasible":
            return self._stop(q, t_e, "infeasible", "no input satisfies joint, velocity and field-of-view limits", error, cost=free.cost)
        tc = time.perf_counter()
        region, queries = self._predicted_path(free.q_pred)
        if region is not None:
            res = free
        else:
            region, n = self._choose_region(q_e, free)
            queries += n
            if region is None:
                return self._stop(q, t_e, "no_region", "q has no certified box (no clearance)", error)
            res = self.mpc.solve(q_e, feats, (region.lo, region.hi), desired, self._warm, extra=budget, held=err, fov_current=relax, at_q0=at_e)
            timings["solve_region_ms"] = res.solve_ms
            if res.status == "infeasible":
                return self._stop(q, t_e, "infeasible", f"no input keeps the prediction inside the {region.source} box", error, cost=res.cost)
        timings["dcc_ms"] = (time.perf_counter() - tc) * 1e3 - timings.get("solve_region_ms", 0.0)

        tx = time.perf_counter()
        got, blocked = self._execute(q, pre, q_e, qp, res.qdot, None, (1.0, 0.5, 0.25, 0.0), limits=True, view=(err, est, VIEW_TOLERANCE_PX))
        timings["certify_ms"] = (time.perf_counter() - tx) * 1e3
        if got is None and blocked:
            return self._stop(q, t_e, "infeasible", "every certified command would take a feature out of the image (margin included)", error)
        if got is None:
            if float(np.min(eta_q)) < float(np.max(self.dcc.motion(2.0 * ex.inflation(qp, res.qdot)))) + self.recovery_tolerance:
                return self._recover(q, pre, q_e, qp, t_e, error, eta_q, False, timings, t0)  # too near the margin to certify any motion
            return self._stop(q, t_e, "not_certified", "DCC could not certify the executed motion (latency, tracking, brake)", error)
        cmd, cover, lam, n, (uv_ref, z_ref) = got  # the model at q_ref, from the view check of this very command
        queries += n
        d = 0.0 if res.disturbance is None else res.disturbance
        inside = task.camera.in_image(uv_ref + d, 0.0, Z=z_ref)  # the bounds themselves
        if not inside[tracked].all():  # a feature measured outside the image is not one this command may keep there
            return self._stop(q, t_e, "infeasible", "the command would leave a tracked feature outside the image", error)
        self._warm = res.u
        timings["total_ms"] = (time.perf_counter() - t0) * 1e3
        reason = "shortened_to_certified" if lam < 1.0 else ""
        extra = {"goal": goal_kind, "active": res.active, "dcc_queries": queries, "mpc_status": res.status}
        if region.source == "corridor" and self._corridor is not None:
            extra.update(corridor_box=region.box, corridor_progress_rad=self._progress, corridor_length_rad=self._corridor.length)
        return self._answer("moving", reason, q_e, cmd, cover, t_e, error, lam, region, res, timings, extra)
