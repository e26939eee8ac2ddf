"""One MPC servo step that obeys the safety invariant (docs/certificate.md).

Given the measured q and features:

1. stop if q is outside the joint limits, too few features are tracked, or the task is
   converged;
2. solve the MPC without a region; if DCC certifies the whole predicted motion
   q_0 → q_H, keep it (the paper's "DCC is able to guarantee collision-free motion for all
   prediction steps ahead");
3. otherwise collect the certified boxes that contain q: roadmap boxes (if a roadmap is
   loaded), the box DCC's bisection certifies from q along the prediction (the paper's
   online mode), and the box from q's clearance alone; choose the one that keeps most of
   the unconstrained prediction, and solve again inside it;
4. DCC-certify the commanded segment q → q + dt·q̇; shrink it to its certified prefix, or
   stop with ``not_certified``; check the predicted features stay in the image and the
   joints in their limits.

Stalls (the error stops falling) switch to the corridor when one is known: intermediate
image goals from the next corridor waypoint, back to the final image once past them.
"""

from __future__ import annotations

import time
from collections import deque

import numpy as np

from controller.mpc import Mpc, MpcResult, MpcSettings
from controller.step import StepResult
from controller.task import ServoTask
from planner.dcc import Dcc
from planner.regions import Corridor, Region, Regions
from planner.transforms import Array


def kept_fraction(q: Array, q_end: Array, lo: Array, hi: Array) -> float:
    """Largest t in [0, 1] with q + t·(q_end − q) inside [lo, hi] (q inside)."""
    dq = q_end - q
    with np.errstate(divide="ignore", invalid="ignore"):
        t_hi = np.where(dq > 0, (hi - q) / dq, np.inf)
        t_lo = np.where(dq < 0, (lo - q) / dq, np.inf)
    return float(np.clip(min(t_hi.min(), t_lo.min(), 1.0), 0.0, 1.0))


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
        limit_tolerance: float = 1e-3,
    ) -> None:
        self.task = task
        self.regions = regions or Regions(Dcc(task.world))
        self.dcc = self.regions.dcc
        self.mpc = Mpc(task, settings)
        self.goal_q = goal_q
        self.min_features = min_features
        self.stall_steps = stall_steps
        self.limit_tolerance = limit_tolerance
        self.reset()

    def reset(self) -> None:
        self._warm: Array | None = None
        self._errors: deque[float] = deque(maxlen=self.stall_steps)
        self._corridor: Corridor | None = None
        self._waypoint = 0
        self.last_region: Region | None = None

    # ----------------------------------------------------------------- helpers
    def _subgoal(self, q: Array, error: float) -> tuple[Array, str]:
        """The image goal: the final one, or the corridor's next waypoint after a stall."""
        self._errors.append(error)
        stalled = len(self._errors) == self._errors.maxlen and self._errors[0] - self._errors[-1] < 0.02 * max(self._errors[0], 1.0)
        if stalled and self._corridor is None and self.goal_q is not None:
            self._corridor = self.regions.corridor(q, self.goal_q)
            self._waypoint = 1
            self._errors.clear()
        c = self._corridor
        if c is not None and self._waypoint < len(c.waypoints) - 1:
            wp = c.waypoints[self._waypoint]
            if np.max(np.abs(wp - q)) < 0.02:
                self._waypoint += 1
                self._errors.clear()
            if self._waypoint < len(c.waypoints) - 1:
                return self.task.model.features(c.waypoints[self._waypoint]), f"corridor:{self._waypoint}"
        return self.task.desired, "final"

    def _choose_region(self, q: Array, free: MpcResult) -> tuple[Region | None, int]:
        q_end = free.q_pred[-1]
        candidates = list(self.regions.containing(q))
        queries = 0
        along = self.dcc.check(q, q_end, prefix=True)
        queries += along.queries
        for lo, hi in zip(along.boxes_lo, along.boxes_hi):
            if np.all(lo <= q) and np.all(q <= hi):
                candidates.append(Region(lo, hi, "bisection"))
        clear = self.dcc.box_at(q)
        if clear is not None:
            candidates.append(Region(clear[0], clear[1], "clearance"))
        if not candidates:
            return None, queries
        score = [(kept_fraction(q, q_end, r.lo, r.hi), float(np.sum(np.log(np.maximum(r.hi - r.lo, 1e-12))))) for r in candidates]
        return candidates[max(range(len(candidates)), key=lambda i: score[i])], queries

    # -------------------------------------------------------------------- step
    def step(self, q: Array, features: Array, t: float = 0.0) -> StepResult:
        t0 = time.perf_counter()
        task = self.task
        robot = task.robot
        q = np.asarray(q, dtype=float)
        features = np.asarray(features, dtype=float)
        tracked = np.all(np.isfinite(features), axis=1)
        error = task.image_error(features)
        timings: dict[str, float] = {}
        if np.any(q < robot.lower - self.limit_tolerance) or np.any(q > robot.upper + self.limit_tolerance):
            return StepResult.stop(q, "out_of_limits", "measured joints outside the joint limits", error)
        q = np.clip(q, robot.lower, robot.upper)
        if tracked.sum() < self.min_features:
            return StepResult.stop(q, "lost_features", f"{int(tracked.sum())} features tracked, need {self.min_features}", error)
        if error < task.cell.mpc.converged_px:
            return StepResult.stop(q, "converged", f"mean error {error:.2f} px", error)
        desired, goal_kind = self._subgoal(q, error)

        free = self.mpc.solve(q, features, None, desired, self._warm)
        timings["solve_free_ms"] = free.solve_ms
        if free.status == "infeasible":
            return StepResult.stop(q, "infeasible", "no input satisfies joint, velocity and field-of-view limits", error, cost=free.cost)
        tc = time.perf_counter()
        path = self.dcc.check(q, free.q_pred[-1])
        queries = path.queries
        if path.free:
            res, region = free, Region(path.boxes_lo.min(axis=0), path.boxes_hi.max(axis=0), "certified-path") if len(path.boxes_lo) else Region(q, q, "certified-path")
        else:
            region, n = self._choose_region(q, free)
            queries += n
            if region is None:
                return StepResult.stop(q, "no_region", "q has no certified box (no clearance)", error)
            res = self.mpc.solve(q, features, (region.lo, region.hi), desired, self._warm)
            timings["solve_region_ms"] = res.solve_ms
            if res.status == "infeasible":
                return StepResult.stop(q, "infeasible", f"no input keeps the prediction inside the {region.source} box", error, cost=res.cost)
        timings["dcc_ms"] = (time.perf_counter() - tc) * 1e3 - timings.get("solve_region_ms", 0.0)

        qdot = np.clip(res.qdot, -robot.velocity_limit, robot.velocity_limit)
        q1 = np.clip(q + task.dt * qdot, robot.lower, robot.upper)
        seg = self.dcc.check(q, q1, prefix=True)
        queries += seg.queries
        fraction = 1.0
        reason = ""
        if not seg.free:
            fraction = 0.99 * seg.certified_to
            if fraction <= 1e-3:
                return StepResult.stop(q, "not_certified", f"DCC could not certify the commanded motion ({seg.reason})", error)
            qdot = qdot * fraction
            q1 = q + task.dt * qdot
            reason = "shortened_to_certified"
        at_q1 = task.model.evaluate_batch(q1[None])
        uv1, z1 = at_q1.uv[0] + res.disturbance, at_q1.depths[0]
        umin, umax, vmin, vmax = task.camera.bounds
        inside = (uv1[:, 0] >= umin) & (uv1[:, 0] <= umax) & (uv1[:, 1] >= vmin) & (uv1[:, 1] <= vmax) & (z1 > 0)
        if not np.all(inside[tracked]):
            return StepResult.stop(q, "infeasible", "the command would take a tracked feature out of the image", error)
        self._warm = res.u
        self.last_region = region
        timings["total_ms"] = (time.perf_counter() - t0) * 1e3
        return StepResult(
            qdot, q1, "moving", reason, error, (region.lo, region.hi), region.source, res.q_pred, res.uv_pred, res.cost, res.iterations,
            fraction, timings, {"goal": goal_kind, "active": res.active, "dcc_queries": queries, "mpc_status": res.status},
        )
