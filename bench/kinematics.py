"""Bench section ``kinematics``: forward kinematics + geometric Jacobian per configuration.

On the hot path twice: DCC poses every collision shape at each configuration it
evaluates, and the MPC needs the camera pose and Jacobian over its horizon. Measured for
the bundled A465 and UR5, one configuration at a time and as a batch of 10 (the MPC
horizon), for three implementations on the same configurations:

- numpy, chain path: ``Robot.pose_and_jacobian`` on a plain serial chain of revolute
  joints (the code the project had before prismatic and mimic joints);
- numpy, tree path: the same robot forced through the general path (mimic, prismatic,
  branching bodies), what a Panda-like arm pays;
- pinocchio (if installed): ``forwardKinematics`` + ``computeJointJacobians`` +
  ``getFrameJacobian`` on the same URDF, from Python, one call per configuration.

The largest difference from pinocchio is reported too: a fast wrong answer does not count.

Why numpy stays on the hot path (measured on the 2-core test machine under load): one
configuration costs pinocchio about 5 µs and numpy 70-120 µs, but a DCC distance query
(``CollisionWorld.body_distances``) costs 760-890 µs, of which forward kinematics is 8-13 %;
the MPC evaluates its horizon as one batch, where numpy (60-70 µs per 10) and a pinocchio
loop (about 50 µs) are even. Making pinocchio (a large compiled dependency) a runtime
requirement would buy at most ~10 % of a DCC query and cost the tests their independent
reference, so it is the test oracle and this bench's yardstick instead.
"""

from __future__ import annotations

import copy
import re
import time
from collections.abc import Callable, Sequence
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from bench.section import BenchContext, Figure, NoGc, section
from planner.robot import Robot

ROBOTS = (("crs_a465.urdf", None, None), ("ur5.urdf", "base_link", "tool0"))


def _per_call_us(fn: Callable[[Any], Any], inputs: Sequence[Any], repeat: int = 3) -> float:
    best = float("inf")
    with NoGc():
        for _ in range(repeat):
            t0 = time.perf_counter()
            for x in inputs:
                fn(x)
            best = min(best, (time.perf_counter() - t0) / len(inputs))
    return best * 1e6


def _pinocchio(path: Path, robot: Robot) -> Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]] | None:
    try:
        import pinocchio as pin
    except ImportError:
        return None
    # urdfdom does not know <capsule>; kinematics need no geometry
    xml = re.sub(r"<collision.*?</collision>", "", path.read_text(), flags=re.DOTALL)
    model = pin.buildModelFromXML(xml)
    data = model.createData()
    fid = model.getFrameId(robot.tip_link)
    idx = [model.joints[model.getJointId(n)].idx_q for n in robot.joint_names]
    cols = [model.joints[model.getJointId(n)].idx_v for n in robot.joint_names]
    neutral = pin.neutral(model)

    def run(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x = neutral.copy()
        x[idx] = q
        pin.forwardKinematics(model, data, x)
        pin.computeJointJacobians(model, data, x)
        pin.updateFramePlacement(model, data, fid)
        J = pin.getFrameJacobian(model, data, fid, pin.LOCAL_WORLD_ALIGNED)
        return data.oMf[fid].homogeneous, J[:, cols]

    return run


@section("kinematics", "FK + geometric Jacobian per configuration: numpy chain / tree path vs pinocchio")
def bench_kinematics(ctx: BenchContext, quick: bool) -> list[Figure]:
    out: list[Figure] = []
    n = 300 if quick else 3000
    for urdf, base, tip in ROBOTS:
        path = Path(str(resources.files("planner.robots").joinpath(urdf)))
        robot = Robot.from_urdf(path, base, tip)
        tree = copy.copy(robot)
        tree._simple = False
        rng = np.random.default_rng(0)
        Q = rng.uniform(robot.lower, robot.upper, size=(n, robot.dof))
        batches = [Q[i : i + 10] for i in range(0, n, 10)]
        name = urdf.removesuffix(".urdf")
        ctx.status(f"kinematics {name}")
        chain = _per_call_us(robot.pose_and_jacobian, Q)
        general = _per_call_us(tree.pose_and_jacobian, Q)
        chain10 = _per_call_us(robot.pose_and_jacobian, batches)
        out.append(Figure(f"{name}: one q, numpy chain path", chain, "µs", detail=f"{n} random configurations, best of 3"))
        out.append(Figure(f"{name}: one q, numpy tree path", general, "µs", detail="mimic/prismatic/branching bodies"))
        out.append(Figure(f"{name}: batch of 10, numpy chain path", chain10, "µs", detail="per batch (the MPC horizon)"))
        pin_run = _pinocchio(path, robot)
        if pin_run is None:
            out.append(Figure(f"{name}: pinocchio", float("nan"), "µs", detail="pinocchio not installed (pip install pin)"))
            continue
        worst = 0.0
        for q in Q[:200]:
            T_ref, J_ref = pin_run(q)
            T, J = tree.pose_and_jacobian(q)
            T1, J1 = robot.pose_and_jacobian(q)
            worst = max(worst, float(np.abs(T - T_ref).max()), float(np.abs(J - J_ref).max()), float(np.abs(T1 - T_ref).max()), float(np.abs(J1 - J_ref).max()))
        pin_one = _per_call_us(pin_run, Q)
        out.append(Figure(f"{name}: one q, pinocchio", pin_one, "µs", detail="from Python, one call per q"))
        out.append(Figure(f"{name}: batch of 10, pinocchio (loop)", 10 * pin_one, "µs"))
        out.append(Figure(f"{name}: largest difference numpy vs pinocchio", worst, "", 1e-9, detail="pose and Jacobian entries, 200 q, both numpy paths"))
    return out
