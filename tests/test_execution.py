"""The certificate covers what the arm executes: latency, the quintic-PID inner loop at
1 kHz, encoder error, the brake; the executed velocity stays within the limits.

Every check here is against the plant's executed 1 kHz trajectory (ground truth the
controller never sees) or dense FCL distances, not against the controller's own model.
"""

from __future__ import annotations

import numpy as np
import pytest

from controller.execution import H_ACC, H_POS, H_VEL_MIN, ExecutionModel
from controller.mpc import MpcSettings
from controller.mpc_servo import MpcServo
from controller.step import MOVING
from controller.task import ServoTask
from planner.cell import ExecutionSpec, QuinticPidGains, load_cell
from planner.collision import CollisionWorld
from planner.dcc import Dcc
from sim.certificate_audit import CertificateAudit
from sim.plant import Plant, _quintic, _quintic_eval, make_plant


def run_and_check(cell, steps: int, settings: MpcSettings | None = None, seed: int = 3, q0=None, blackout: range = range(0), **plant_kw):
    """Run the MPC against the realistic plant of ``cell`` and check, for every moving
    answer, that all executed 1 kHz samples from the q reading to valid_until (and, when
    stops follow, through the brake until the next command) lie in the answer's boxes.
    During ``blackout`` steps the tracker loses every feature: the controller stops and
    the arm brakes, the hardest case for the tolerance.
    Returns (samples outside, worst per-joint excursion outside [rad], plant, answers)."""
    task = ServoTask.from_cell(cell)
    ctrl = MpcServo(task, settings=settings)
    plant = make_plant(cell, "realistic", world=task.world, noise_px=0.3, dropout=0.01, seed=seed, q0=q0, **plant_kw)
    ex = cell.execution
    audit = CertificateAudit(ex.q_latency_s, plant.t, plant.q)
    answers = []
    for _ in range(steps):
        q, f, t = plant.measure()
        if len(answers) in blackout:
            f = np.full_like(f, np.nan)
        r = ctrl.step(q, f, t)
        answers.append((t, r))
        audit.answer(t, r.boxes, r.valid_until)
        if r.boxes is not None:
            assert r.valid_until == pytest.approx(t + ex.command_latency_s + plant.dt)
        if r.status == "converged":
            break
        plant.apply(r.qdot, plant.dt, q_ref=r.q_ref if r.status in MOVING else None)
        audit.executed(*plant.last_path[:2])
    res = audit.result()
    outside, worst = res.samples_outside, res.worst_excursion_rad
    return outside, worst, plant, answers


@pytest.fixture(scope="module")
def experiment():
    return load_cell("paper-experiment")


def test_certificate_contains_the_executed_1khz_path(experiment):
    """Every moving answer's boxes hold the executed 1 kHz motion (latency, quintic-PID,
    friction, coupling, vibration, encoder error), through a tracker blackout's brake."""
    outside, worst, plant, answers = run_and_check(experiment, 120, blackout=range(40, 44))
    statuses = {r.status for _, r in answers}
    assert "moving" in statuses and "stopped" in statuses
    assert outside == 0, f"{outside} executed samples outside the certificate (by up to {worst:.2e} rad)"
    assert plant.violations == {"joint": 0, "velocity": 0, "fov": 0, "collision": 0}
    assert plant.max_velocity_ratio <= 1.0  # measured on the executed 1 kHz velocities


def test_a_run_of_stops_continues_one_brake():
    """Twenty stop answers in a row on the 100 Hz paper-simulation cell (a tracker blackout
    longer than a brake) continue the brake that the last moving answer certified. Restarting
    the brake at every stop (its min-jerk ramp begins with zero deceleration) let the arm
    glide on at nearly full speed and out of that answer's boxes (0.057 rad in campaign
    episode 26, seed 7)."""
    cell = load_cell("paper-simulation")
    outside, worst, plant, answers = run_and_check(cell, 70, blackout=range(40, 60))
    assert [r.status for _, r in answers[40:60]] == ["stopped"] * 20
    assert max(np.abs(answers[39][1].qdot)) > 0.2  # it was moving fast when the tracker went blind
    assert outside == 0, f"{outside} executed samples outside the certificate (by up to {worst:.2e} rad)"
    assert plant.violations == {"joint": 0, "velocity": 0, "fov": 0, "collision": 0}


def test_a_session_that_keeps_stopping_keeps_a_bounded_state_cache():
    """A converged or blind session steps on with stop answers; each step asks the model of
    the motion in force for new times while its pieces stay the same. Its cache of states
    stays bounded (it grew by two entries a step: 65 MB an hour for one session at 30 Hz)."""
    task = ServoTask.from_cell(load_cell("paper-experiment"))
    servo = MpcServo(task)
    q = np.asarray(task.cell.q0, dtype=float)
    servo.step(q, task.model.features(q), 0.0)  # one moving answer: a motion in force, then its brake
    blind = np.full((task.n_points, 2), np.nan)
    for k in range(1, 1000):
        r = servo.step(q, blind, 0.1 * k)
        assert r.status == "stopped"
    assert len(servo.nominal._states) <= 16


def test_a_too_small_tracking_tolerance_is_caught(experiment):
    """The containment test has teeth: the same episode with a tolerance of 0 leaves the boxes."""
    lying = experiment.model_copy(update={"execution": experiment.execution.model_copy(update={"tracking_tolerance_rad": 0.0})})
    outside, worst, _, _ = run_and_check(lying, 120, blackout=range(40, 44))
    assert outside > 0 and worst > 0.0


def test_control_horizon_above_one_certifies_what_is_executed(experiment):
    outside, _, plant, answers = run_and_check(experiment, 60, settings=MpcSettings(Np=10, Nc=3, dt=0.1, W=10000.0))
    assert outside == 0
    assert sum(r.status == "moving" for _, r in answers) > 30
    assert plant.violations["collision"] == 0 and plant.violations["velocity"] == 0


def test_answer_fields_are_consistent(experiment):
    """q_ref = q_start + dt·q̇ exactly (no clipping), one dt, the boxes contain q and q_ref,
    valid_until = t + command latency + dt, and every box is certified by independent FCL sampling."""
    task = ServoTask.from_cell(experiment)
    ctrl = MpcServo(task)
    plant = make_plant(experiment, "realistic", world=task.world, seed=5)
    world = task.world
    rng = np.random.default_rng(0)
    for _ in range(25):
        q, f, t = plant.measure()
        r = ctrl.step(q, f, t)
        assert r.status == "moving"
        assert np.array_equal(r.q_ref, r.q_start + ctrl.dt * r.qdot)
        assert ctrl.dt == ctrl.mpc.s.dt
        lo, hi = r.boxes
        for p in (q, r.q_start, r.q_ref):
            assert np.any(np.all((lo <= p) & (p <= hi), axis=1))
        assert np.all(lo >= task.robot.lower) and np.all(hi <= task.robot.upper)
        for b in range(len(lo)):
            S = lo[b] + rng.random((40, lo.shape[1])) * (hi[b] - lo[b])
            assert np.min(world.distance(S)) > experiment.collision.margin
        rlo, rhi = r.region
        S = rlo + rng.random((40, len(rlo))) * (rhi - rlo)
        assert np.min(world.distance(S)) > experiment.collision.margin  # the planning region is certified too
        plant.apply(r.qdot, plant.dt, q_ref=r.q_ref)


def test_budget_keeps_the_quintic_within_velocity_and_acceleration(experiment):
    """Independent check of the shaping constants: dense evaluation of the plant's quintic."""
    task = ServoTask.from_cell(experiment)
    ex = ExecutionModel.from_cell(experiment, task.robot.velocity_limit, 0.1)
    rng = np.random.default_rng(1)
    v = task.robot.velocity_limit
    tt = np.linspace(0.0, 0.1, 2001)[:, None]
    for _ in range(300):
        qp = rng.uniform(-1, 1, 6) * v * (1 - ex.velocity_margin)
        want = rng.uniform(-3, 3, 6) * v
        cmd, _ = ex.shape(want, qp)
        c = _quintic(np.zeros(6), qp, 0.1 * cmd, cmd, 0.1)
        _, rd, rdd = _quintic_eval(c, tt)
        assert np.all(np.abs(rd) <= (1 - ex.velocity_margin) * v * (1 + 1e-9))
        assert np.all(np.abs(rdd) <= (1 - ex.velocity_margin) * ex.accel * (1 + 1e-9))
    assert H_POS == pytest.approx(16 / 81) and H_VEL_MIN == pytest.approx(-0.512) and H_ACC == pytest.approx(3.9402, abs=1e-4)


def test_velocity_ground_truth_is_the_executed_motion(experiment):
    """An unshaped step from rest to the velocity limit overshoots in the quintic-PID loop:
    the plant's ground truth sees it (the commanded q̇ itself is within the limit)."""
    plant = Plant.from_cell(experiment, execution=experiment.execution)
    qdot = plant.robot.velocity_limit * np.array([1, 0, 0, 0, 0, 0.0])
    truth = plant.apply(qdot, plant.dt, q_ref=plant.q + plant.dt * qdot)
    assert truth.violations["velocity"] and truth.max_velocity_ratio > 1.3


def test_certify_box_is_sound_against_dense_fcl(experiment):
    world = CollisionWorld.from_cell(experiment)
    dcc = Dcc(world)
    rng = np.random.default_rng(2)
    lo_l, hi_l = world.robot.lower, world.robot.upper
    accepted = 0
    for _ in range(60):
        c = experiment.q0 + rng.normal(0, 0.3, 6)
        h = rng.uniform(0.0, 0.03, 6)
        ok, _ = dcc.certify_box(c - h, c + h)
        if not ok:
            continue
        accepted += 1
        S = (c - h) + rng.random((60, 6)) * 2 * h
        corners = c + h * (2 * rng.integers(0, 2, (20, 6)) - 1)
        assert np.min(world.distance(np.vstack([S, corners]))) > dcc.margin
    assert accepted > 5
    with pytest.raises(ValueError):
        dcc.certify_box(lo_l, lo_l - 1.0)


def test_certify_polyline_covers_and_refuses(experiment):
    world = CollisionWorld.from_cell(experiment)
    dcc = Dcc(world)
    a = experiment.q0
    b = a + np.array([0.2, -0.1, 0.1, 0.0, 0.05, 0.0])
    w = np.full(6, 0.002)
    cover = dcc.certify_polyline(np.vstack([a, b]), w)
    assert cover.ok
    for s in np.linspace(0, 1, 50):
        p = a + s * (b - a) + w * np.sign(np.sin(7 * s + np.arange(6)))
        assert np.any(np.all((cover.boxes_lo <= p + 1e-12) & (p - 1e-12 <= cover.boxes_hi), axis=1))
    far = dcc.certify_polyline(np.vstack([a, a + 3.0]), w, max_boxes=2)
    assert not far.ok and len(far.boxes_lo) == 0


def test_stop_answers_return_the_measured_q_unclipped(experiment):
    task = ServoTask.from_cell(experiment)
    ctrl = MpcServo(task)
    plant = make_plant(experiment, "realistic", world=task.world)
    q, f, t = plant.measure()
    far = q.copy()
    far[1] = task.robot.upper[1] + 0.08  # beyond the recovery range
    r = ctrl.step(far, f, t)
    assert r.status == "stopped" and r.reason == "out_of_limits"
    assert np.array_equal(r.q_ref, far) and not np.any(r.qdot)


def test_recovery_from_past_a_joint_limit(experiment):
    """0.03 rad past a limit: recovering steps certified against collision bring it back
    inside, then the servo continues; the old code clipped q, or stopped forever."""
    task = ServoTask.from_cell(experiment)
    ctrl = MpcServo(task)
    for j in (5, 3, 0, 4):  # a joint whose excursion past its limit is collision-free
        q0 = experiment.q0.copy()
        q0[j] = task.robot.upper[j] + 0.03
        if task.world.distance(q0) > 0.03:
            break
    else:
        raise AssertionError("no collision-free configuration past a limit")
    plant = make_plant(experiment, "realistic", world=task.world, q0=q0)
    statuses = []
    for _ in range(40):
        q, f, t = plant.measure()
        r = ctrl.step(q, f, t)
        statuses.append(r.status)
        if r.status == "recovering":
            assert r.reason == "joint_limits" and r.qdot[j] < 0
            assert r.boxes is not None and r.valid_until is not None
        plant.apply(r.qdot, plant.dt, q_ref=r.q_ref if r.status in MOVING else None)
    assert statuses[0] == "recovering"
    assert statuses[-1] != "recovering"  # done: back inside, the servo goes on (or stops for its own reasons)
    assert task.robot.upper[j] - 0.002 <= plant.q[j] <= task.robot.upper[j]


def _inside_margin(cell, world, rng):
    """A configuration 3-8 mm from the obstacles (inside the 10 mm margin), found by walking
    from the start towards the table."""
    q0 = cell.q0
    for _ in range(400):
        d = rng.normal(0, 1, 6)
        d /= np.linalg.norm(d)
        lo, hi = 0.0, 1.5
        if world.distance(q0 + hi * d) > 0.003:
            continue
        for _ in range(30):
            m = (lo + hi) / 2
            if world.distance(q0 + m * d) > 0.006:
                lo = m
            else:
                hi = m
        q = q0 + lo * d
        if 0.003 < world.distance(q) < 0.008 and np.all(q > world.robot.lower) and np.all(q < world.robot.upper):
            return q
    raise AssertionError("no configuration inside the margin found")


def test_recovery_from_inside_the_margin(experiment):
    """Inside the margin: recovering steps, the clearance strictly increases step by step
    (dense FCL), never a collision, until the margin is regained."""
    task = ServoTask.from_cell(experiment)
    world = task.world
    q_in = _inside_margin(experiment, world, np.random.default_rng(4))
    ctrl = MpcServo(task)
    plant = make_plant(experiment, "realistic", world=world, q0=q_in, seed=1)
    clear = [world.distance(plant.q)]
    statuses = []
    for _ in range(60):
        q, f, t = plant.measure()
        r = ctrl.step(q, f, t)
        statuses.append(r.status)
        if r.status != "recovering":
            break
        assert r.reason == "margin" and r.boxes is not None
        plant.apply(r.qdot, plant.dt, q_ref=r.q_ref)
        clear.append(world.distance(plant.q))
    assert statuses[0] == "recovering"
    assert statuses[-1] != "recovering" or len(statuses) == 60
    assert np.all(np.diff(clear) > -1e-4)
    assert clear[-1] > clear[0] + 0.002
    assert plant.violations["collision"] == 0 and plant.min_clearance > 0


def test_realistic_plant_timing(experiment):
    """q is read q_latency late with bounded encoder error, the newest frame is one frame
    (1/30 s) old at every 0.1 s step, and a command takes effect command_latency after t."""
    ex = experiment.execution
    plant = make_plant(experiment, "realistic", seed=2)
    qdot = 0.5 * plant.robot.velocity_limit
    for k in range(1, 6):
        plant.apply(qdot, plant.dt, q_ref=plant.q + plant.dt * qdot)
        q, _, t = plant.measure()
        assert t == pytest.approx(0.1 * k)
        assert np.all(np.abs(q - plant.q_at(t - ex.q_latency_s)) <= ex.q_noise_rad)
        assert not np.allclose(plant.q_at(t - ex.q_latency_s), plant.q)  # really late
        assert plant.frame_time == pytest.approx(t - 1.0 / 30.0)
    v_before = plant.qdot.copy()
    plant.apply(np.zeros(6), plant.dt)  # a stop: brake, from t + command latency
    times, _, V = plant.last_path
    early = times <= plant.t - plant.dt + ex.command_latency_s - 1e-9
    assert np.allclose(V[early], v_before, atol=0.05 * np.abs(v_before).max())  # the previous command still runs
    assert np.abs(V[-1]).max() < 0.1 * np.abs(v_before).max()  # braked within the period (the vibration remains)


def test_execution_section_is_validated():
    import tomllib
    from importlib import resources

    from planner.cell import CellError, parse_cell

    data = tomllib.loads(resources.files("planner.cells").joinpath("paper_experiment.toml").read_text())
    for patch, needle in (
        ({"q_latency_s": float("nan")}, "execution.q_latency_s"),
        ({"command_latency_s": -0.001}, "execution.command_latency_s"),
        ({"tracking_tolerance_rad": [0.001] * 5}, "execution.tracking_tolerance_rad"),
        ({"accel_limit_rad_s2": [0.0] * 6}, "execution.accel_limit_rad_s2"),
        ({"inner_loop": "pd"}, "execution.inner_loop"),
        ({"rate_hz": 15.0}, "execution.rate_hz"),
        ({"velocity_margin": 0.7}, "execution.velocity_margin"),
        ({"latency": 0.1}, "execution.latency"),
    ):
        bad = {**data, "execution": {**data["execution"], **patch}}
        with pytest.raises(CellError) as exc:
            parse_cell(bad, "cell.toml")
        assert needle in str(exc.value) and "cell.toml" in str(exc.value), (patch, str(exc.value))
    assert parse_cell({k: v for k, v in data.items() if k != "execution"}).execution == ExecutionSpec()
