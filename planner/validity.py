"""OMPL adapters: the joint box as a state space, exact clearance as state validity, DCC as
the motion validator, and OMPL's own fixed-resolution checking for comparison.

OMPL separates state space, validity checker, motion validator and planner; DCC is a
motion validator, so every OMPL planner can use it unchanged.
"""

from __future__ import annotations

import numpy as np
from ompl import base as ob
from ompl import util as ou

from planner.dcc import Dcc
from planner.transforms import Array

ou.setLogLevel(ou.LOG_WARN)


def joint_space(lower: Array, upper: Array) -> ob.RealVectorStateSpace:
    space = ob.RealVectorStateSpace(len(lower))
    bounds = ob.RealVectorBounds(len(lower))
    for i, (lo, hi) in enumerate(zip(lower, upper)):
        bounds.setLow(i, float(lo))
        bounds.setHigh(i, float(hi))
    space.setBounds(bounds)
    return space


def state_array(state: ob.State, dof: int) -> Array:
    return np.fromiter((state[i] for i in range(dof)), dtype=float, count=dof)


class ClearanceChecker(ob.StateValidityChecker):
    """Valid when every body is farther than the margin from every obstacle (η > 0)."""

    def __init__(self, si: ob.SpaceInformation, dcc: Dcc) -> None:
        super().__init__(si)
        self.dcc = dcc
        self.dof = dcc.robot.dof
        self.calls = 0

    def isValid(self, state: ob.State) -> bool:
        self.calls += 1
        return bool(np.all(self.dcc.eta(state_array(state, self.dof)) > 0))


class DccMotionValidator(ob.MotionValidator):
    """checkMotion by DCC; the boxes of every certified motion are kept by endpoint pair."""

    def __init__(self, si: ob.SpaceInformation, dcc: Dcc, keep_boxes: bool = True) -> None:
        super().__init__(si)
        self.dcc = dcc
        self.dof = dcc.robot.dof
        self.keep_boxes = keep_boxes
        self.boxes: dict[tuple[bytes, bytes], tuple[Array, Array]] = {}
        self.checked = 0
        self.certified = 0

    def checkMotion(self, s1: ob.State, s2: ob.State) -> bool:
        a, b = state_array(s1, self.dof), state_array(s2, self.dof)
        res = self.dcc.check(a, b)
        self.checked += 1
        if res.free:
            self.certified += 1
            if self.keep_boxes:
                self.boxes[(a.tobytes(), b.tobytes())] = (res.boxes_lo, res.boxes_hi)
        return res.free

    def boxes_for(self, a: Array, b: Array) -> tuple[Array, Array] | None:
        return self.boxes.get((a.tobytes(), b.tobytes())) or self.boxes.get((b.tobytes(), a.tobytes()))


def equal_safety_resolution(space: ob.RealVectorStateSpace, dcc: Dcc) -> float:
    """OMPL's checking resolution (fraction of the space extent) at which no robot point moves
    more than the margin δ between two checked states.

    By Cauchy-Schwarz, Σ_j r_j·|Δq_j| <= |r|₂·|Δq|₂, so states |Δq|₂ <= δ / |r|₂ apart are
    close enough; the checker then demands clearance 1.5·δ at each state, which leaves
    at least δ between them: the same guarantee DCC gives.
    """
    step = dcc.margin / float(np.linalg.norm(dcc.r))
    return step / space.getMaximumExtent()


class FixedResolutionChecker(ob.StateValidityChecker):
    """State validity for OMPL's discrete motion validator at equal safety: clearance > 1.5·δ."""

    def __init__(self, si: ob.SpaceInformation, dcc: Dcc, factor: float = 1.5) -> None:
        super().__init__(si)
        self.dcc = dcc
        self.dof = dcc.robot.dof
        self.need = (factor - 1.0) * dcc.margin
        self.calls = 0

    def isValid(self, state: ob.State) -> bool:
        self.calls += 1
        world = self.dcc.world
        d = world.body_distances(state_array(state, self.dof)) - self.dcc.margin - world.distance_tolerance
        return bool(np.all(d > self.need))


class SeededSampler(ob.ValidStateSampler):
    """Uniform valid states from a numpy generator, so a roadmap depends on its seed alone.

    OMPL's own RNG takes a seed only before its first use in the process (any earlier
    ``SpaceInformation.setup()`` starts it), so builds after other OMPL use would not
    repeat; this sampler makes them repeat.
    """

    def __init__(self, si: ob.SpaceInformation, checker: ClearanceChecker, lower: Array, upper: Array, rng: np.random.Generator, attempts: int = 1000) -> None:
        super().__init__(si)
        self.checker = checker
        self.lower, self.upper = lower, upper
        self.rng = rng
        self.attempts = attempts

    def sample(self, state: ob.State) -> bool:
        for _ in range(self.attempts):
            q = self.rng.uniform(self.lower, self.upper)
            for i, x in enumerate(q.tolist()):
                state[i] = x
            if self.checker.isValid(state):
                return True
        return False

    def sampleNear(self, state: ob.State, near: ob.State, distance: float) -> bool:
        return self.sample(state)
