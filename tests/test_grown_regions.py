"""Grown regions (planner.grown_regions): boxes certified online, kept for later steps and sessions.

Every kept box is checked against dense FCL sampling (the independent truth); the store is
bounded and refuses what is not certified under its certificate; a servo or a session
without a store behaves as before; a second session of the same cell finds the first's boxes
through the real service on 127.0.0.1."""

from __future__ import annotations

import sys
from pathlib import Path

import httpx
import numpy as np
import pytest

from controller.mpc_servo import MpcServo
from controller.task import ServoTask
from planner.cell import Cell, load_cell
from planner.collision import CollisionWorld
from planner.dcc import Dcc
from planner.grown_regions import GrownRegions, scene_certificate
from planner.regions import Regions

sys.path.insert(0, str(Path(__file__).parent))
from serving import running  # noqa: E402


def _servo_run(task: ServoTask, regions: Regions, q0: np.ndarray, steps: int) -> list:
    """``steps`` answers of an MpcServo on the ideal loop (q ← q_ref, exact features)."""
    servo = MpcServo(task, regions)
    q, out = q0.copy(), []
    for k in range(steps):
        r = servo.step(q, task.model.features(q), 0.1 * k)
        out.append(r)
        if r.status not in ("moving", "recovering"):
            break
        q = r.q_ref
    return out


def _uncertified(world: CollisionWorld, lo: np.ndarray, hi: np.ndarray, rng: np.random.Generator, n: int = 12) -> int:
    """How many of n uniform samples and the 2^dof-corner draws of [lo, hi] are within the margin (dense FCL)."""
    Q = np.vstack([rng.uniform(lo, hi, size=(n, len(lo))), np.where(rng.random((n, len(lo))) < 0.5, lo, hi)])
    return int(np.sum(world.distance(Q) <= world.margin - 1e-4))


@pytest.fixture(scope="module")
def post() -> tuple[Cell, CollisionWorld]:
    cell = load_cell("a465-post")
    return cell, CollisionWorld.from_cell(cell)


def test_grown_boxes_are_certified(post: tuple[Cell, CollisionWorld]) -> None:
    """On a465-post the direct descent meets the post: the prediction is not certified and the
    region comes from the bisection and the clearance box, which the store keeps. Each kept box
    is sampled with FCL; the same check finds the whole joint range (a box nobody certified)
    in collision, so it can fail."""
    cell, world = post
    task = ServoTask.from_cell(cell, world)
    dcc = Dcc(world)
    store = GrownRegions(scene_certificate(dcc), world.robot.lower, world.robot.upper)
    answers = _servo_run(task, Regions(dcc, grown=store), cell.q0, 60)
    lo, hi = store.boxes()
    sources = {r.region_source for r in answers}
    assert len(store) >= 20 and {"bisection", "clearance"} & sources, (len(store), sources)
    rng = np.random.default_rng(3)
    bad = [b for b in range(len(lo)) if _uncertified(world, lo[b], hi[b], rng)]
    assert not bad, f"{len(bad)} of {len(lo)} grown boxes hold configurations within the margin"
    probe = np.random.default_rng(4).uniform(world.robot.lower, world.robot.upper, size=(400, world.robot.dof))
    assert np.any(world.distance(probe) <= world.margin - 1e-4), "the ground truth must be able to find an uncertified box"
    assert store.describe()["hits"] > 0  # later steps found earlier steps' boxes


def test_store_is_bounded_least_recently_used_first_and_dominance_aware() -> None:
    lower, upper = np.zeros(2), np.full(2, 10.0)
    s = GrownRegions("c", lower, upper, capacity=3)
    for i in range(3):
        assert s.add([i * 2.0, 0.0], [i * 2.0 + 1.0, 1.0], "c") == 1
    assert len(s) == 3
    s.containing(np.array([0.5, 0.5]))  # box 0 used: box 1 is now the oldest
    s.add([7.0, 0.0], [8.0, 1.0], "c")
    assert len(s) == 3 and s.describe()["evicted"] == 1
    assert len(s.containing(np.array([0.5, 0.5]))[0]) == 1
    assert len(s.containing(np.array([2.5, 0.5]))[0]) == 0  # evicted
    assert s.add([0.2, 0.2], [0.8, 0.8], "c") == 0  # inside box 0: adds nothing
    assert s.add([-0.0, 0.0], [5.5, 2.0], "c") == 1  # holds boxes 0 and 2: replaces them
    assert len(s) == 2
    lo, hi = s.containing(np.array([4.5, 0.5]))
    np.testing.assert_array_equal(lo, [[0.0, 0.0]])
    np.testing.assert_array_equal(hi, [[5.5, 2.0]])
    assert s.covering(np.array([1.0, 0.5]), np.array([5.0, 1.5])) is not None  # in one box
    assert s.covering(np.array([1.0, 0.5]), np.array([7.5, 0.5])) is None  # a gap between 5.5 and 7
    s.add([5.0, 0.0], [7.5, 1.0], "c")
    got = s.covering(np.array([1.0, 0.5]), np.array([7.5, 0.5]))  # three boxes chain along joint 1 (joint 2 still)
    assert got is not None and got[1][0] == 5.5  # the box holding the start
    assert s.covering(np.array([1.0, 0.5]), np.array([7.5, 1.5])) is None  # leaves [5, 7.5] x [0, 1] above v = 1
    assert s.covering(np.array([1.0, np.nan]), np.array([2.0, 0.5])) is None
    assert len(s.containing(np.array([np.nan, 0.5]))[0]) == 0


@pytest.mark.parametrize("lo, hi, cert, what", [
    ([0.0, 0.0], [1.0, 1.0], "other", "certificate"),
    ([0.0, np.nan], [1.0, 1.0], "c", "finite"),
    ([0.0, 2.0], [1.0, 1.0], "c", "lo <= hi"),
    ([-1.0, 0.0], [1.0, 1.0], "c", "joint limits"),
    ([0.0, 0.0, 0.0], [1.0, 1.0, 1.0], "c", "(B, 2)"),
])
def test_store_refuses_what_is_not_a_certified_box(lo: list, hi: list, cert: str, what: str) -> None:
    s = GrownRegions("c", np.zeros(2), np.full(2, 10.0), capacity=4)
    with pytest.raises(ValueError, match=f".*{what.replace('(', '.').replace(')', '.')}"):
        s.add(np.array(lo), np.array(hi), cert)
    assert len(s) == 0


def test_store_of_another_scene_or_margin_is_refused(post: tuple[Cell, CollisionWorld], experiment_world: CollisionWorld) -> None:
    """The key covers the obstacles and the margin: a store of a465-post is refused by a DCC of
    paper-experiment (same robot) and by one of a465-post with another margin."""
    _, world = post
    store = GrownRegions(scene_certificate(Dcc(world)), world.robot.lower, world.robot.upper)
    Regions(Dcc(world), grown=store)
    assert scene_certificate(Dcc(experiment_world)) != store.certificate
    with pytest.raises(ValueError, match="scene certificate"):
        Regions(Dcc(experiment_world), grown=store)
    with pytest.raises(ValueError, match="scene certificate"):
        Regions(Dcc(world, margin=world.margin + 0.01), grown=store)


def test_a_store_changes_no_command_where_the_prediction_is_certified(experiment_cell: Cell, experiment_world: CollisionWorld) -> None:
    """paper-experiment: DCC certifies every prediction, so with a store the commands are those
    of the servo without one, bit for bit; a second run finds the first's boxes ("grown") and
    makes fewer distance queries."""
    task = ServoTask.from_cell(experiment_cell, experiment_world)
    plain = _servo_run(task, Regions(Dcc(experiment_world)), experiment_cell.q0, 25)
    dcc = Dcc(experiment_world)
    store = GrownRegions(scene_certificate(dcc), experiment_world.robot.lower, experiment_world.robot.upper)
    first = _servo_run(task, Regions(dcc, grown=store), experiment_cell.q0, 25)
    second = _servo_run(task, Regions(Dcc(experiment_world), grown=store), experiment_cell.q0, 25)
    for run in (first, second):
        assert len(run) == len(plain)
        for a, b in zip(plain, run):
            np.testing.assert_array_equal(a.qdot, b.qdot)
    assert all(r.region_source != "grown" for r in plain)
    assert sum(r.region_source == "grown" for r in second) >= len(second) // 2
    assert sum(r.extra["dcc_queries"] for r in second) < sum(r.extra["dcc_queries"] for r in plain)


# ====================================================================== service
def _create(url: str, **body: object) -> httpx.Response:
    return httpx.post(f"{url}/v1/sessions", json={"cell": "paper-experiment", **body}, timeout=60)


def _steps(url: str, sid: str, task: ServoTask, q0: np.ndarray, n: int) -> list[dict]:
    q, out = q0.copy(), []
    for k in range(n):
        ans = httpx.post(f"{url}/v1/sessions/{sid}/step", json={"q": q.tolist(), "features": task.model.features(q).tolist(), "t": 0.1 * k}, timeout=60)
        assert ans.status_code == 200, ans.text
        out.append(ans.json())
        q = np.asarray(out[-1]["q_ref"])
    return out


def test_a_later_session_finds_the_boxes_of_an_earlier_one(experiment_cell: Cell, experiment_world: CollisionWorld) -> None:
    """Through the real service: session A (grow_regions) grows the store; session B of the same
    cell starts with A's boxes and plans in them ("grown"); session C without grow_regions sees
    none and answers what an in-process servo without a store computes, bit for bit."""
    task = ServoTask.from_cell(experiment_cell, experiment_world)
    q0 = experiment_cell.q0
    with running() as url:
        a = _create(url, grow_regions=True)
        assert a.status_code == 201, a.text
        assert a.json()["grown_regions"]["boxes"] == 0
        steps_a = _steps(url, a.json()["id"], task, q0, 6)
        assert all(s["region"]["source"] != "grown" or k > 0 for k, s in enumerate(steps_a))
        httpx.delete(f"{url}/v1/sessions/{a.json()['id']}", timeout=30)
        b = _create(url, grow_regions=True)
        assert b.status_code == 201, b.text
        assert b.json()["grown_regions"]["boxes"] > 0
        steps_b = _steps(url, b.json()["id"], task, q0, 3)
        assert steps_b[0]["region"]["source"] == "grown", steps_b[0]["region"]
        c = _create(url)
        assert c.status_code == 201 and c.json()["grown_regions"] is None
        steps_c = _steps(url, c.json()["id"], task, q0, 6)
    ref = _servo_run(task, Regions(Dcc(experiment_world)), q0, 6)
    assert all(s["region"]["source"] != "grown" for s in steps_c)
    for s, r in zip(steps_c, ref):
        assert s["qdot"] == r.qdot.tolist() and s["region"]["source"] == r.region_source


def test_bad_grow_regions_is_a_422_naming_the_field() -> None:
    """Only JSON true/false: strings, numbers, null, lists and objects are 422 naming the field."""
    with running() as url:
        on, off = _create(url, grow_regions=True), _create(url, grow_regions=False)
        assert on.status_code == off.status_code == 201, (on.text, off.text)
        assert on.json()["grown_regions"]["capacity"] > 0 and off.json()["grown_regions"] is None
        for value in ("yes", 1, None, [True], {"on": True}):
            r = _create(url, grow_regions=value)
            assert r.status_code == 422, (value, r.text)
            assert "grow_regions" in r.text, r.text


def test_grow_campaign_runs_each_episode_without_and_with_a_shared_store(experiment_cell: Cell) -> None:
    """``run_grow_comparison``: the same episodes twice; only the second variant has a store,
    which the later episode inherits from the earlier; on paper-experiment (every prediction
    certified) the steps are the same."""
    from sim.campaign import grow_summary, run_grow_comparison

    res = run_grow_comparison(experiment_cell, 2, 7, ["mpc", "ibvs"], None, capacity=500, max_steps=12, plant="ideal")
    e = res["controllers"]["mpc"]
    assert list(res["controllers"]) == ["mpc"] and e["episodes_compared"] == 2
    assert e["without"]["store"] is None and 0 < e["with"]["store"]["boxes"] <= 500 and e["with"]["store"]["hits"] > 0
    assert e["without"]["steps"] == e["with"]["steps"] == [12, 12] and e["episodes_same"] == 2
    assert grow_summary([])["controllers"] == {}
    with pytest.raises(ValueError, match="MPC"):
        run_grow_comparison(experiment_cell, 1, 7, ["ibvs"], None)
