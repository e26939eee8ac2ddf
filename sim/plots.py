"""The paper's Figures 3-6 for one episode, as PNG files.

Fig. 3: feature trajectories in the image, initial view (o) and desired view (x).
Fig. 4: the camera's path in 3-D (base frame), with the target.
Fig. 5: joint angles against their limits.
Fig. 6: joint velocities against their limits.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from controller.task import ServoTask


def plot_episode(history: dict[str, Any], task: ServoTask, out_dir: Path, title: str = "") -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    t = np.asarray(history["t"])
    q = np.asarray(history["q"])
    qdot = np.asarray(history["qdot"])
    uv = np.asarray(history["true_features"])
    robot = task.robot
    paths = []

    fig, ax = plt.subplots(figsize=(7, 5.5))
    umin, umax, vmin, vmax = task.camera.bounds
    ax.add_patch(plt.Rectangle((umin, vmin), umax - umin, vmax - vmin, fill=False, ls="--", color="grey"))
    for j in range(uv.shape[1]):
        ax.plot(uv[:, j, 0], uv[:, j, 1], lw=1)
    ax.plot(uv[0, :, 0], uv[0, :, 1], "o", mfc="none", color="k", label="initial view")
    ax.plot(task.desired[:, 0], task.desired[:, 1], "x", color="r", ms=8, label="desired view")
    ax.set_xlim(umin - 20, umax + 20)
    ax.set_ylim(vmax + 20, vmin - 20)
    ax.set_xlabel("u [px]")
    ax.set_ylabel("v [px]")
    ax.set_aspect("equal")
    ax.legend(loc="lower right")
    ax.set_title(f"Fig. 3: feature trajectories {title}")
    paths.append(_save(fig, out_dir / "fig3_image.png"))

    cams = task.model.camera_pose_batch(q)[:, :3, 3]
    fig = plt.figure(figsize=(6.5, 5.5))
    ax3 = fig.add_subplot(projection="3d")
    ax3.plot(cams[:, 0], cams[:, 1], cams[:, 2], color="b", label="camera")
    ax3.scatter(*cams[0], color="k", marker="o", label="start")
    ax3.scatter(*cams[-1], color="r", marker="x", label="end")
    P = task.model.points_b
    ax3.scatter(P[:, 0], P[:, 1], P[:, 2], color="g", s=6, label="target (estimate)")
    ax3.set_xlabel("x [m]")
    ax3.set_ylabel("y [m]")
    ax3.set_zlabel("z [m]")
    ax3.legend(loc="upper left")
    ax3.set_title(f"Fig. 4: camera path {title}")
    paths.append(_save(fig, out_dir / "fig4_camera_path.png"))

    for name, data, lo, hi, unit, fname in (
        ("Fig. 5: joint angles", np.degrees(q), np.degrees(robot.lower), np.degrees(robot.upper), "deg", "fig5_joints.png"),
        ("Fig. 6: joint velocities", qdot, -robot.velocity_limit, robot.velocity_limit, "rad/s", "fig6_velocities.png"),
    ):
        fig, axes = plt.subplots(robot.dof, 1, figsize=(7, 1.4 * robot.dof), sharex=True)
        for j, axj in enumerate(axes):
            axj.plot(t, data[:, j], lw=1.2)
            axj.axhline(lo[j], ls=":", color="r")
            axj.axhline(hi[j], ls=":", color="r")
            axj.set_ylabel(f"q{j + 1} [{unit}]" if "angles" in name else f"q̇{j + 1}", fontsize=8)
        axes[-1].set_xlabel("t [s]")
        axes[0].set_title(f"{name} and limits {title}")
        paths.append(_save(fig, out_dir / fname))
    return paths


def _save(fig: Any, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return path


PATH_COLORS = {"mpc": "tab:blue", "mpc-roadmap": "tab:green", "ibvs": "tab:red"}
OUTCOME_MARKERS = {"converged": "o", "stalled": "s", "collided": "X"}


def outcome(run: dict[str, Any]) -> str:
    """``collided`` (any controller step whose executed motion touched the margin's inside:
    a collision violation), else ``converged``, else ``stalled`` (the episode ended without
    converging: the step cap, a stop, or a false convergence)."""
    if run["violations"]["collision"]:
        return "collided"
    return "converged" if run["converged"] else "stalled"


def obstacle_outline(obstacle: Any, view: tuple[int, int]) -> Any:
    """The obstacle's silhouette in the base-frame plane of axes ``view`` ((0, 1): top, x-y;
    (0, 2): side, x-z): the convex hull of its corners (box) or of points on its surface
    (cylinder, capsule, sphere), each shape convex, so the hull is its exact projection
    up to the sampling of round edges (64 points per circle)."""
    from scipy.spatial import ConvexHull

    T = obstacle.pose.matrix()
    s = list(obstacle.size)
    a = np.linspace(0.0, 2.0 * np.pi, 64, endpoint=False)
    if obstacle.shape == "box":
        P = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)]) * np.asarray(s)
    elif obstacle.shape == "cylinder":
        r, h = s
        ring = np.column_stack([r * np.cos(a), r * np.sin(a), np.zeros_like(a)])
        P = np.vstack([ring + [0.0, 0.0, -h / 2.0], ring + [0.0, 0.0, h / 2.0]])
    else:
        r = s[0]
        h = s[1] if obstacle.shape == "capsule" else 0.0
        u, v = np.meshgrid(a, np.linspace(0.0, np.pi, 33))
        sphere = r * np.column_stack([(np.sin(v) * np.cos(u)).ravel(), (np.sin(v) * np.sin(u)).ravel(), np.cos(v).ravel()])
        P = np.vstack([sphere + [0.0, 0.0, -h / 2.0], sphere + [0.0, 0.0, h / 2.0]])
    Pb = P @ T[:3, :3].T + T[:3, 3]
    xy = Pb[:, list(view)]
    return xy[ConvexHull(xy).vertices]


def plot_tool_paths(cell: Any, runs: dict[str, dict[str, Any]], path: Path, goal_xyz: Any = None, title: str = "") -> Path:
    """Top (x-y) and side (x-z) views of the real camera's path (``history["camera_xyz"]``)
    of each controller's run of one episode, among the cell's obstacles (their silhouettes,
    ``obstacle_outline``), with the start, the target's actual points, the goal camera
    position ``goal_xyz`` (if given) and each run's end marked by its ``outcome``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    actual = cell.target.actual or cell.target.estimate
    bTo = actual.matrix()
    P = np.asarray(cell.target.points) @ bTo[:3, :3].T + bTo[:3, 3]
    fig, axes = plt.subplots(1, 2, figsize=(13, 6))
    for ax, view, name in ((axes[0], (0, 1), "top view (x-y)"), (axes[1], (0, 2), "side view (x-z)")):
        for o in cell.obstacles:
            hull = obstacle_outline(o, view)
            ax.add_patch(plt.Polygon(hull, closed=True, facecolor="0.6", edgecolor="0.25", alpha=0.25, lw=1))
            ax.annotate(o.name, (hull[:, 0].min(), hull[:, 1].max()), fontsize=7, color="0.25", ha="left", va="bottom")
        ax.plot(0.0, 0.0, "+", color="k", ms=10)
        ax.annotate("base", (0.0, 0.0), fontsize=7, xytext=(4, 4), textcoords="offset points")
        ax.plot(P[:, view[0]], P[:, view[1]], ".", color="darkgreen", ms=4, label="target (actual)")
        if goal_xyz is not None:
            ax.plot(goal_xyz[view[0]], goal_xyz[view[1]], "*", color="gold", mec="k", ms=14, label="goal camera position")
        start_done = False
        for ctrl, run in runs.items():
            xyz = np.asarray(run["history"]["camera_xyz"])
            col = PATH_COLORS.get(ctrl, None)
            kind = outcome(run)
            if not start_done:
                ax.plot(xyz[0, view[0]], xyz[0, view[1]], "o", color="k", mfc="white", ms=9, label="start")
                start_done = True
            v = run["violations"]
            label = f"{ctrl}: {kind} ({run['reason']}, {run['steps']} steps"
            label += f"; steps violating joint/velocity/fov/collision limits {v['joint']}/{v['velocity']}/{v['fov']}/{v['collision']})" if any(v.values()) else ", no violation)"
            ax.plot(xyz[:, view[0]], xyz[:, view[1]], "-", color=col, lw=1.6, label=label)
            ax.plot(xyz[-1, view[0]], xyz[-1, view[1]], OUTCOME_MARKERS[kind], color=col, mec="k", ms=10)
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]" if view[1] == 1 else "z [m]")
        ax.set_aspect("equal")
        ax.autoscale_view()
        ax.set_title(name)
        ax.grid(alpha=0.3)
    h, lab = axes[0].get_legend_handles_labels()
    fig.legend(h, lab, loc="lower center", ncol=2, fontsize=8, frameon=False)
    fig.suptitle(f"camera paths {title}\nend markers: o converged, ■ stalled, X collided")
    fig.tight_layout(rect=(0, 0.15, 1, 1))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
