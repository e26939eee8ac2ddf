"""Bench sections for the controller: MPC solve time and convergence on the paper's cells."""

from __future__ import annotations

import time

import numpy as np

from bench.section import BenchContext, Figure, NoGc, pct, ratio, section


@section("mpc", "MPC solve: Np = 10, Nc = 1, 10 features, all constraints")
def bench_mpc(ctx: BenchContext, quick: bool) -> list[Figure]:
    """The MPC solve at the states of a real episode on paper-experiment, with the joint,
    velocity, field-of-view and region constraints, warm-started as the servo does; the same
    problems solved by SLSQP with analytic gradients and with finite differences."""
    from controller.mpc import Mpc, MpcSettings
    from controller.mpc_servo import MpcServo
    from controller.task import ServoTask
    from planner.dcc import Dcc
    from sim.episode import run_episode
    from sim.plant import Plant

    cell = ctx.cell()
    task = ServoTask.from_cell(cell, ctx.world())
    ctx.status("mpc: recording the states of an episode")
    states: list[tuple[np.ndarray, np.ndarray]] = []

    class Recorder(MpcServo):
        def step(self, q, features, t=0.0, features_t=None):  # noqa: ANN001, ANN201
            states.append((np.array(q), np.array(features)))
            return super().step(q, features, t, features_t)

    run_episode(Recorder(task), Plant.from_cell(cell, world=task.world, noise_px=0.3, seed=1), max_steps=150 if quick else 700)
    dcc = Dcc(task.world)
    problems = []
    for q, f in states:
        box = dcc.box_at(q)
        if box is not None:
            problems.append((q, f, box))
    n = len(problems)
    out: list[Figure] = []
    results: dict[str, list[float]] = {}
    costs: dict[str, list[float]] = {}
    for label, settings, limit in (
        ("sqp", MpcSettings.from_task(task), n),
        ("slsqp", MpcSettings.from_task(task, solver="slsqp"), n if not quick else 60),
        ("slsqp-fd", MpcSettings.from_task(task, solver="slsqp", gradients="fd"), 40 if quick else 120),
    ):
        ctx.status(f"mpc: {label} on {limit} states")
        mpc = Mpc(task, settings)
        warm = None
        times, cs = [], []
        with NoGc():
            for q, f, box in problems[:limit]:
                t0 = time.perf_counter()
                r = mpc.solve(q, f, box, warm=warm)
                times.append((time.perf_counter() - t0) * 1e3)
                cs.append(r.cost)
                warm = r.u
        results[label], costs[label] = times, cs
    sqp = results["sqp"]
    out.append(Figure("solve p50 (SQP, analytic gradients)", pct(sqp, 50), "ms", 2.0, detail=f"{n} states of a 700-step episode, region = clearance box; warm-started"))
    out.append(Figure("solve p99 (SQP, analytic gradients)", pct(sqp, 99), "ms", 8.0))
    out.append(Figure("solve p50 (SLSQP, analytic gradients)", pct(results["slsqp"], 50), "ms"))
    out.append(Figure("solve p50 (SLSQP, finite differences)", pct(results["slsqp-fd"], 50), "ms"))
    out.append(Figure("speed-up: finite differences / SQP", ratio(pct(results["slsqp-fd"], 50), pct(sqp, 50)), "×", detail="medians, same states"))
    out.append(Figure("speed-up: SLSQP / SQP", ratio(pct(results["slsqp"], 50), pct(sqp, 50)), "×"))
    m = min(len(costs["slsqp"]), len(costs["sqp"]))
    rel = np.abs(np.array(costs["sqp"][:m]) - np.array(costs["slsqp"][:m])) / np.maximum(np.abs(costs["slsqp"][:m]), 1.0)
    out.append(Figure("cost difference SQP vs SLSQP, p99", pct(rel, 99), "rel.", 1e-3, detail="same problems; SQP is as accurate"))
    out.append(Figure("share of the paper's 100 ms cycle (p99)", pct(sqp, 99) / 100.0 * 100, "%"))
    return out


