"""The campaign's convergence keys, the cells' named MPC tunings and the tool-path figure."""

from __future__ import annotations

import os
import subprocess
import sys
import tomllib
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from controller.mpc import MpcSettings
from controller.task import ServoTask
from planner.cell import CellError, load_cell, parse_cell
from sim.campaign import EpisodeTask, first_differing, summarize, trace_episode
from sim.plots import obstacle_outline, outcome


def _row(ep: int, controller: str, converged: bool, steps: int, velocity: int = 0, collision: int = 0, reason: str | None = None) -> dict[str, Any]:
    v = {"joint": 0, "velocity": velocity, "fov": 0, "collision": collision}
    return {"episode": ep, "controller": controller, "converged": converged, "success": converged and not any(v.values()), "steps": steps,
            "time_s": steps * 0.1, "violations": v, "min_clearance_m": 0.03, "max_velocity_ratio": 0.9, "final_error_px": 1.5,
            "reason": reason or ("converged" if converged else "max_steps")}


def test_median_over_converged_counts_episodes_with_violations() -> None:
    rows = [_row(0, "ibvs", True, 100, velocity=3), _row(1, "ibvs", True, 140, velocity=1), _row(2, "ibvs", True, 300),
            _row(3, "ibvs", False, 2000), _row(0, "mpc", True, 110), _row(1, "mpc", False, 2000)]
    s = summarize(rows, ["mpc", "ibvs"])["controllers"]
    ibvs = s["ibvs"]
    assert ibvs["successes"] == 1 and ibvs["median_steps_to_converge"] == 300.0  # successes only, as before
    assert ibvs["converged"] == 3 and ibvs["median_steps_converged"] == 140.0 and ibvs["median_time_converged_s"] == pytest.approx(14.0)
    assert s["mpc"]["converged"] == 1 and s["mpc"]["median_steps_converged"] == 110.0
    none = summarize([_row(0, "mpc", False, 50)], ["mpc"])["controllers"]["mpc"]
    assert none["converged"] == 0 and none["median_steps_converged"] is None and none["median_time_converged_s"] is None


def _paper_data() -> dict[str, Any]:
    return tomllib.loads(resources.files("planner.cells").joinpath("paper_experiment.toml").read_text())


def test_tunings_replace_only_their_fields_and_default_is_the_paper() -> None:
    cell = load_cell("paper-experiment")
    assert (cell.mpc.Q, cell.mpc.W, cell.mpc.Np) == (1.0, 10000.0, 10)  # the paper's Section V-A-6
    fast = cell.with_tuning("fast")
    assert fast.mpc.W == 1000.0 and fast.mpc.model_dump(exclude={"W"}) == cell.mpc.model_dump(exclude={"W"})
    assert cell.with_tuning("default") is cell and cell.with_tuning(None) is cell
    s = MpcSettings.from_task(ServoTask.from_cell(fast))
    assert s.W == 1000.0 and s.Q == 1.0
    with pytest.raises(ValueError, match="default, fast"):
        cell.with_tuning("quick")


@pytest.mark.parametrize("tuning, field", [({"dt": 0.05}, "mpc.tunings.fast.dt"), ({"converged_px": 5.0}, "mpc.tunings.fast.converged_px"),
                                           ({"Np": 3, "Nc": 4}, "tunings.fast: control horizon"), ({"W": 0.0}, "mpc.tunings.fast.W"),
                                           ({"Np": 31}, "mpc.tunings.fast.Np")])
def test_a_bad_tuning_is_refused_naming_it(tuning: dict[str, Any], field: str) -> None:
    data = _paper_data()
    data["mpc"]["tunings"] = {"fast": tuning}
    with pytest.raises(CellError, match=field.replace(".", r"\.")):
        parse_cell(data, "cell.toml")


def test_a_tuning_cannot_be_called_default() -> None:
    data = _paper_data()
    data["mpc"]["tunings"] = {"default": {"W": 5.0}}
    with pytest.raises(CellError, match="tunings.default"):
        parse_cell(data, "cell.toml")


def test_workers_do_not_share_a_cell_across_tunings() -> None:
    """A worker keeps the cell of the last task it ran, keyed by ``EpisodeTask.key``: two
    tunings of one cell (same geometry, same robot) must not share that key, or the second
    campaign in a process would run the first one's weights."""
    cell = load_cell("paper-experiment")
    a, b = EpisodeTask(cell, None, 10, 0.0, 0.0), EpisodeTask(cell.with_tuning("fast"), None, 10, 0.0, 0.0)
    assert a.key != b.key
    assert a.key == EpisodeTask(load_cell("paper-experiment"), None, 10, 0.0, 0.0).key


def test_first_differing_outcome() -> None:
    rows = [_row(0, "mpc", True, 100), _row(0, "ibvs", True, 90, velocity=4),  # both converged: the same outcome
            _row(1, "mpc", False, 500), _row(1, "ibvs", True, 80, collision=2),  # stalled vs collided
            _row(2, "mpc", True, 100), _row(2, "ibvs", False, 100)]
    assert [outcome(r) for r in rows[2:4]] == ["stalled", "collided"]
    assert first_differing(rows, ["mpc", "ibvs"]) == 1
    assert first_differing(rows[:2], ["mpc", "ibvs"]) is None
    assert first_differing(rows, ["mpc", "ibvs", "mpc-roadmap"]) is None  # no episode has all three


def test_obstacle_outlines_are_the_exact_projections() -> None:
    post = next(o for o in load_cell("a465-post").obstacles if o.name == "post")  # 5 x 5 x 90 cm, Rz(-30) about its centre (0.12, 0.30, 0.55)
    top, side = obstacle_outline(post, (0, 1)), obstacle_outline(post, (0, 2))

    def area(p: np.ndarray) -> float:
        x, y = p[:, 0], p[:, 1]
        return 0.5 * abs(float(x @ np.roll(y, 1) - y @ np.roll(x, 1)))

    assert area(top) == pytest.approx(0.05 * 0.05, rel=1e-9)
    assert np.ptp(side[:, 0]) == pytest.approx(0.05 * (np.cos(np.radians(30)) + np.sin(np.radians(30))), rel=1e-9)
    assert (side[:, 1].min(), side[:, 1].max()) == pytest.approx((0.10, 1.00))
    cyl = parse_cell({**_paper_data(), "obstacles": [{"name": "c", "shape": "cylinder", "size": [0.1, 0.4], "pose": {"xyz": [0.3, 0.2, 0.5], "rot": "Rx(90)"}}]}).obstacles[0]
    ctop = obstacle_outline(cyl, (0, 1))  # axis along y: a 0.2 x 0.4 rectangle seen from above
    assert (np.ptp(ctop[:, 0]), np.ptp(ctop[:, 1])) == pytest.approx((0.2, 0.4), rel=1e-6)


def test_paths_figure_of_a_short_episode_prefix(tmp_path: Path) -> None:
    """The CLI's --paths-figure on a 1-episode, 12-step campaign: the figure exists, is a
    real drawing (each controller's colour is on it), and the traced runs are the
    campaign's runs (the same steps and final error as its rows)."""
    import json

    from matplotlib.image import imread

    exe = Path(sys.executable).parent / "servoplan"
    fig, js, out = tmp_path / "paths.png", tmp_path / "s.json", tmp_path / "camp"
    r = subprocess.run([str(exe), "campaign", "a465-post", "--episodes", "1", "--seed", "7", "--controllers", "mpc,ibvs", "--max-steps", "12",
                        "--serial", "--out", str(out), "--json", str(js), "--paths-figure", str(fig)], capture_output=True, text=True, env=dict(os.environ), timeout=1200)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "paths.png" in r.stdout and fig.stat().st_size > 20_000
    img = imread(fig)[..., :3]
    assert img.shape[0] > 400 and img.shape[1] > 800
    for colour in ((0x1F, 0x77, 0xB4), (0xD6, 0x27, 0x28)):  # tab:blue (mpc), tab:red (ibvs)
        assert (np.abs(img * 255 - np.array(colour)).max(axis=2) < 8).sum() > 50, colour
    rows = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    runs = trace_episode(load_cell("a465-post"), 0, 7, ["mpc", "ibvs"], None, 12)
    for row in rows:
        run = runs[row["controller"]]
        assert (run["steps"], run["final_error_px"]) == (row["steps"], pytest.approx(row["final_error_px"], abs=0, rel=0))
        xyz = run["history"]["camera_xyz"]
        assert xyz.shape == (len(run["history"]["t"]), 3) and np.all(np.isfinite(xyz))
    summary = json.loads(js.read_text())
    assert summary["tuning"] == "default" and summary["mpc"]["W"] == 10000.0


def test_cli_refuses_a_bad_tuning_and_a_lone_episode() -> None:
    exe = Path(sys.executable).parent / "servoplan"
    r = subprocess.run([str(exe), "campaign", "paper-experiment", "--episodes", "1", "--tuning", "quick", "--serial"], capture_output=True, text=True, timeout=900)
    assert r.returncode != 0 and "--tuning" in r.stderr + r.stdout and "fast" in r.stderr + r.stdout
    r = subprocess.run([str(exe), "campaign", "paper-experiment", "--episodes", "1", "--episode", "0", "--serial"], capture_output=True, text=True, timeout=900)
    assert r.returncode != 0 and "--paths-figure" in r.stderr + r.stdout
    r = subprocess.run([str(exe), "sim", "paper-experiment", "--controller", "ibvs", "--tuning", "fast"], capture_output=True, text=True, timeout=900)
    assert r.returncode != 0 and "--tuning" in r.stderr + r.stdout


def test_sim_tuning_reaches_the_session_over_rest(tmp_path: Path) -> None:
    """``servoplan sim [--url ...] --tuning fast``: the service's session runs the tuning's W
    (the summary's ``mpc`` is the session's, from its 201 body), the in-process run the
    same; the default stays the paper's; an unknown tuning is a usage error (2)."""
    import json

    from rich.console import Console

    from serving import running
    from sim.episode import sim_command

    quiet = Console(file=open(os.devnull, "w"))
    got = {}
    with running() as url:
        for where, kw in (("rest", {"url": url}), ("local", {})):
            for tuning in ("fast", "default"):
                out = tmp_path / f"{where}-{tuning}.json"
                assert sim_command(quiet, "paper-experiment", max_steps=2, tuning=tuning, json_out=out, **kw) in (0, 1)
                got[where, tuning] = json.loads(out.read_text())
    for where in ("rest", "local"):
        assert got[where, "fast"]["tuning"] == "fast" and got[where, "fast"]["mpc"]["W"] == 1000.0
        assert got[where, "default"]["tuning"] == "default" and got[where, "default"]["mpc"]["W"] == 10000.0
    assert sim_command(quiet, "paper-experiment", tuning="quick", max_steps=1) == 2


ROOT = Path(__file__).resolve().parents[1]
CONVERGENCE_ROWS = [  # (cell, MPC controller, summary with the cell's weights, summary with tuning "fast" or None), as in the README
    ("paper-experiment", "mpc", "paper-experiment.json", "paper-experiment-fast.json"),
    ("paper-simulation", "mpc", "paper-simulation.json", None),
    ("a465-post", "mpc", "a465-post.json", None),
    ("a465-post", "mpc-roadmap", "a465-post.json", "a465-post-fast-20ep.json"),
    ("a465-bin", "mpc", "a465-bin.json", "a465-bin-fast-20ep.json"),
    ("a465-bin", "mpc-roadmap", "a465-bin.json", "a465-bin-fast-20ep.json"),
]


def test_readme_convergence_table_is_the_committed_summaries() -> None:
    """The README's convergence block is ``convergence_table`` of the committed summaries
    (no number typed by hand); the fast summaries ran the tuning they are named after."""
    import json

    from sim.campaign_tables import convergence_table

    def load(name: str | None) -> dict[str, Any] | None:
        if name is None or not (ROOT / "docs" / "campaigns" / name).is_file():
            return None
        return json.loads((ROOT / "docs" / "campaigns" / name).read_text())

    rows = []
    for cell, ctrl, base, fast in CONVERGENCE_ROWS:
        b, f = load(base), load(fast)
        assert b is not None, base
        assert b["cell"] == cell and (f is None or (f["cell"] == cell and f["tuning"] == "fast" and f["mpc"]["W"] == load_cell(cell).with_tuning("fast").mpc.W))
        rows.append((cell, ctrl, b, f))
    text = (ROOT / "README.md").read_text()
    block = text.split("<!-- convergence:begin -->\n", 1)[1].split("\n<!-- convergence:end -->", 1)[0]
    assert block == convergence_table(rows)


SAFETY_BLOCKS = {  # README block -> the committed summaries it is generated from, in order
    "safety": ("paper-experiment.json", "paper-simulation.json"),
    "roadmap-safety": ("a465-post.json", "a465-bin.json"),
}


@pytest.mark.parametrize("block", sorted(SAFETY_BLOCKS))
def test_readme_safety_tables_are_the_committed_summaries(block: str) -> None:
    """The README's campaign tables are ``safety_table`` of the committed summaries, which ran
    the realistic plant with the certificate audit (every controller has its certificate count)."""
    import json

    from sim.campaign_tables import safety_table

    summaries = [json.loads((ROOT / "docs" / "campaigns" / name).read_text()) for name in SAFETY_BLOCKS[block]]
    for s in summaries:
        assert s["plant"]["kind"] == "realistic" and s["episodes"] == 100
        for name, c in s["controllers"].items():
            assert "certificate" in c["violations"] and "max_tracking_ratio" in c, (s["cell"], name)
    text = (ROOT / "README.md").read_text()
    got = text.split(f"<!-- {block}:begin -->\n", 1)[1].split(f"\n<!-- {block}:end -->", 1)[0]
    assert got == safety_table(summaries)
