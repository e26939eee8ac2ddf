"""Bench sections ``load`` and ``load-workers``: many 30 Hz sessions, each stepped by its
own cell-controller process over the WebSocket stream.

``load`` is the service as ``servoplan serve`` starts it by default (one process: the
sessions live in the HTTP process): 24 sessions (the budget), then a sweep of session
counts, with and without recording, for the largest count that holds. ``load-workers``
is the same against the deployment for loads beyond one core, ``--workers 2``.

The cell controllers are the simulator here, so their CPU is spent on the same two
cores as the service's. Each is as cheap as a real one: per period it reads the joints
(the commanded motion integrated: q += q̇/rate), "grabs a frame" (the target points
projected through the cell's actual camera, 0.3 px noise, the points out of view null),
sends the step over ``clients.client.StepStream`` and holds the answer's q̇; no ground
truth (clearance sampling, violation checks: what ``sim.plant.Plant.apply`` adds for the
campaigns). Each measures its own CPU over the stepping window, and the section reports
it per step beside the service's, so the capacity arithmetic is explicit:
(service CPU + controller CPU) per step × steps per second ≤ the machine's cores.
"""

from __future__ import annotations

import importlib
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from bench.section import BenchContext, Figure, pct, section
from bench.serving import start_local_service, tree_cpu_s

RATE = 30.0
DEADLINE_MS = 1e3 / RATE
NOISE_PX = 0.3


def _warm() -> None:
    """Pool initializer: the controller's imports, once per process (not in the timed runs)."""
    for name in ("clients.client", "planner.cell", "sim.plant"):
        importlib.import_module(name)


def _nap(seconds: float) -> int:
    time.sleep(seconds)
    return os.getpid()


class _Controllers:
    """The controller processes: one spawn pool, replaced by a larger one when a run needs more."""

    def __init__(self) -> None:
        self.pool: Any = None
        self.size = 0

    def get(self, n: int) -> Any:
        if n > self.size:
            import multiprocessing as mp

            self.close()
            self.pool, self.size = mp.get_context("spawn").Pool(n, initializer=_warm), n
            seen: set[int] = set()
            for _ in range(10):  # until every process has run its initializer (a nap each, so the tasks spread), bounded
                seen |= set(self.pool.map(_nap, [0.2] * n, chunksize=1))
                if len(seen) >= n:
                    break
        return self.pool

    def close(self) -> None:
        if self.pool is not None:
            self.pool.close()
            self.pool.join()
            self.pool, self.size = None, 0


def _cell_controller(url: str, cell_name: str, seed: int, start_at: float, duration: float, rate: float) -> dict[str, Any]:
    """One simulated cell controller in its own process (module docstring): step a session at
    ``rate`` Hz from ``start_at`` (wall clock) for ``duration`` s. Client-side latencies [ms],
    errors, and this process's CPU seconds over the stepping window; a controller that could
    not start its session counts one error and says why (``failed``)."""
    try:
        return _control(url, cell_name, seed, start_at, duration, rate)
    except Exception as exc:  # noqa: BLE001 - reported, not raised through the pool
        return {"lat": [], "errors": 1, "cpu_s": 0.0, "failed": f"{type(exc).__name__}: {exc}"}


def _control(url: str, cell_name: str, seed: int, start_at: float, duration: float, rate: float) -> dict[str, Any]:
    from clients.client import ServoClient
    from planner.cell import load_cell
    from sim.plant import Plant

    cell = load_cell(cell_name)
    cam = Plant.from_cell(cell, seed=seed)  # the actual camera and target, as the campaigns' plant sees them
    model, camera, rng = cam.model, cam.camera, np.random.default_rng(seed)
    q = np.asarray(cell.q0, dtype=float).copy()
    period = 1.0 / rate
    lat: list[float] = []
    errors = 0
    first_error = ""
    with ServoClient(url) as client:
        sid = client.create_session(cell_name, q0=q)
        stream = client.stream(sid)
        time.sleep(max(0.0, start_at - time.time()))
        cpu0 = time.process_time()
        start = time.perf_counter()
        k = 0
        while time.perf_counter() - start < duration:
            pc = model.points_in_camera(q)
            uv = camera.project(pc) + rng.normal(0.0, NOISE_PX, (len(pc), 2))
            uv[~camera.in_image(uv, 0.0, Z=pc[:, 2])] = np.nan
            t0 = time.perf_counter()
            try:
                answer = stream.step(q, uv, k * period)
                lat.append((time.perf_counter() - t0) * 1e3)
                if answer.get("reason") == "halted":  # a fast answer that is no step at all
                    errors += 1
                    first_error = first_error or f"halted: {answer.get('detail')}"
                q = q + period * np.asarray(answer["qdot"], dtype=float)
            except Exception as exc:  # noqa: BLE001
                errors += 1
                first_error = first_error or f"{type(exc).__name__}: {exc}"
            k += 1
            sleep = start + k * period - time.perf_counter()
            if sleep > 0:
                time.sleep(sleep)
        cpu = time.process_time() - cpu0
        stream.close()
        client.delete(sid)
    return {"lat": lat, "errors": errors, "cpu_s": cpu, "failed": first_error and f"a step failed: {first_error}"}


def _run_load(controllers: _Controllers, tmp: Path, cell_name: str, n_sessions: int, duration: float, record: bool, workers: int, status,  # noqa: ANN001
              spread: bool = False) -> dict:
    """``n_sessions`` controllers (a process of ``controllers`` each) against one fresh
    service. All step at the same instants (every session's step arrives at once: the worst
    case for the latency), or with ``spread`` controller i starts i/n of a period later
    (independent cells' clocks, in the most even phases)."""
    from clients.local_service import stop_service

    what = f"{workers} session process{'es' if workers > 1 else ''}, recording {'on' if record else 'off'}"
    status(f"starting the service ({what})")
    start_in = 3.0 + 0.25 * n_sessions  # every session created first (the pool's processes are warm)
    # the sessions wait for the common start without a step: the watchdog must outlast that wait
    env = {"SERVOPLAN_MAX_SESSIONS": str(max(16, n_sessions + 4)), "SERVOPLAN_WATCHDOG_S": f"{start_in + 30.0:g}"}
    proc, url = start_local_service(tmp, record, workers, env=env)
    try:
        status(f"{n_sessions} cell controllers at {RATE:.0f} Hz for {duration:.0f} s ({what})")
        pool = controllers.get(n_sessions)  # a larger pool is spawned and warm before the start is set
        start_at = time.time() + start_in
        phase = [i / (n_sessions * RATE) if spread else 0.0 for i in range(n_sessions)]
        jobs = [pool.apply_async(_cell_controller, (url, cell_name, i, start_at + phase[i], duration, RATE)) for i in range(n_sessions)]
        time.sleep(max(0.0, start_at - time.time()))
        cpu0 = tree_cpu_s(proc.pid)
        got = [j.get(timeout=duration + 120) for j in jobs]
        service_cpu = tree_cpu_s(proc.pid) - cpu0  # the window plus the controllers' last answers and deletes: a slight overcount
    finally:
        stop_service(proc)
    lat = np.concatenate([np.asarray(g["lat"], dtype=float) for g in got]) if got else np.zeros(0)
    steps = max(1, len(lat))
    return {"lat": lat, "errors": sum(g["errors"] for g in got), "asked": n_sessions * RATE * duration, "n": n_sessions, "duration": duration,
            "what": what, "spread": spread, "service_ms": service_cpu * 1e3 / steps, "client_ms": sum(g["cpu_s"] for g in got) * 1e3 / steps,
            "failed": sorted({g["failed"] for g in got if g.get("failed")})}


def _holds(run: dict) -> bool:
    lat = run["lat"]
    return bool(len(lat) and run["errors"] == 0 and np.sum(lat > DEADLINE_MS) == 0 and len(lat) >= 0.97 * run["asked"])


def _cpu_detail(run: dict) -> str:
    rate = run["n"] * RATE
    need = (run["service_ms"] + run["client_ms"]) * rate / 1e3
    return (f"per step: service {run['service_ms']:.2f} ms + cell controller {run['client_ms']:.2f} ms of CPU; at {run['n']} × {RATE:.0f} Hz = "
            f"{rate:.0f} steps/s that is {run['service_ms'] * rate / 1e3:.2f} + {run['client_ms'] * rate / 1e3:.2f} = {need:.2f} cores "
            f"of this machine's {os.cpu_count()} (measured at the rate achieved, {len(run['lat']) / run['duration']:.0f} steps/s)")


SPREAD = ", phases spread"  # the suffix of the spread run's figure names (bench.record looks them up)


def _figures(run: dict) -> list[Figure]:
    lat, n, duration = run["lat"], run["n"], run["duration"]
    achieved = len(lat) / duration
    asked = n * RATE
    sfx = SPREAD if run["spread"] else ""
    when = ("controller i steps i/n of a period after controller 0 (independent cells' clocks, evenly spread)" if run["spread"]
            else "every controller steps at the same instants (each period's steps arrive together: the worst case)")
    figures = [
        Figure(f"p99 step latency, {n} sessions at 30 Hz{sfx}", pct(lat, 99), "ms", 33.0,
               detail=f"{len(lat)} steps in {duration:.0f} s ({achieved:.0f} steps/s of {asked:.0f} asked); {n} controller processes on the WebSocket stream; "
                      f"{when}; service: {run['what']}; all on this machine"),
        Figure(f"p50 step latency, {n} sessions at 30 Hz{sfx}", pct(lat, 50), "ms"),
        Figure(f"deadlines missed (> 33 ms){sfx}", float(np.sum(lat > DEADLINE_MS)), "steps", 0.0, detail=f"of {len(lat)}"),
        Figure(f"errors{sfx}", float(run["errors"]), "requests", 0.0, detail="; ".join(run["failed"][:3])),
        Figure(f"throughput{sfx}", achieved, "steps/s", asked * 0.97, compare=">="),
    ]
    if run["spread"]:
        return figures
    return figures + [
        Figure("service CPU per step", run["service_ms"], "ms", detail="the service's processes (all threads, /proc schedstat) over the run, per answered step"),
        Figure("cell-controller CPU per step", run["client_ms"], "ms", detail="the controller processes' own CPU over their stepping windows, per step: the simulator's share of the machine"),
        Figure(f"CPU needed for {n} × 30 Hz", (run["service_ms"] + run["client_ms"]) * asked / 1e3, "cores", detail=_cpu_detail(run)),
    ]


def _largest(probe, cap: int, start: int = 1) -> tuple[int, list[int]]:  # noqa: ANN001
    """The largest n in 1..cap with probe(n) true, by doubling from ``start`` and then
    bisecting (a count that holds is taken to mean every smaller one does; when ``start``
    fails, the search bisects below it); also the counts tried, in order."""
    tried: list[int] = []

    def ok(n: int) -> bool:
        tried.append(n)
        return bool(probe(n))

    lo, n = 0, max(1, min(start, cap))
    while n <= cap and ok(n):
        lo, n = n, n * 2
    if n <= cap:
        hi = n
    elif lo == cap or ok(cap):
        return cap, tried
    else:
        hi = cap
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if ok(mid):
            lo = mid
        else:
            hi = mid
    return lo, tried


def _sweep(ctx: BenchContext, quick: bool, workers: int, start: int) -> list[Figure]:
    """The budget's run (24 sessions, recording off) against ``servoplan serve --workers
    workers``, with every session stepping at the same instants and again with their phases
    spread over the period, then, with and without recording, the largest session count
    that holds (same instants)."""
    cell = ctx.cell()
    duration = 4.0 if quick else 10.0
    sweep_s = 3.0 if quick else 6.0
    n_main = 8 if quick else 24
    cap = 8 if quick else 48
    results: dict[tuple[int, bool], dict] = {}
    controllers = _Controllers()
    try:
        with tempfile.TemporaryDirectory() as tmpd:
            tmp = Path(tmpd)
            (tmp / "roadmaps").mkdir()
            main = _run_load(controllers, tmp, cell.name, n_main, duration, False, workers, ctx.status)
            spread = _run_load(controllers, tmp, cell.name, n_main, duration, False, workers, ctx.status, spread=True)
            largest: dict[bool, int] = {}
            tried: dict[bool, list[int]] = {}
            for record in (False, True):
                def probe(n: int, record: bool = record) -> bool:
                    if (n, record) not in results:
                        results[(n, record)] = _run_load(controllers, tmp, cell.name, n, sweep_s, record, workers, ctx.status)
                    return _holds(results[(n, record)])

                largest[record], tried[record] = _largest(probe, cap, 1 if quick else start)
    finally:
        controllers.close()
    figures = _figures(main) + _figures(spread)
    for record in (False, True):
        n = largest[record]
        at = results.get((n, record))
        fails = [m for m in tried[record] if not _holds(results[(m, record)])]
        first_fail = results.get((min(fails), record)) if fails else None
        parts = [f"tried {', '.join(map(str, tried[record]))} ({sweep_s:.0f} s each); holds = 0 late, 0 errors, >= 97 % of the asked steps"]
        if at is not None:
            parts.append(f"at {n}: p99 {pct(at['lat'], 99):.1f} ms; {_cpu_detail(at)}")
        if first_fail is not None:
            why = f"{int(np.sum(first_fail['lat'] > DEADLINE_MS))} late, {first_fail['errors']} errors" + "".join(f" ({f})" for f in first_fail["failed"][:2])
            parts.append(f"at {first_fail['n']} (fails): p99 {pct(first_fail['lat'], 99):.1f} ms, {why}; {_cpu_detail(first_fail)}")
        name = "same, recording on" if record else "largest 30 Hz session count that holds"  # the names bench.record looks up
        figures.append(Figure(name, n, "sessions", detail="; ".join(parts) + ("; every session recorded to .rrd" if record else "")))
    return figures


@section("load", "24 sessions at 30 Hz against the default service (one process), and the largest count that holds")
def bench_load(ctx: BenchContext, quick: bool) -> list[Figure]:
    """Cell controllers, each its own process with its own connection (the WebSocket
    stream) and simulated camera (module docstring), step their sessions at 30 Hz for a
    fixed time against ``servoplan serve`` as it starts by default; client-side latency per
    step, deadlines missed (> 33 ms), errors, and the CPU per step of the service and of the
    controllers. Then, with and without recording, the largest session count that holds (0
    late, 0 errors, >= 97 % of the asked steps): doubling from 1, then bisecting. Bounded in
    count and time, 127.0.0.1 only. On this machine the controllers share the two cores with
    the service."""
    return _sweep(ctx, quick, 1, 1)


@section("load-workers", "24 sessions at 30 Hz against --workers 2, and the largest count that holds")
def bench_load_workers(ctx: BenchContext, quick: bool) -> list[Figure]:
    """``load`` against ``servoplan serve --workers 2`` (the sessions in two worker
    processes, module ``service.shards``): the deployment for loads beyond one core. The
    sweeps double from 8 (the default service's count is below that on this machine, so
    the smaller counts would only cost time; a failing 8 bisects below it)."""
    return _sweep(ctx, quick, 2, 8)
