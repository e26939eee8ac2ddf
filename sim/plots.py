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
