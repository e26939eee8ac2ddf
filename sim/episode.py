"""The simulated cell controller, in-process: a controller against the plant, one episode.

    measure → controller.step(q, features, t) → apply(q̇, dt) → …

``run_episode`` works with any controller object that has ``.step(q, features, t,
features_t) -> StepResult`` (``features_t``: the frame's capture time, as a camera
timestamps it), ``.reset()`` (and, for the report, ``.name``). It ends when

- the controller says ``converged``: the episode counts as converged only if the *true*
  mean pixel error (noise-free, through the actual camera) is also below
  ``tolerance_factor`` × ``cell.mpc.converged_px`` (default 2×); otherwise it ends
  unconverged with reason ``"false_convergence"``;
- the controller answers ``stopped`` for ``stop_patience`` consecutive steps (the
  stop's reason is recorded; stops shorter than that are executed as q̇ = 0 and time
  goes on, so a controller can recover);
- ``max_steps`` commands have been executed (reason ``"max_steps"``).

``servoplan sim CELL`` (no ``--url``) is ``sim_command`` here.
"""

from __future__ import annotations

import importlib
import json
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from controller.step import MOVING, StepResult
from sim.certificate_audit import CERTIFICATE, CertificateAudit
from sim.plant import VIOLATION_KINDS, Plant

CONTROLLERS = ("mpc", "ibvs")
VIOLATION_COLUMNS = (*VIOLATION_KINDS, CERTIFICATE)  # an episode's violation kinds: the plant's, then the audit's
DEFAULT_MAX_TIME_S = 180.0  # simulated time when max_steps is not given


class ControllerUnavailable(RuntimeError):
    """The named controller's module is not there (yet)."""


def make_controller(name: str, task: Any, **kw: Any) -> Any:
    """``"ibvs"`` → ``IbvsController(task, **kw)``; ``"mpc"`` → ``controller.mpc_servo.MpcServo(task, **kw)``."""
    if name == "ibvs":
        from controller.ibvs import IbvsController

        return IbvsController(task, **kw)
    if name == "mpc":
        try:
            mod = importlib.import_module("controller.mpc_servo")
        except ModuleNotFoundError as exc:
            if exc.name not in ("controller.mpc_servo", "controller"):
                raise
            raise ControllerUnavailable("the MPC controller is not available: module controller.mpc_servo is missing") from None
        cls = getattr(mod, "MpcServo", None)
        if cls is None:
            raise ControllerUnavailable("the MPC controller is not available: controller.mpc_servo has no MpcServo")
        return cls(task, **kw)
    raise ValueError(f"unknown controller {name!r}; choose one of {', '.join(CONTROLLERS)}")


def run_episode(
    controller: Any,
    plant: Plant,
    max_steps: int | None = None,
    on_step: Callable[[int, StepResult, Plant], None] | None = None,
    *,
    stop_patience: int = 20,
    tolerance_factor: float = 2.0,
    reset: bool = True,
) -> dict[str, Any]:
    """Run one episode; returns ``plant.summary(converged)`` plus ``reason``, ``controller``,
    ``controller_error_px`` (the last error the controller reported), ``ms_per_step``
    (controller and plant wall time) and ``history``: per controller step ``t`` (k,),
    ``q`` (k, dof), ``qdot`` (k, dof), ``features`` (k, n, 2) as measured,
    ``true_features`` (k, n, 2), ``error_px`` (controller's), ``true_error_px``,
    ``true_q`` (k, dof: the plant's configuration when measured) and ``camera_xyz`` (k, 3:
    the real camera's position in the base frame there), ``status`` and ``reason`` (lists of str).

    Every answer with ``boxes`` is audited against the executed samples
    (``sim.certificate_audit``): ``violations["certificate"]`` counts the answers whose
    executed motion left their boxes, and ``certificate`` gives the details (answers
    certified and breached, samples outside, worst excursion in rad)."""
    if reset:
        controller.reset()
    if max_steps is None:
        max_steps = int(math.ceil(DEFAULT_MAX_TIME_S / plant.dt))
    hist: dict[str, list] = {k: [] for k in ("t", "q", "qdot", "features", "true_features", "error_px", "true_error_px", "true_q", "camera_xyz", "status", "reason")}
    converged = False
    reason = "max_steps"
    stopped_run = 0
    last_error = float("nan")
    t_ctrl = t_plant = 0.0
    k = 0
    audit = CertificateAudit(plant.q_latency, plant.t, plant.q)
    while True:
        q, features, t = plant.measure()
        t0 = time.perf_counter()
        result = controller.step(q, features, t, plant.frame_time)
        t_ctrl += time.perf_counter() - t0
        audit.answer(t, result.boxes, result.valid_until)
        last_error = float(result.error_px)
        true_err = plant.true_error_px()
        hist["t"].append(t)
        hist["q"].append(q)
        hist["qdot"].append(np.asarray(result.qdot, dtype=float))
        hist["features"].append(features)
        hist["true_features"].append(plant.true_features())
        hist["error_px"].append(last_error)
        hist["true_error_px"].append(true_err)
        hist["true_q"].append(plant.q.copy())
        hist["camera_xyz"].append(plant.model.camera_pose_batch(plant.q[None])[0, :3, 3])
        hist["status"].append(result.status)
        hist["reason"].append(result.reason)
        if on_step is not None:
            on_step(k, result, plant)
        k += 1
        if result.status == "converged":
            if true_err < tolerance_factor * plant.converged_px:
                converged, reason = True, "converged"
            else:
                reason = "false_convergence"
            break
        if result.status == "stopped":
            stopped_run += 1
            if stopped_run >= stop_patience:
                reason = result.reason or "stopped"
                break
        else:
            stopped_run = 0
        if plant.steps >= max_steps:
            reason = "max_steps"
            break
        t0 = time.perf_counter()
        plant.apply(result.qdot, plant.dt, q_ref=result.q_ref if result.status in MOVING else None)
        t_plant += time.perf_counter() - t0
        audit.executed(*plant.last_path[:2])
    out = plant.summary(converged)
    cert = audit.result()
    out["violations"][CERTIFICATE] = cert.breached
    out["certificate"] = {"certified_answers": cert.certified, "breached_answers": cert.breached,
                          "samples_outside": cert.samples_outside, "worst_excursion_rad": cert.worst_excursion_rad}
    out["reason"] = reason
    out["controller"] = getattr(controller, "name", type(controller).__name__)
    out["controller_error_px"] = last_error
    out["ms_per_step"] = {"controller": 1e3 * t_ctrl / max(k, 1), "plant": 1e3 * t_plant / max(plant.steps, 1)}
    out["history"] = {
        key: (list(vals) if key in ("status", "reason") else np.asarray(vals, dtype=float)) for key, vals in hist.items()
    }
    return out


def json_safe(obj: Any) -> Any:
    """Plain JSON: non-finite floats become null, numpy scalars and arrays become Python."""
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return json_safe(obj.tolist())
    if isinstance(obj, (np.bool_, bool)):
        return bool(obj)
    if isinstance(obj, (np.integer, int)):
        return int(obj)
    if isinstance(obj, (np.floating, float)):
        return float(obj) if math.isfinite(obj) else None
    return obj


def episode_ok(summary: dict[str, Any]) -> bool:
    """Converged with no violation of any kind."""
    return bool(summary["converged"]) and not any(summary["violations"].values())


def sim_command(
    console: Any,
    cell_name: str,
    *,
    controller: str = "mpc",
    json_out: Path | None = None,
    max_steps: int | None = None,
    noise_px: float = 0.0,
    seed: int = 0,
    tracking: str = "ideal",
    plant: str = "realistic",
    delay_steps: int = 0,
    dropout: float = 0.0,
    url: str | None = None,
    token: str | None = None,
    roadmap: str | None = None,
    plot_dir: Path | None = None,
    tuning: str | None = None,
) -> int:
    """``servoplan sim CELL``: 0 when converged with zero violations, 1 otherwise, 2 for a
    usage problem (bad cell, unavailable controller, unreachable service).

    In-process by default; with ``url`` the controller is a session of the service there
    (``clients.client.RemoteServo``), created from the cell (by name when it is a bundled
    one, else inline) and ``roadmap`` (default: a loaded roadmap whose cell hash matches,
    if any; ``"none"``: no roadmap), deleted at the end; the summary adds ``session_id``.
    ``tuning`` names one of the cell's ``[mpc.tunings]`` (in-process: the cell's ``[mpc]``
    with it in place; over REST: its fields as the session's MPC overrides)."""
    from rich.table import Table

    from controller.task import ServoTask
    from planner.cell import CellError, load_cell
    from sim.plant import controller_cell, make_plant

    try:
        cell = controller_cell(load_cell(cell_name), plant)
        overrides = cell.mpc.tunings[tuning].overrides() if tuning not in (None, "default") and tuning in cell.mpc.tunings else None
        cell = cell.with_tuning(tuning)
    except (CellError, ValueError) as exc:
        console.print(f"[bold red]error:[/] {exc}")
        return 2
    plant_kind = plant
    remote = None
    if url is not None:
        from clients.client import ServiceError

        try:
            ctrl = remote = remote_controller(cell, cell_name, url, token, roadmap, execution=None if plant_kind == "realistic" else cell.execution.model_dump(mode="json"), mpc=overrides)
        except ServiceError as exc:
            console.print(f"[bold red]error:[/] {exc}")
            return 2
    else:
        task = ServoTask.from_cell(cell)
        try:
            ctrl = make_controller(controller, task)
        except (ControllerUnavailable, ValueError) as exc:
            console.print(f"[bold red]error:[/] {exc}")
            return 2
    try:
        if plant_kind == "realistic":
            plant = make_plant(cell, "realistic", noise_px=noise_px, seed=seed, dropout=dropout)
        else:
            plant = Plant.from_cell(cell, noise_px=noise_px, seed=seed, tracking=tracking, delay_steps=delay_steps, dropout=dropout)
    except ValueError as exc:
        console.print(f"[bold red]error:[/] {exc}")
        return 2
    t0 = time.perf_counter()
    if remote is not None:
        from clients.client import ServiceError

        try:
            res = run_episode(ctrl, plant, max_steps=max_steps)
        except ServiceError as exc:
            console.print(f"[bold red]error:[/] the service failed the episode: {exc}")
            remote.client.close()
            return 2
        finally:
            try:
                remote.close()
            except ServiceError:
                pass
        remote.client.close()
    else:
        res = run_episode(ctrl, plant, max_steps=max_steps)
    wall = time.perf_counter() - t0
    summary = {k: v for k, v in res.items() if k != "history"}
    summary["cell"] = cell.name
    summary["tuning"] = tuning or "default"
    if remote is not None and remote.created is not None:
        summary["mpc"] = remote.created.get("mpc")  # what the service's session runs
    elif controller == "mpc":
        summary["mpc"] = {k: getattr(ctrl.mpc.s, k) for k in ("Np", "Nc", "dt", "Q", "W", "fov_margin_px", "max_iter")}
    summary["wall_s"] = wall
    if remote is not None:
        summary["session_id"] = remote.session_id
        summary["url"] = url
        summary["roadmap"] = remote.roadmap
    ok = episode_ok(summary)

    where = f" · session {summary['session_id']} at {url}" if remote is not None else ""
    table = Table(title=f"sim {cell.name} · {summary['controller']} · {plant_kind} plant · tracking {plant.tracking}{where}", show_header=False)
    verdict = "[bold green]yes[/]" if summary["converged"] else "[bold red]no[/]"
    table.add_row("converged", f"{verdict} ({summary['reason']})")
    table.add_row("steps", f"{summary['steps']}  ({summary['time_s']:.2f} s simulated, {wall:.2f} s wall)")
    table.add_row("final error (true)", f"{summary['final_error_px']:.3g} px")
    table.add_row("final error (controller)", f"{summary['controller_error_px']:.3g} px")
    mc = summary["min_clearance_m"]
    table.add_row("min clearance", "no obstacles" if not math.isfinite(mc) else f"{mc * 1e3:.1f} mm")
    viol = summary["violations"]
    table.add_row("violations", "  ".join(f"{k} {'[red]' if v else ''}{v}{'[/]' if v else ''}" for k, v in viol.items()))
    table.add_row("max |q̇| / limit", f"{summary['max_velocity_ratio']:.3f}")
    table.add_row("path length", f"{summary['path_length_rad']:.3f} rad")
    ms = summary["ms_per_step"]
    table.add_row("wall per step", f"controller {ms['controller']:.2f} ms, plant {ms['plant']:.2f} ms")
    if noise_px or delay_steps or dropout:
        table.add_row("disturbances", f"noise {noise_px} px, delay {delay_steps} frames, dropout {dropout:.0%}, seed {seed}")
    table.add_row("result", "[bold green]OK[/]" if ok else "[bold red]FAIL[/] (needs convergence and zero violations)")
    console.print(table)
    if json_out is not None:
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(json.dumps(json_safe(summary), indent=2) + "\n", encoding="utf-8")
    if plot_dir is not None:
        from controller.task import ServoTask
        from sim.plots import plot_episode

        files = plot_episode(res["history"], ServoTask.from_cell(cell), Path(plot_dir), cell.name)
        console.print("figures: " + ", ".join(str(f) for f in files))
    return 0 if ok else 1


def remote_controller(cell: Any, cell_name: str, url: str, token: str | None, roadmap: str | None = None, execution: dict[str, Any] | None = None,
                      mpc: dict[str, Any] | None = None) -> Any:
    """A ``RemoteServo`` on the service at ``url`` for ``cell`` (``mpc``: the session's MPC overrides); its session is created by
    ``run_episode``'s ``reset()``. Raises ``ServiceError`` when the service is unreachable
    or refuses."""
    from clients.client import RemoteServo, ServoClient
    from planner.cell import BUNDLED_CELLS

    client = ServoClient(url, token=token)
    try:
        client.health()
        if roadmap is None:
            want = cell.content_hash()
            roadmap = next((r["id"] for r in client.roadmaps() if r.get("cell_hash") == want), None)
        elif roadmap.lower() == "none":
            roadmap = None
    except Exception:
        client.close()
        raise
    payload = cell_name if cell_name in BUNDLED_CELLS else cell
    return RemoteServo(client, payload, roadmap=roadmap, q0=cell.q0, mpc=mpc, name="mpc", execution=execution)
