"""``servoplan campaign``: randomized episodes, the same for every controller.

Each episode draws, from the campaign seed and its index ``i`` alone (``rng =
default_rng([seed, i])``, so episode ``i`` is the same in a 1- and a 100-episode campaign):

- a start configuration near the cell's (``q0 + N(0, 0.12 rad)`` per joint), by rejection
  sampling: a draw is kept only if every joint lies at least ``START_LIMIT_MARGIN`` inside
  its limits, the arm is clear of the collision margin by 1 cm (``CollisionWorld.distance``, self-collision
  included when the cell checks it) and every actual feature is in view 25 px inside the
  image with positive depth. Draws are never clipped onto the limits: a start on a limit
  would leave the realistic plant's vibration measuring joint-limit violations while the
  arm holds still, and would start the MPC inside its own limit inset;
- the controller's estimate of the target pose: the actual pose moved by up to ±3 cm per
  axis and turned by up to 15° about a random axis;
- the controller's camera: the real one with focal length off by up to ±5 % and the
  principal point off by up to ±10 px;
- pixel noise (0.3 px) and occasional feature dropout (1 % per point and frame).

The plant is the realistic one by default (``plant="realistic"``: the cell's
``[execution]``, latency, encoder error, 30 fps camera with one frame of delay,
quintic-PID at 1 kHz; ground truth on the executed 1 kHz motion); ``plant="ideal"``
executes q += dt·q̇ and tells the controller so.

Every controller runs the same episodes (``mpc``: online DCC; ``mpc-roadmap``: with the
cell's roadmap and its corridor; ``ibvs``: the baseline). Ground truth comes from the
simulated plant: convergence, steps, final error, smallest clearance (dense FCL),
violation counts, the inner loop's worst tracking error, and the certificate audit
(``sim.certificate_audit``: answers whose executed 1 kHz motion left their boxes count as
violations of kind ``certificate``; IBVS gives no certificate, so it has none to break). An episode ends unconverged after ``max_time_s`` simulated seconds
(``ceil(max_time_s / cell.mpc.dt)`` commands, the same time on a 10 Hz and a 100 Hz cell)
unless ``max_steps`` overrides it. Each (episode, controller) run is a pure task (``EpisodeTask``) mapped
over an executor: serial by default, a Dask cluster from the CLI (``clients.cluster``);
same seed, same rows, whatever runs them.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from scipy.spatial.transform import Rotation

from planner.cell import CameraSpec, Cell, Pose
from sim.episode import VIOLATION_COLUMNS

if TYPE_CHECKING:
    from planner.roadmap import Mapper

CONTROLLERS = ("mpc", "mpc-roadmap", "ibvs")
START_LIMIT_MARGIN = 0.1  # rad: start joints this far inside the limits (beyond the MPC's inset on the bundled cells)
MAX_TIME_S = 200.0  # simulated seconds per episode
START_TRIES = 2000


@dataclass(frozen=True)
class Episode:
    index: int
    q0: tuple[float, ...]
    estimate: Pose
    camera: CameraSpec
    seed: int


def _pose_string(R: np.ndarray) -> str:
    x, y, z = Rotation.from_matrix(R).as_euler("XYZ", degrees=True)  # intrinsic: R = Rx(x)·Ry(y)·Rz(z), the order Pose.rot reads
    return f"Rx({x:.6f}) Ry({y:.6f}) Rz({z:.6f})"


def draw_episodes(cell: Cell, n: int, seed: int, world: Any, limit_margin: float = START_LIMIT_MARGIN) -> list[Episode]:
    """Episodes ``0 .. n-1`` of campaign ``seed`` (see the module docstring); episode ``i``
    depends on ``(seed, i)`` only. Raises ``RuntimeError`` naming the episode if
    ``START_TRIES`` draws give no valid start (a cell whose start lies within
    ``limit_margin`` of a limit on every draw, or with the target out of view)."""
    from controller.camera import Camera
    from controller.image_model import ImageModel
    from planner.transforms import inv_transform

    robot = world.robot
    actual = cell.target.actual or cell.target.estimate
    bTo = actual.matrix()
    real_cam = cell.actual_camera or cell.camera
    real_model = ImageModel(robot, Camera.from_config(real_cam), inv_transform(real_cam.mount.matrix()), bTo, cell.target.points)
    umin, umax, vmin, vmax = real_cam.bounds
    if not (math.isfinite(limit_margin) and limit_margin >= 0.0 and np.all(robot.upper - robot.lower > 2.0 * limit_margin)):
        raise ValueError(f"limit_margin must be finite, >= 0 and less than half of every joint range, got {limit_margin}")
    lo, hi = robot.lower + limit_margin, robot.upper - limit_margin
    out = []
    for i in range(n):
        rng = np.random.default_rng([seed, i])
        for _ in range(START_TRIES):
            q = cell.q0 + rng.normal(0.0, 0.12, robot.dof)
            if not (np.all(q > lo) and np.all(q < hi)):
                continue
            uv = real_model.features(q)
            m = 25.0
            if (np.all((uv[:, 0] > umin + m) & (uv[:, 0] < umax - m) & (uv[:, 1] > vmin + m) & (uv[:, 1] < vmax - m))
                    and np.all(real_model.depths(q) > 0.05) and world.distance(q) > cell.collision.margin + 0.01):
                break
        else:
            raise RuntimeError(f"episode {i}: no start configuration {limit_margin} rad inside the joint limits, clear of collision and with the target in view in {START_TRIES} draws")
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        angle = np.radians(rng.uniform(0.0, 15.0))
        R = bTo[:3, :3] @ Rotation.from_rotvec(axis * angle).as_matrix()
        estimate = Pose(xyz=(bTo[:3, 3] + rng.uniform(-0.03, 0.03, 3)).tolist(), rot=_pose_string(R))
        camera = real_cam.model_copy(update={
            "f": real_cam.f * (1.0 + rng.uniform(-0.05, 0.05)),
            "u0": real_cam.u0 + rng.uniform(-10.0, 10.0),
            "v0": real_cam.v0 + rng.uniform(-10.0, 10.0),
            "mount": cell.camera.mount,
        })
        out.append(Episode(i, tuple(q.tolist()), estimate, camera, int(rng.integers(0, 2**31))))
    return out


# ------------------------------------------------------------------ workers
_W: dict[str, Any] = {}


def _init(cell: Cell, roadmap: Any, key: tuple[str, ...]) -> None:
    from planner.collision import CollisionWorld

    _W["cell"] = cell
    _W["world"] = CollisionWorld.from_cell(cell)
    _W["roadmap"] = roadmap
    _W["key"] = key


class EpisodeTask:
    """Pure: (episode, controller) -> its result row (``run_one``), from the cell, the
    roadmap and the episode settings it carries. The episode's own seed drives its noise,
    so a run repeats exactly in any process, in any order, and again after a lost worker.
    The collision world is built once per process and cell."""

    def __init__(self, cell: Cell, roadmap: Any, max_steps: int, noise_px: float, dropout: float, plant: str = "realistic", history: bool = False) -> None:
        import hashlib

        from planner.roadmap import ARRAYS, _checksum

        self.cell = cell
        self.roadmap = roadmap
        self.max_steps, self.noise_px, self.dropout = int(max_steps), float(noise_px), float(dropout)
        self.plant = plant
        self.history = bool(history)
        rm_sum = _checksum({n: getattr(roadmap, n) for n in ARRAYS}) if roadmap is not None else ""
        # the whole cell, [mpc] and its tuning included: two campaigns in one process that differ only there must not share a worker's cell
        dump = hashlib.sha256(cell.model_dump_json().encode()).hexdigest()
        self.key = (cell.content_hash(), cell.robot_hash(), dump, rm_sum)

    def __call__(self, job: tuple[Episode, str]) -> dict[str, Any]:
        if _W.get("key") != self.key:
            _init(self.cell, self.roadmap, self.key)
        ep, controller = job
        return run_one(ep, controller, self.max_steps, self.noise_px, self.dropout, self.plant, keep_history=self.history)


def run_one(ep: Episode, controller: str, max_steps: int, noise_px: float, dropout: float, plant_kind: str = "realistic", keep_history: bool = False) -> dict[str, Any]:
    from controller.ibvs import IbvsController
    from controller.mpc_servo import MpcServo
    from controller.task import ServoTask
    from planner.dcc import Dcc
    from planner.ik import goal_configuration
    from planner.regions import Regions
    from sim.episode import run_episode
    from sim.plant import controller_cell, make_plant

    cell: Cell = _W["cell"]
    world = _W["world"]
    target = cell.target.model_copy(update={"estimate": ep.estimate, "actual": cell.target.actual or cell.target.estimate})
    believed = cell.model_copy(update={"camera": ep.camera, "target": target, "actual_camera": cell.actual_camera or cell.camera})
    believed = controller_cell(believed, plant_kind)
    task = ServoTask.from_cell(believed, world)
    if controller == "ibvs":
        ctrl: Any = IbvsController(task)
    else:
        roadmap = _W["roadmap"] if controller == "mpc-roadmap" else None
        goal = None
        if roadmap is not None:
            try:
                goal = goal_configuration(believed, robot=world.robot, world=world, prefer=np.array(ep.q0)).q
            except ValueError:
                goal = None
        ctrl = MpcServo(task, regions=Regions(Dcc(world), roadmap, grown=_W.get("grown", {}).get(controller)), goal_q=goal)
    plant = make_plant(believed, plant_kind, world=world, q0=np.array(ep.q0), noise_px=noise_px, dropout=dropout, seed=ep.seed)
    res = run_episode(ctrl, plant, max_steps=max_steps)
    if not keep_history:
        res.pop("history", None)
    v = res["violations"]
    res.update(episode=ep.index, controller=controller, success=bool(res["converged"] and not any(v.values())))
    return res


# ------------------------------------------------------------------ campaign
def run_campaign(
    cell: Cell,
    episodes: int,
    seed: int,
    controllers: list[str],
    out_dir: Path | None,
    roadmap_path: Path | None,
    executor: Mapper | None = None,
    max_steps: int | None = None,
    noise_px: float = 0.3,
    dropout: float = 0.01,
    progress: Any = None,
    plant: str = "realistic",
    max_time_s: float = MAX_TIME_S,
    tuning: str | None = None,
) -> dict[str, Any]:
    """Every controller on the same ``episodes`` episodes; ``executor`` maps the runs
    (``planner.roadmap.Mapper``: serial ``map`` by default, or ``clients.cluster``'s Dask one).
    With ``out_dir``, ``episodes.jsonl`` receives each row as it arrives, in job order
    (episode-major), so an interrupted campaign leaves its completed prefix there
    (``summarize(rows, controllers)`` of its first k episodes is that prefix's summary).
    Each episode runs for at most ``max_steps`` commands, by default
    ``ceil(max_time_s / cell.mpc.dt)``. ``tuning`` names one of the cell's
    ``[mpc.tunings]`` for the MPC controllers (``None``: the cell's ``[mpc]``); the summary
    records it (``tuning``) and the MPC parameters that ran (``mpc``)."""
    from planner.collision import CollisionWorld
    from planner.roadmap import Roadmap
    from sim.episode import json_safe
    from sim.plant import PLANTS

    if plant not in PLANTS:
        raise ValueError(f"unknown plant {plant!r}; choose from {', '.join(PLANTS)}")
    unknown = [c for c in controllers if c not in CONTROLLERS]
    if unknown:
        raise ValueError(f"unknown controller(s) {unknown}; choose from {', '.join(CONTROLLERS)}")
    if max_steps is None:
        if not (math.isfinite(max_time_s) and max_time_s > 0.0):
            raise ValueError(f"max_time_s must be a positive number of seconds, got {max_time_s}")
        max_steps = int(math.ceil(max_time_s / cell.mpc.dt - 1e-9))
    elif max_steps < 1:
        raise ValueError(f"max_steps must be >= 1, got {max_steps}")
    cell = cell.with_tuning(tuning)
    world = CollisionWorld.from_cell(cell)
    eps = draw_episodes(cell, episodes, seed, world)
    roadmap = Roadmap.load(roadmap_path, cell) if roadmap_path else None
    task = EpisodeTask(cell, roadmap, max_steps, noise_px, dropout, plant)
    rows: list[dict[str, Any]] = []
    jobs = [(ep, c) for ep in eps for c in controllers]
    partial = None
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
        partial = open(out_dir / "episodes.jsonl", "w")
    try:
        for row in (executor or map)(task, jobs):
            rows.append(row)
            if partial is not None:
                partial.write(json.dumps(json_safe(row)) + "\n")
                partial.flush()
            if progress is not None:
                progress(len(rows), len(jobs))
    finally:
        if partial is not None:
            partial.close()
    rows.sort(key=lambda r: (r["episode"], controllers.index(r["controller"])))
    summary = summarize(rows, controllers)
    summary.update(cell=cell.name, episodes=episodes, seed=seed, max_steps=max_steps, max_time_s=max_steps * cell.mpc.dt, plant=rows[0]["plant"] if rows else {"kind": plant},
                   tuning=tuning or "default", mpc={k: getattr(cell.mpc, k) for k in ("Np", "Nc", "dt", "Q", "W", "fov_margin_px", "converged_px", "max_iter")})
    if out_dir is not None:
        write_outputs(rows, summary, out_dir)
    return {"summary": summary, "rows": rows}


def summarize(rows: list[dict[str, Any]], controllers: list[str]) -> dict[str, Any]:
    """Per controller: ``successes`` (converged with no violation of any kind) and
    ``median_steps_to_converge`` / ``median_time_to_converge_s`` over those successes;
    ``converged`` (the true error within tolerance at the end, violations or not) and
    ``median_steps_converged`` / ``median_time_converged_s`` over every converged episode,
    so a controller that converges with violations (IBVS on the PID loop) still has a
    time to converge to compare with; the violation counts, clearance and endings."""
    out: dict[str, Any] = {"controllers": {}}
    for c in controllers:
        mine = [r for r in rows if r["controller"] == c]
        ok = [r for r in mine if r["success"]]
        conv = [r for r in mine if r["converged"]]
        viol = {k: int(sum(r["violations"].get(k, 0) for r in mine)) for k in VIOLATION_COLUMNS}
        clear = [r["min_clearance_m"] for r in mine if r["min_clearance_m"] is not None and math.isfinite(r["min_clearance_m"])]
        out["controllers"][c] = {
            "episodes": len(mine),
            "successes": len(ok),
            "success_rate": len(ok) / max(len(mine), 1),
            "episodes_with_violations": sum(1 for r in mine if any(r["violations"].values())),
            "violations": viol,
            "min_clearance_m": min(clear) if clear else None,
            "max_velocity_ratio": max((r["max_velocity_ratio"] for r in mine), default=None),
            "max_tracking_error_rad": max((r["max_tracking_error_rad"] for r in mine if r.get("max_tracking_error_rad") is not None), default=None),
            "max_tracking_ratio": max((r["max_tracking_ratio"] for r in mine if r.get("max_tracking_ratio") is not None), default=None),
            "certified_answers": sum(r.get("certificate", {}).get("certified_answers", 0) for r in mine),
            "worst_certificate_excursion_rad": max((r.get("certificate", {}).get("worst_excursion_rad", 0.0) for r in mine), default=None),
            "median_steps_to_converge": float(np.median([r["steps"] for r in ok])) if ok else None,
            "median_time_to_converge_s": float(np.median([r["time_s"] for r in ok])) if ok else None,
            "converged": len(conv),
            "median_steps_converged": float(np.median([r["steps"] for r in conv])) if conv else None,
            "median_time_converged_s": float(np.median([r["time_s"] for r in conv])) if conv else None,
            "median_final_error_px": float(np.median([r["final_error_px"] for r in mine])) if mine else None,
            "reasons": {k: sum(1 for r in mine if r["reason"] == k) for k in sorted({r["reason"] for r in mine})},
        }
    return out


def write_outputs(rows: list[dict[str, Any]], summary: dict[str, Any], out_dir: Path) -> None:
    import json

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from sim.episode import json_safe

    out_dir.mkdir(parents=True, exist_ok=True)
    fields = ["episode", "controller", "success", "converged", "reason", "steps", "time_s", "final_error_px", "min_clearance_m",
              *VIOLATION_COLUMNS]
    with open(out_dir / "episodes.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=fields)
        w.writeheader()
        for r in rows:
            w.writerow({**{k: r.get(k) for k in fields[:9]}, **r["violations"]})
    (out_dir / "summary.json").write_text(json.dumps(json_safe(summary), indent=2) + "\n")
    names = list(summary["controllers"])
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4))
    rates = [summary["controllers"][c]["success_rate"] * 100 for c in names]
    a1.bar(names, rates, color=["tab:blue", "tab:green", "tab:red"][: len(names)])
    a1.set_ylabel("success [%] (converged, no violation)")
    a1.set_ylim(0, 100)
    for c in names:
        vals = [r["min_clearance_m"] * 1000 for r in rows if r["controller"] == c and r["min_clearance_m"] is not None and math.isfinite(r["min_clearance_m"])]
        if vals:
            a2.hist(vals, bins=20, alpha=0.5, label=c)
    a2.axvline(0, color="r", ls="--")
    a2.set_xlabel("smallest clearance along the executed motion [mm]")
    a2.set_ylabel("episodes")
    a2.legend()
    fig.suptitle(f"campaign {summary.get('cell', '')}: {summary.get('episodes', '')} episodes, seed {summary.get('seed', '')}")
    fig.tight_layout()
    fig.savefig(out_dir / "campaign.png", dpi=110)
    plt.close(fig)


# ------------------------------------------------------------- grown regions
def run_grow_comparison(
    cell: Cell,
    episodes: int,
    seed: int,
    controllers: list[str],
    roadmap_path: Path | None,
    capacity: int | None = None,
    progress: Any = None,
    max_steps: int | None = None,
    max_time_s: float = MAX_TIME_S,
    noise_px: float = 0.3,
    dropout: float = 0.01,
    plant: str = "realistic",
    rows_out: Path | None = None,
) -> dict[str, Any]:
    """Does a store of grown regions (``planner.grown_regions``) shorten later episodes?

    Every MPC controller runs each episode twice, serially in this process, in episode
    order: without a store, then with its controller's store, which all its episodes share
    (episode i sees the boxes episodes 0 .. i-1 certified, and its own). The two runs of an
    episode follow each other, so the machine's load is alike for both. Serial because a
    store is one process's memory: Dask workers would each grow their own and the result
    would depend on which worker ran which episode. Per controller and variant: the
    campaign summary (``summarize``), the steps, wall time and controller time per step of
    every episode, their medians, and the store at the end. ``rows_out``: a JSON-lines file
    that receives every run's row (with ``variant``) as it finishes."""
    import time

    from sim.episode import json_safe

    from planner.collision import CollisionWorld
    from planner.dcc import Dcc
    from planner.grown_regions import DEFAULT_CAPACITY, GrownRegions, scene_certificate
    from planner.roadmap import Roadmap

    mpcs = [c for c in controllers if c != "ibvs"]
    unknown = [c for c in mpcs if c not in CONTROLLERS]
    if unknown or not mpcs:
        raise ValueError(f"grown regions need MPC controllers (mpc, mpc-roadmap), got {controllers}")
    if max_steps is None:
        max_steps = int(math.ceil(max_time_s / cell.mpc.dt - 1e-9))
    world = CollisionWorld.from_cell(cell)
    cert = scene_certificate(Dcc(world))
    capacity = capacity or DEFAULT_CAPACITY
    stores = {c: GrownRegions(cert, world.robot.lower, world.robot.upper, capacity) for c in mpcs}
    roadmap = Roadmap.load(roadmap_path, cell) if roadmap_path else None
    task = EpisodeTask(cell, roadmap, max_steps, noise_px, dropout, plant)
    rows: dict[str, list[dict[str, Any]]] = {"without": [], "with": []}
    total = 2 * episodes * len(mpcs)
    partial = open(rows_out, "w") if rows_out is not None else None
    try:
        for ep in draw_episodes(cell, episodes, seed, world):
            for c in mpcs:
                for variant in ("without", "with"):
                    _W["grown"] = {c: stores[c]} if variant == "with" else {}
                    t0 = time.perf_counter()
                    row = task((ep, c))
                    row.update(wall_s=time.perf_counter() - t0, variant=variant)
                    rows[variant].append(row)
                    if partial is not None:
                        partial.write(json.dumps(json_safe(row)) + "\n")
                        partial.flush()
                    if progress is not None:
                        progress(len(rows["without"]) + len(rows["with"]), total)
    finally:
        _W.pop("grown", None)
        if partial is not None:
            partial.close()
    out = grow_summary(rows["without"] + rows["with"], {c: stores[c].describe() for c in mpcs})
    out.update(cell=cell.name, episodes=episodes, seed=seed, capacity=capacity, max_steps=max_steps, scene_certificate=cert[:12],
               plant=rows["with"][0]["plant"] if rows["with"] else {"kind": plant})
    return out


def grow_summary(rows: list[dict[str, Any]], stores: dict[str, Any] | None = None) -> dict[str, Any]:
    """``run_grow_comparison``'s comparison from its rows (each with ``variant`` "without" or
    "with", ``wall_s``), e.g. the completed prefix in its ``rows_out`` file: per controller
    and variant the summary, per-episode steps, wall and controller time and their medians,
    over the episodes both variants completed."""
    out: dict[str, Any] = {"controllers": {}}
    for c in dict.fromkeys(r["controller"] for r in rows):
        both = {v: {r["episode"]: r for r in rows if r["controller"] == c and r["variant"] == v} for v in ("without", "with")}
        eps = sorted(set(both["without"]) & set(both["with"]))
        entry: dict[str, Any] = {"episodes_compared": len(eps)}
        for variant, got in both.items():
            mine = [got[e] for e in eps]
            entry[variant] = {
                **summarize(mine, [c])["controllers"][c],
                "steps": [int(r["steps"]) for r in mine],
                "wall_s": [round(float(r["wall_s"]), 3) for r in mine],
                "controller_ms_per_step": [round(float(r["ms_per_step"]["controller"]), 3) for r in mine],
                "median_steps": float(np.median([r["steps"] for r in mine])) if mine else None,
                "median_wall_s": float(np.median([r["wall_s"] for r in mine])) if mine else None,
                "median_controller_ms_per_step": float(np.median([r["ms_per_step"]["controller"] for r in mine])) if mine else None,
                "store": (stores or {}).get(c) if variant == "with" else None,
            }
        a, b = np.array(entry["without"]["steps"]), np.array(entry["with"]["steps"])
        entry["episodes_shorter"], entry["episodes_longer"], entry["episodes_same"] = int((b < a).sum()), int((b > a).sum()), int((b == a).sum())
        out["controllers"][c] = entry
    return out


# ------------------------------------------------------------------ tool paths
def first_differing(rows: list[dict[str, Any]], controllers: list[str]) -> int | None:
    """The first episode whose controllers' ``sim.plots.outcome`` (converged / stalled /
    collided) is not the same for all of ``controllers``; None if there is none."""
    from sim.plots import outcome

    by_ep: dict[int, dict[str, str]] = {}
    for r in rows:
        if r["controller"] in controllers:
            by_ep.setdefault(r["episode"], {})[r["controller"]] = outcome(r)
    for k in sorted(by_ep):
        if len(by_ep[k]) == len(controllers) and len(set(by_ep[k].values())) > 1:
            return k
    return None


def trace_episode(
    cell: Cell,
    episode: int,
    seed: int,
    controllers: list[str],
    roadmap_path: Path | None,
    max_steps: int,
    noise_px: float = 0.3,
    dropout: float = 0.01,
    plant: str = "realistic",
    executor: Mapper | None = None,
    tuning: str | None = None,
) -> dict[str, dict[str, Any]]:
    """Episode ``episode`` of campaign ``seed`` run again for each controller with its
    history kept (``run_episode``'s, ``camera_xyz`` included): the same run as the
    campaign's row (same episode draw, same episode seed), {controller: result}."""
    from planner.collision import CollisionWorld
    from planner.roadmap import Roadmap

    if episode < 0:
        raise ValueError(f"episode must be >= 0, got {episode}")
    if "mpc-roadmap" in controllers and roadmap_path is None:
        raise ValueError("mpc-roadmap needs the cell's roadmap (roadmap_path)")
    cell = cell.with_tuning(tuning)
    ep = draw_episodes(cell, episode + 1, seed, CollisionWorld.from_cell(cell))[episode]
    roadmap = Roadmap.load(roadmap_path, cell) if roadmap_path else None
    task = EpisodeTask(cell, roadmap, max_steps, noise_px, dropout, plant, history=True)
    return {r["controller"]: r for r in (executor or map)(task, [(ep, c) for c in controllers])}


def goal_camera_xyz(cell: Cell) -> Any:
    """The desired camera position in the base frame (actual target · desired oTc), None
    when the cell gives desired features instead of a camera pose."""
    if cell.desired.camera_pose is None:
        return None
    bTo = (cell.target.actual or cell.target.estimate).matrix()
    return (bTo @ cell.desired.camera_pose.matrix())[:3, 3]


def paths_figure(cell: Cell, runs: dict[str, dict[str, Any]], path: Path, episode: int, seed: int) -> Path:
    """``sim.plots.plot_tool_paths`` of ``trace_episode``'s runs, titled with the cell, episode and seed."""
    from sim.plots import plot_tool_paths

    return plot_tool_paths(cell, runs, path, goal_camera_xyz(cell), f"{cell.name}, episode {episode} of seed {seed}")
