"""A margin retreat keeps the joint limits (a465-post campaign episode 3, replayed).

In the grown-regions a465-post campaign (seed 7, mpc-roadmap, episode 3) the arm held
joint 5 about 0.6 mrad above its lower limit, 1.7 mm outside the collision margin. The
MPC's command could not be certified that near the margin, so the step retreated along
the clearance gradient, whose joint-5 component points out of the lower limit; the
retreat's cover was certified against collision only, reached 4.5 mrad past the limit,
and the executed 1 kHz motion went 2.5 mrad past it (then a joint-limit retreat brought
it back): 20 joint-limit violations in 10 such pairs, every executed sample inside its
answer's boxes. These tests start from that measured q (and from it moved into the
margin) and check the retreat against the realistic plant's executed motion.
"""

from __future__ import annotations

import numpy as np
import pytest

from controller.mpc_servo import MpcServo
from controller.step import MOVING
from controller.task import ServoTask
from planner.cell import load_cell
from sim.plant import make_plant

# the measured q at step 459 of the replay: joint 5 (index 4) 0.59 mrad above its lower limit
Q_NEAR = np.array([0.5287554688790767, -0.18938929392955053, 0.9090568978520662, -2.3430632359901913, -1.8320007529545859, 2.6815203476235685])
J = 4


@pytest.fixture(scope="module")
def post():
    cell = load_cell("a465-post")
    return cell, ServoTask.from_cell(cell)


def _into_margin(task, q):
    """q moved against the clearance gradient (joint 5 held) until 0.5 mm inside the margin."""
    dcc = MpcServo(task).dcc
    g = np.array([(np.min(dcc.eta(q + e)) - np.min(dcc.eta(q - e))) / 2e-3 for e in 1e-3 * np.eye(6)])
    d = -g
    d[J] = 0.0
    d /= np.linalg.norm(d)
    for s in np.linspace(0.0, 0.05, 501):
        if np.min(dcc.eta(q + s * d)) <= -5e-4:
            return q + s * d
    raise AssertionError("no configuration inside the margin found")


def _run(cell, task, q0, steps):
    """The servo from rest at q0 on the realistic plant: (answers, executed samples per answer)."""
    ctrl = MpcServo(task)
    plant = make_plant(cell, "realistic", world=task.world, q0=q0, seed=1)
    out = []
    for _ in range(steps):
        q, f, t = plant.measure()
        r = ctrl.step(q, f, t)
        if r.status == "converged":
            break
        plant.apply(r.qdot, plant.dt, q_ref=r.q_ref if r.status in MOVING else None)
        out.append((q, r, plant.last_path[1].copy()))
    return out, plant


@pytest.mark.parametrize("where", ["near the margin", "inside the margin"])
def test_margin_retreat_keeps_the_joint_limits(post, where):
    """The first answer is a margin retreat; its boxes do not reach past joint 5's lower
    limit farther than the box around the measured q itself, its command does not drive
    joint 5 outward, and the executed 1 kHz motion of that and the next steps stays inside
    the joint limits and inside each answer's boxes (the old retreat went 2.4 mrad past)."""
    cell, task = post
    rob = task.robot
    q0 = Q_NEAR if where == "near the margin" else _into_margin(task, Q_NEAR)
    assert 0.0 < q0[J] - rob.lower[J] < 1e-3
    answers, plant = _run(cell, task, q0, 6)
    q, r, _ = answers[0]
    assert r.status == "recovering" and r.reason == "margin"
    assert r.qdot[J] >= 0.0
    w = MpcServo(task).execution.inflation(np.zeros(6), r.qdot)  # from rest: no velocity in force
    assert np.all(r.boxes[0] >= np.minimum(rob.lower, q - w) - 1e-12) and np.all(r.boxes[1] <= np.maximum(rob.upper, q + w) + 1e-12)
    for q, r, Q in answers:
        if r.boxes is None:
            continue
        lo, hi = r.boxes
        inside = np.all((Q[:, None, :] >= lo[None]) & (Q[:, None, :] <= hi[None]), axis=2).any(axis=1)
        assert inside.all(), f"{(~inside).sum()} executed samples outside the {r.status} answer's boxes"
    lowest = min(float(Q[:, J].min()) for _, _, Q in answers) - rob.lower[J]
    assert plant.violations["joint"] == 0, f"executed joint 5 {lowest:.2e} rad from its lower limit"
    assert plant.violations["collision"] == 0
