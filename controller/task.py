"""The servoing task a cell describes: robot, camera, image model, desired image, limits.

Everything here is the controller's *model* of the cell: the nominal (uncalibrated)
camera, the hand-measured mounting and the estimated target pose. The real camera and
the actual target live in the simulated plant (``sim.plant``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from controller.camera import Camera
from controller.image_model import ImageModel
from planner.cell import Cell
from planner.collision import CollisionWorld
from planner.robot import Robot
from planner.transforms import Array, inv_transform


@dataclass
class ServoTask:
    cell: Cell
    robot: Robot
    world: CollisionWorld
    camera: Camera
    model: ImageModel
    desired: Array  # (n, 2) desired pixels p*
    desired_camera_pose: Array | None  # oTc*, when the cell gives one

    @classmethod
    def from_cell(cls, cell: Cell, world: CollisionWorld | None = None) -> ServoTask:
        world = world or CollisionWorld.from_cell(cell)
        robot = world.robot
        camera = Camera.from_config(cell.camera)
        eTc = inv_transform(cell.camera.mount.matrix())
        model = ImageModel(robot, camera, eTc, cell.target.estimate.matrix(), np.asarray(cell.target.points, dtype=float))
        if cell.desired.features is not None:
            desired = np.asarray(cell.desired.features, dtype=float)
            oTc = None
        else:
            assert cell.desired.camera_pose is not None
            oTc = cell.desired.camera_pose.matrix()
            Pc = (inv_transform(oTc) @ np.c_[model.points_o, np.ones(model.n)].T)[:3].T
            desired = camera.project(Pc)
        return cls(cell, robot, world, camera, model, desired, oTc)

    @property
    def n_points(self) -> int:
        return self.model.n

    @property
    def dt(self) -> float:
        return self.cell.mpc.dt

    def image_error(self, features: Array) -> float:
        """Mean pixel distance of the tracked features to the desired ones (nan if none tracked)."""
        ok = np.isfinite(features).all(axis=1)
        if ok.all():
            d = features - self.desired
        elif not ok.any():
            return float("nan")
        else:
            d = features[ok] - self.desired[ok]
        dist = np.sqrt((d * d).sum(axis=1))  # np.linalg.norm(d, axis=1), without its dispatch
        return float(dist.sum() / dist.shape[0])  # dist.mean(): the same sum and division, without its wrapper
