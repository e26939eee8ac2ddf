"""Bench section: the cost of certifying the executed motion instead of the ideal segment."""

from __future__ import annotations

import time

import numpy as np

from bench.section import BenchContext, Figure, NoGc, pct, section


@section("servo", "Servo step: segment certificate vs execution certificate (same states)")
def bench_servo(ctx: BenchContext, quick: bool) -> list[Figure]:
    """One episode of paper-experiment on the realistic plant. At every state two servos
    answer the same measurement, in alternating order: one told the execution is ideal
    (the certificate is the segment q → q + dt·q̇: what the servo certified before), one
    with the cell's ``[execution]`` (extrapolation over the latency, the inflated polyline
    to the brake's end, box cover). The realistic one drives the plant."""
    from controller.mpc_servo import MpcServo
    from controller.step import MOVING
    from controller.task import ServoTask
    from sim.plant import controller_cell, make_plant

    cell = ctx.cell()
    world = ctx.world()
    before = MpcServo(ServoTask.from_cell(controller_cell(cell, "ideal"), world))
    after = MpcServo(ServoTask.from_cell(cell, world))
    plant = make_plant(cell, "realistic", world=world, noise_px=0.3, seed=1)
    ctx.status("servo: stepping both certificates on one realistic episode")
    t_before: list[float] = []
    t_after: list[float] = []
    solve: list[float] = []
    boxes: list[int] = []
    parts: dict[str, list[float]] = {"solve": [], "dcc": [], "certify": [], "rest": []}
    with NoGc():
        for k in range(150 if quick else 600):
            q, f, t = plant.measure()
            order = (before, after) if k % 2 else (after, before)
            res = {}
            for servo in order:
                t0 = time.perf_counter()
                res[id(servo)] = servo.step(q, f, t)
                (t_before if servo is before else t_after).append((time.perf_counter() - t0) * 1e3)
            r = res[id(after)]
            if r.status == "converged":
                break
            if r.status in MOVING:
                solve.append(r.timings.get("solve_free_ms", 0.0) + r.timings.get("solve_region_ms", 0.0))
                boxes.append(len(r.boxes[0]) if r.boxes is not None else 0)
                if r.status == "moving":
                    tm = r.timings
                    parts["solve"].append(solve[-1])
                    parts["dcc"].append(tm.get("dcc_ms", 0.0))
                    parts["certify"].append(tm.get("certify_ms", 0.0))
                    parts["rest"].append(tm["total_ms"] - solve[-1] - tm.get("dcc_ms", 0.0) - tm.get("certify_ms", 0.0))
            plant.apply(r.qdot, plant.dt, q_ref=r.q_ref if r.status in MOVING else None)
    n = len(t_after)
    detail = f"{n} states of one realistic paper-experiment episode; both servos step every state"
    return [
        Figure("servo step p50, segment certificate (before)", pct(t_before, 50), "ms", detail=detail),
        Figure("servo step p99, segment certificate (before)", pct(t_before, 99), "ms"),
        Figure("servo step p50, execution certificate (after)", pct(t_after, 50), "ms", 1.0),
        Figure("servo step p99, execution certificate (after)", pct(t_after, 99), "ms", 3.0),
        Figure("MPC solve p99 inside the execution-certified step", pct(solve, 99), "ms", 8.0),
        Figure("boxes per execution certificate, mean", float(np.mean(boxes)) if boxes else 0.0, "boxes"),
        Figure("execution-certified step, p50 of its MPC solve(s)", pct(parts["solve"], 50), "ms",
               detail="moving steps of the same run; the parts' p50s need not add up to the step's"),
        Figure("execution-certified step, p50 of DCC on the prediction (and the region choice)", pct(parts["dcc"], 50), "ms"),
        Figure("execution-certified step, p50 of the execution certificate (box cover)", pct(parts["certify"], 50), "ms"),
        Figure("execution-certified step, p50 of the rest (extrapolation, image model, checks, answer)", pct(parts["rest"], 50), "ms"),
    ]
