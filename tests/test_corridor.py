"""The roadmap cells and the corridor: online-only MPC stalls among the obstacles where the
roadmap session converges; every corridor box is certified (dense FCL); without a roadmap
the servo is what it was."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from controller.mpc_servo import MpcServo
from controller.task import ServoTask
from planner.cell import Cell, load_cell
from planner.corridor import Corridor, plan_corridor
from planner.dcc import Dcc
from planner.ik import goal_configuration
from planner.regions import Regions
from planner.roadmap import Roadmap
from sim.episode import run_episode
from sim.plant import controller_cell, make_plant

ROADMAPS = Path(__file__).parent / "data" / "roadmaps"
PLANT = "ideal"  # q += dt·q̇: the same decisions as the realistic plant at a fraction of the time
SEED = 7


def _task(cell: Cell) -> ServoTask:
    return ServoTask.from_cell(controller_cell(cell, PLANT))


def run_roadmap_episode(cell: Cell, roadmap: Roadmap | None, max_steps: int = 800, goal: bool = True) -> tuple[dict[str, Any], MpcServo]:
    """The seeded test episode of ``cell`` (0.3 px noise) with a roadmap session (``roadmap``)
    or the online-only MPC (None)."""
    task = _task(cell)
    q_goal = goal_configuration(cell, robot=task.robot, world=task.world).q if goal else None
    servo = MpcServo(task, Regions(Dcc(task.world), roadmap), goal_q=q_goal)
    plant = make_plant(controller_cell(cell, PLANT), PLANT, world=task.world, noise_px=0.3, seed=SEED)
    return run_episode(servo, plant, max_steps=max_steps), servo


@pytest.fixture(scope="module", params=["a465-post", "a465-bin"])
def roadmap_cell(request: pytest.FixtureRequest) -> tuple[Cell, Roadmap, dict[str, Any]]:
    """(cell, its test roadmap, the online-only MPC's first 150 steps of the test episode)."""
    cell = load_cell(request.param)
    online, _ = run_roadmap_episode(cell, None, max_steps=150)
    return cell, Roadmap.load(ROADMAPS / f"{request.param}-corridor.npz", cell), online


def test_online_mpc_stalls_and_the_roadmap_session_converges(roadmap_cell: tuple[Cell, Roadmap]) -> None:
    cell, rm, online = roadmap_cell
    err = online["history"]["true_error_px"]
    assert not online["converged"] and err[-1] > 50.0, "online-only MPC should be stuck among the obstacles"
    assert err[-50] - err[-1] < 0.05 * err[-50], "and stalled: the error no longer falls"
    assert online["violations"]["collision"] == 0
    res, servo = run_roadmap_episode(cell, rm)
    assert res["converged"], (res["reason"], res["final_error_px"], servo.corridor_events)
    assert not any(res["violations"].values()), res["violations"]
    assert servo.planned, "converged along a planned corridor"
    if cell.name == "a465-post":  # the straight segment is not free: through the roadmap's milestones
        assert any(c.milestones for c in servo.planned), "converged through a roadmap corridor"


def test_corridor_boxes_are_certified(roadmap_cell: tuple[Cell, Roadmap]) -> None:
    """Every box of the corridors planned from the start and from where the online MPC
    stalled holds no configuration within the margin: FCL distance at 16 of its corners and
    at 100 uniform samples in each."""
    cell, rm, online = roadmap_cell
    task = _task(cell)
    world = task.world
    goal = goal_configuration(cell, robot=task.robot, world=world).q
    servo = MpcServo(task, Regions(Dcc(world), rm), goal_q=goal)
    starts = [cell.q0, online["history"]["q"][-1]]
    rng = np.random.default_rng(3)
    checked = 0
    for q in starts:
        c = plan_corridor(q, goal, Dcc(world), rm, admissible=servo._admissible)
        assert c is not None
        assert np.all(c.boxes_lo <= c.boxes_hi)
        for a, b in zip(c.waypoints[:-1], c.waypoints[1:]):  # every waypoint segment is covered by its boxes
            seg = np.flatnonzero(np.all((c.boxes_lo <= a) & (a <= c.boxes_hi), axis=1))
            assert len(seg), "a waypoint outside every corridor box"
        for lo, hi in zip(c.boxes_lo, c.boxes_hi):
            corners = lo + (hi - lo) * rng.integers(0, 2, size=(16, len(lo)))
            Q = np.vstack([corners, rng.uniform(lo, hi, size=(100, len(lo)))])
            d = np.array([world.distance(x) for x in Q])
            assert np.all(d > world.margin), f"box {lo}..{hi}: FCL distance {d.min():.4g} m <= margin {world.margin}"
            checked += len(Q)
    assert checked > 1000


def test_without_a_roadmap_the_servo_is_unchanged(experiment_cell: Cell) -> None:
    """No roadmap: a goal configuration changes nothing (no corridor is ever planned) and the
    motion is the online MPC's, bit for bit."""
    with_goal, servo = run_roadmap_episode(experiment_cell, None, max_steps=60)
    without, _ = run_roadmap_episode(experiment_cell, None, max_steps=60, goal=False)
    assert servo.corridor is None and not servo.planned and not servo.corridor_events
    np.testing.assert_array_equal(with_goal["history"]["q"], without["history"]["q"])


def test_plan_corridor_rejects_bad_input(roadmap_cell: tuple[Cell, Roadmap]) -> None:
    cell, rm, _ = roadmap_cell
    world = _task(cell).world
    with pytest.raises(ValueError, match="q0"):
        plan_corridor(np.full(6, np.nan), cell.q0, Dcc(world), rm)
    with pytest.raises(ValueError, match="goal"):
        plan_corridor(cell.q0, np.zeros(5), Dcc(world), rm)


def test_a_service_session_plans_its_corridor_at_creation(tmp_path: Path) -> None:
    """With a roadmap and a goal the session plans at creation: the 201 body sums the corridor
    up, the session state holds its boxes, waypoints and the box in use, the step answers
    name the box they stay in; without a roadmap there is none."""
    import shutil

    from clients.client import ServoClient
    from tests.serving import running

    cell = load_cell("a465-post")
    rdir = tmp_path / "roadmaps"
    rdir.mkdir()
    shutil.copy(ROADMAPS / "a465-post-corridor.npz", rdir / "post.npz")
    task = ServoTask.from_cell(cell)
    with running(roadmaps_dir=rdir) as u, ServoClient(u) as c:
        info = c.create_session_full("a465-post", roadmap="post")
        assert info["corridor"]["milestones"] > 0 and info["corridor"]["boxes"] > 0 and not info["corridor"]["direct"]
        q = cell.q0
        answer = c.step(info["id"], q.tolist(), task.model.features(q).tolist(), 0.0)
        assert answer["status"] == "moving" and answer["corridor"]["goal"].startswith("corridor")
        state = c.state(info["id"])["corridor"]
        assert state["box_in_use"] == answer["corridor"]["box"]
        lo, hi = np.asarray(state["boxes_lo"]), np.asarray(state["boxes_hi"])
        assert lo.shape == hi.shape and lo.shape[0] == info["corridor"]["boxes"]
        np.testing.assert_allclose(state["waypoints"][0], q)
        plain = c.create_session_full("a465-post")
        assert plain["corridor"] is None and c.state(plain["id"])["corridor"] is None


def test_view_set_agrees_with_the_image_model() -> None:
    """planner.view.ViewSet (the roadmap's view-set draws) against the controller's image
    model on 4,000 configurations near the start of a465-post: same verdict everywhere."""
    from planner.view import ViewSet

    cell = load_cell("a465-post")
    task = ServoTask.from_cell(cell)
    view = ViewSet.from_cell(cell, task.robot, margin_px=25.0)
    Q = cell.q0 + np.random.default_rng(5).normal(0.0, 0.4, size=(4000, 6))
    P = task.model.points_in_camera_batch(Q)
    truth = np.all(task.camera.in_image(task.camera.project(P), 25.0) & (P[..., 2] > 0.05), axis=1)
    got = view.contains(Q)
    assert 0.05 < truth.mean() < 0.95
    np.testing.assert_array_equal(got, truth)


def _edge_state(cell_name: str) -> tuple[ServoTask, MpcServo, np.ndarray, int, np.ndarray, float]:
    """A servo following a one-box corridor that swings joint 1 from the start, and a model
    error that puts feature j, the one this swing moves fastest towards the image's right
    edge, 1 px inside the field-of-view margin: (task, servo, q, j, model error, u bound)."""
    task = _task(load_cell(cell_name))
    q = task.cell.q0
    dq = np.zeros(6)
    du = task.model.features(q + 1e-3 * np.eye(6)[0])[:, 0] - task.model.features(q)[:, 0]
    dq[0] = 0.3 * np.sign(du[np.argmax(np.abs(du))])
    j = int(np.argmax(du * np.sign(dq[0])))
    lo, hi = Dcc(task.world).box_at(q)
    servo = MpcServo(task, Regions(Dcc(task.world), None))
    servo._corridor = Corridor(lo[None], hi[None], np.zeros(1, dtype=np.int64), np.array([q, q + dq]))
    servo._subgoal = lambda q, error, feats, model: (task.desired, "corridor:0")  # type: ignore[method-assign]
    umax = task.camera.bounds[1] - servo.mpc.s.fov_margin_px
    err = np.zeros_like(task.model.features(q))
    err[j, 0] = umax - 1.0 - task.model.features(q)[j, 0]
    return task, servo, q, j, err, umax


def test_a_corridor_step_keeps_an_untracked_feature_in_view() -> None:
    """A feature measured next to the margin at one step and dropped out (not measured) at
    the next: the corridor step may not drive it out. Its last model error still holds, so
    its image estimate (model + that error) must stay inside the margin along the executed
    step. The old ``_follow`` constrained tracked features only and took it 2-3 px past the
    margin; so did the MPC's field of view."""
    task, servo, q, j, err, umax = _edge_state("a465-bin")
    first = servo.step(q, task.model.features(q) + err, 0.0)
    assert first.status == "moving"
    q1 = first.q_ref
    s1 = task.model.features(q1) + err
    s1[j] = np.nan  # dropout
    r = servo.step(q1, s1, servo.dt)
    assert r.status == "moving", r.extra
    brake = servo.execution.brake_travel(r.qdot)
    for x in (r.q_ref, r.q_ref + brake):
        u = task.model.features(x)[j, 0] + err[j, 0]
        assert u <= umax + 1e-9, f"feature {j} at u = {u:.2f} px, beyond the margin bound {umax:.1f} (answer {r.extra.get('goal')})"


def test_a_feature_in_the_margin_band_cannot_creep_out() -> None:
    """The model's one-step error walks a feature outward while the model says it holds: a
    feature in the margin band, measured 1 px farther out at every step than the model
    predicts. Relaxing the field of view to the present value let it walk out of the image
    (the campaign's a465-bin episode 14); with the ceiling it stays within
    ``VIEW_TOLERANCE_PX`` + the one-step error of where it entered the band."""
    from controller.mpc_servo import VIEW_TOLERANCE_PX

    task, servo, q, j, err, umax = _edge_state("a465-bin")
    err[j, 0] += 3.0  # 2 px into the band
    entered = task.model.features(q)[j, 0] + err[j, 0]
    umax_img = task.camera.bounds[1]
    worst = -np.inf
    for k in range(25):
        s = task.model.features(q) + err
        worst = max(worst, s[j, 0])
        assert s[j, 0] <= umax_img, f"step {k}: feature {j} at u = {s[j, 0]:.2f} px left the image"
        r = servo.step(q, s, k * servo.dt)
        if r.status == "moving":
            q = r.q_ref
        err[j, 0] += 1.0  # what the camera sees drifts 1 px outward per step beyond the model
    assert worst <= entered + VIEW_TOLERANCE_PX + 1.0 + 1e-9, (worst, entered)


def _detour(task: ServoTask, q0: np.ndarray, goal: np.ndarray, offset: np.ndarray) -> Corridor:
    """A corridor q0 → (midpoint + offset) → goal of DCC-certified segments: a needless detour
    (the straight q0 → goal is certified too)."""
    dcc = Dcc(task.world)
    W = np.array([q0, 0.5 * (q0 + goal) + offset, goal])
    los, his, seg = [], [], []
    for k, (a, b) in enumerate(zip(W[:-1], W[1:])):
        res = dcc.check(a, b)
        assert res.free
        los.append(res.boxes_lo)
        his.append(res.boxes_hi)
        seg.append(np.full(len(res.boxes_lo), k, dtype=np.int64))
    return Corridor(np.vstack(los), np.vstack(his), np.concatenate(seg), W)


def test_the_follower_skips_a_needless_waypoint_and_every_executed_sample_is_certified() -> None:
    """A seeded corridor with a detour waypoint on a465-bin: the follower cuts it short (once
    DCC certifies the straight segment from where the arm is to the goal and the target stays
    in view along it) and reaches the final image goal in fewer steps than following the
    detour at the execution budget could (the old follower's lower bound: each segment at
    (1 − velocity_margin) of its binding joint's limit). Every executed sample (20 per
    period along the ideal plant's motion) lies in a box of that step's certified execution
    cover and is clear of the obstacles by the margin (FCL)."""
    cell = load_cell("a465-bin")
    task = _task(cell)
    world = task.world
    q0 = cell.q0
    goal = goal_configuration(cell, robot=task.robot, world=world).q
    assert Dcc(world).check(q0, goal).free
    servo = MpcServo(task, Regions(Dcc(world), None), goal_q=goal)
    c = _detour(task, q0, goal, np.array([0.0, 0.0, 0.0, 0.3, 0.0, 0.3]))
    assert np.all(servo._admissible(np.vstack([c.point_at(s) for s in np.linspace(0.0, c.length, 60)])))
    servo._corridor = c
    v = (1.0 - servo.execution.velocity_margin) * task.robot.velocity_limit * servo.dt
    detour_steps = float(np.sum(np.max(np.abs(np.diff(c.waypoints, axis=0)) / v, axis=1)))
    plant = make_plant(controller_cell(cell, PLANT), PLANT, world=world, noise_px=0.3, seed=SEED)
    covers: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
    handover: list[int] = []

    def on_step(k: int, r: Any, p: Any) -> None:
        if r.status in ("moving", "recovering"):
            covers.append((p.q.copy(), r.q_ref.copy(), *r.boxes))
        if servo.corridor is None and not handover:
            handover.append(k)

    res = run_episode(servo, plant, max_steps=int(detour_steps) + 40, on_step=on_step, reset=False)
    assert handover, ("never reached the final image goal", servo.corridor_events)
    assert handover[0] < 0.85 * detour_steps, (handover[0], detour_steps, servo.corridor_events)
    assert any(e.startswith("shortcut") for e in servo.corridor_events), servo.corridor_events
    assert not any(res["violations"].values()), res["violations"]
    t = np.linspace(0.0, 1.0, 20)[:, None]
    for a, b, lo, hi in covers:
        S = a + t * (b - a)
        inside = np.all((lo[None] <= S[:, None]) & (S[:, None] <= hi[None]), axis=2).any(axis=1)
        assert inside.all(), f"an executed sample outside the step's certified cover: {S[~inside][0]}"
        d = np.array([world.distance(x) for x in S])
        assert np.all(d > world.margin), f"FCL distance {d.min():.4g} m <= margin {world.margin}"


def test_the_follower_never_commands_away_from_its_target_point() -> None:
    """``follow_speed`` on random budgets, a third of them excluding 0 (a joint moving faster
    than one period's velocity change, as at 100 Hz): the factor is >= 0 and at most 1/dt,
    every joint whose budget holds 0 stays inside it, and it is the largest such factor
    (1/dt or a joint at the bound on dq's side of its budget). The old formula took the negative ratio of a
    joint whose budget excludes 0 and drove the arm away from the corridor (the campaign's
    paper-simulation episode 41, stuck for its 20,000 steps)."""
    from controller.mpc_servo import follow_speed

    rng = np.random.default_rng(3)
    dt = 0.01
    negative = 0
    for _ in range(2000):
        dq = rng.normal(0.0, 0.05, 6) * (rng.random(6) > 0.1)
        centre = rng.normal(0.0, 0.3, 6) * (rng.random(6) < 0.33)
        half = rng.uniform(0.01, 0.3, 6)
        lo, hi = centre - half, centre + half
        with np.errstate(divide="ignore", invalid="ignore"):
            old = np.where(dq > 0, hi / dq, np.where(dq < 0, lo / dq, np.inf))
        negative += bool(np.min(old) < 0)
        s = follow_speed(dq, lo, hi, dt)
        assert 0.0 <= s <= 1.0 / dt
        holds = (lo <= 0.0) & (0.0 <= hi)
        v = s * dq
        assert np.all((lo[holds] - 1e-12 <= v[holds]) & (v[holds] <= hi[holds] + 1e-12)), (dq, lo, hi, s)
        up, down = (dq > 0) & (hi >= 0.0), (dq < 0) & (lo <= 0.0)  # the joints that can bound the speed along dq
        assert np.all(v[up] <= hi[up] + 1e-12) and np.all(v[down] >= lo[down] - 1e-12), (dq, lo, hi, s)
        at_bound = (up & np.isclose(v, hi)) | (down & np.isclose(v, lo))
        assert s == 1.0 / dt or at_bound.any(), (dq, lo, hi, s)
    assert negative > 300, "the draw must exercise budgets the old formula got wrong"


def test_a_replan_after_no_progress_goes_through_the_roadmap() -> None:
    """On a465-bin the straight segment q0 → goal is certified. A replan after no progress
    along the corridor takes the roadmap's route (milestones) rather than that segment, which
    is where the arm stalled (the campaign's a465-bin episode 81 replanned the same segment
    until its step limit); any other replan, and a roadmap with no route, keep the segment."""
    from controller.mpc_servo import NO_PROGRESS

    cell = load_cell("a465-bin")
    task = _task(cell)
    world = task.world
    goal = goal_configuration(cell, robot=task.robot, world=world).q
    assert Dcc(world).check(cell.q0, goal).free
    rm = Roadmap.load(ROADMAPS / "a465-bin-corridor.npz", cell)
    servo = MpcServo(task, Regions(Dcc(world), rm), goal_q=goal)
    after_stall = servo.plan(cell.q0, NO_PROGRESS)
    assert after_stall is not None and after_stall.milestones, servo.corridor_events
    assert np.allclose(after_stall.waypoints[0], cell.q0) and np.allclose(after_stall.waypoints[-1], goal)
    left = servo.plan(cell.q0, "left the corridor")
    assert left is not None and not left.milestones, servo.corridor_events
    no_route = Roadmap(rm.milestones, rm.clearance, rm.edges[:0], rm.boxes_lo[:0], rm.boxes_hi[:0], rm.box_edge[:0], dict(rm.meta))
    assert plan_corridor(cell.q0, goal, Dcc(world), no_route, direct=False) is None
    bare = MpcServo(task, Regions(Dcc(world), no_route), goal_q=goal)
    fallback = bare.plan(cell.q0, NO_PROGRESS)
    assert fallback is not None and not fallback.milestones, bare.corridor_events
