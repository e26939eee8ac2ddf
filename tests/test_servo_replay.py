"""The servo step's answers on recorded inputs stay what they were (speed work must not change them).

``tests/data/servo_replay.npz`` holds the inputs (q, features, t) of two runs and every
answer the servo gave: a realistic-plant episode on paper-experiment to convergence
(seed 1; planning in the certified path and in DCC bisection boxes) and 150 steps on
paper-experiment with a box across the path (clearance and bisection boxes, covers of
several boxes, a certified retreat from inside the margin). Regenerated in the fifth round
for its intended changes of behaviour (a run of stops continues the brake in force, the
measured tracking tolerance, the four-capsule cover of the robot's boxes); the speed work
on the step since is checked against it. A fresh servo replays the inputs in order
(its warm start and its record of the commanded motion follow from its own answers, so
they are reproduced too). Statuses,
reasons, region sources, box counts and shortenings must be equal; q̇, q_ref, the
extrapolated q, the certified boxes and the planning box may differ by floating-point
rounding only (``ATOL``: the compiled image model and the BLAS Gauss-Newton products sum
in another order than numpy did, ~1e-15 here).

Regenerate (only when a change of behaviour is intended, and say so in the commit):
``PYTHONPATH=. python tests/test_servo_replay.py``.
"""

from __future__ import annotations

import tomllib
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from controller.mpc_servo import MpcServo
from controller.step import MOVING
from controller.task import ServoTask
from planner.cell import Cell, load_cell, parse_cell
from planner.collision import CollisionWorld

FIXTURE = Path(__file__).parent / "data" / "servo_replay.npz"
ATOL = 1e-9  # rad, rad/s, s: far below anything physical, far above rounding
MAX_BOXES = 8  # MpcServo's default max_boxes
INTRUDER_XYZ = [0.044, 0.409, 0.26]  # m: 8 cm below where the free run's tool is after 12 steps
FIELDS = ("qdot", "q_ref", "q_start", "region_lo", "region_hi", "boxes_lo", "boxes_hi", "valid_until", "lam")


def _answers(servo: MpcServo, inputs: list[tuple[np.ndarray, np.ndarray, float]]) -> dict[str, np.ndarray]:
    """Step ``servo`` through ``inputs``; every answer as arrays (NaN where there is none)."""
    dof = servo.task.robot.dof
    out: dict[str, list] = {k: [] for k in FIELDS + ("status", "reason", "source", "n_boxes")}
    for q, f, t in inputs:
        r = servo.step(q, f, t)
        nan = np.full(dof, np.nan)
        lo = np.full((MAX_BOXES, dof), np.nan)
        hi = lo.copy()
        n = 0 if r.boxes is None else len(r.boxes[0])
        if n:
            lo[: min(n, MAX_BOXES)], hi[: min(n, MAX_BOXES)] = r.boxes[0][:MAX_BOXES], r.boxes[1][:MAX_BOXES]
        for key, value in (
            ("qdot", r.qdot), ("q_ref", r.q_ref), ("q_start", nan if r.q_start is None else r.q_start),
            ("region_lo", nan if r.region is None else r.region[0]), ("region_hi", nan if r.region is None else r.region[1]),
            ("boxes_lo", lo), ("boxes_hi", hi), ("valid_until", np.nan if r.valid_until is None else r.valid_until),
            ("lam", r.certified_fraction), ("status", r.status), ("reason", r.reason), ("source", r.region_source), ("n_boxes", n),
        ):
            out[key].append(value)
    return {k: np.array(v) for k, v in out.items()}


def _intruder_cell() -> Cell:
    """paper-experiment with a 6 cm box where the free run's tool goes (as in
    tests/test_servo_step.py): the servo then plans in clearance and bisection boxes,
    shortens commands and certifies with several boxes."""
    data = tomllib.loads(resources.files("planner.cells").joinpath("paper_experiment.toml").read_text())
    data["obstacles"].append({"name": "intruder", "shape": "box", "size": [0.06, 0.06, 0.06], "pose": {"xyz": INTRUDER_XYZ, "rot": ""}})
    return parse_cell(data, "paper-experiment with an intruder")


def _tasks() -> tuple[ServoTask, ServoTask]:
    cell = load_cell("paper-experiment")
    intruder = _intruder_cell()
    return ServoTask.from_cell(cell, CollisionWorld.from_cell(cell)), ServoTask.from_cell(intruder, CollisionWorld.from_cell(intruder))


def _record() -> dict[str, np.ndarray]:
    """The two runs, driven by the servo of the code at hand (for regenerating the fixture)."""
    from sim.plant import make_plant

    task, blocked = _tasks()
    runs: list[list[tuple[np.ndarray, np.ndarray, float]]] = []
    plant = make_plant(task.cell, "realistic", world=task.world, noise_px=0.3, seed=1)
    servo = MpcServo(task)
    inputs = []
    for _ in range(300):
        q, f, t = plant.measure()
        inputs.append((q.copy(), f.copy(), float(t)))
        r = servo.step(q, f, t)
        if r.status == "converged":
            break
        plant.apply(r.qdot, plant.dt, q_ref=r.q_ref if r.status in MOVING else None)
    runs.append(inputs)
    servo = MpcServo(blocked)
    q = blocked.cell.q0.copy()
    inputs = []
    for k in range(150):
        f, t = blocked.model.features(q), k * servo.dt
        inputs.append((q.copy(), f, t))
        r = servo.step(q, f, t)
        if r.stopped:
            break
        q = r.q_ref
    runs.append(inputs)
    data: dict[str, np.ndarray] = {"run_lengths": np.array([len(r) for r in runs])}
    flat = [x for r in runs for x in r]
    data["q"] = np.array([x[0] for x in flat])
    data["features"] = np.array([x[1] for x in flat])
    data["t"] = np.array([x[2] for x in flat])
    answers = [_answers(MpcServo(tk), r) for tk, r in zip((task, blocked), runs)]
    for key in answers[0]:
        data[key] = np.concatenate([a[key] for a in answers])
    return data


@pytest.fixture(scope="module")
def recorded() -> dict[str, np.ndarray]:
    with np.load(FIXTURE) as f:
        return {k: f[k] for k in f.files}


def test_replayed_answers_equal_the_recorded_ones(recorded: dict[str, np.ndarray]) -> None:
    start = 0
    got: list[dict[str, np.ndarray]] = []
    for task, n in zip(_tasks(), recorded["run_lengths"]):
        inputs = [(recorded["q"][i], recorded["features"][i], float(recorded["t"][i])) for i in range(start, start + n)]
        got.append(_answers(MpcServo(task), inputs))
        start += n
    new = {k: np.concatenate([g[k] for g in got]) for k in got[0]}
    assert len(new["status"]) == len(recorded["status"]) > 300
    for key in ("status", "reason", "source", "n_boxes"):
        bad = np.flatnonzero(new[key] != recorded[key])
        assert not len(bad), f"{key} differs at steps {bad[:10].tolist()}: {new[key][bad[:3]].tolist()} vs recorded {recorded[key][bad[:3]].tolist()}"
    for key in FIELDS:
        a, b = new[key], recorded[key]
        assert np.array_equal(np.isnan(a), np.isnan(b)), f"{key}: answered where none was recorded, or the reverse"
        diff = np.nanmax(np.abs(a - b)) if np.isfinite(b).any() else 0.0
        assert diff <= ATOL, f"{key} differs by up to {diff:.3g} (rounding allows {ATOL:g})"


def test_the_fixture_covers_what_the_step_does(recorded: dict[str, np.ndarray]) -> None:
    """The replay is only as strong as what it exercises: moving answers planned in the
    certified path, in DCC bisection boxes and in clearance boxes, execution covers of
    more than one box, a certified retreat (``recovering``), and convergence."""
    sources = set(recorded["source"][recorded["status"] == "moving"].tolist())
    assert {"certified-path", "bisection", "clearance"} <= sources, sources
    assert {"converged", "recovering"} <= set(recorded["status"].tolist())
    assert (recorded["n_boxes"] > 1).any()


if __name__ == "__main__":
    data = _record()
    np.savez_compressed(FIXTURE, **data)
    print(f"{FIXTURE}: {len(data['status'])} steps, sources {sorted(set(data['source'].tolist()))}, statuses {sorted(set(data['status'].tolist()))}")
