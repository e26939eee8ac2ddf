"""Bench sections for the controller: MPC solve time and convergence on the paper's cells."""

from __future__ import annotations

import time

from bench.section import BenchContext, Figure, section


@section("converge", "Convergence on the paper's cells, MPC and IBVS")
def bench_converge(ctx: BenchContext, quick: bool) -> list[Figure]:
    """Steps and simulated time to converge on the realistic plant (the cell's [execution]:
    latency, encoder error, 30 fps camera with one frame of delay, quintic-PID at 1 kHz), no pixel noise."""
    from controller.task import ServoTask
    from planner.cell import load_cell
    from sim.episode import make_controller, run_episode
    from sim.plant import make_plant

    out: list[Figure] = []
    for name in ("paper-simulation", "paper-experiment"):
        cell = load_cell(name)
        task = ServoTask.from_cell(cell)
        for ctrl in ("mpc", "ibvs"):
            ctx.status(f"converge: {name} {ctrl}")
            t0 = time.perf_counter()
            res = run_episode(make_controller(ctrl, task), make_plant(cell, "realistic", world=task.world), max_steps=3000 if name == "paper-simulation" else 2000)
            wall = time.perf_counter() - t0
            v = res["violations"]
            bad = sum(v.values())
            detail = f"{'converged' if res['converged'] else res['reason']}; violations " + ", ".join(f"{k} {n}" for k, n in v.items()) + f"; wall {wall:.1f} s"
            out.append(Figure(f"{name} {ctrl}: steps", res["steps"], "steps", detail=detail))
            out.append(Figure(f"{name} {ctrl}: simulated time", res["time_s"], "s"))
            out.append(Figure(f"{name} {ctrl}: violations", bad, "count", 0.0 if ctrl == "mpc" else None))
    return out
