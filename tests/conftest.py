from __future__ import annotations

import numpy as np
import pytest

from planner.cell import Cell, load_cell
from planner.collision import CollisionWorld
from planner.robot import Robot


@pytest.fixture(scope="session")
def experiment_cell() -> Cell:
    return load_cell("paper-experiment")


@pytest.fixture(scope="session")
def simulation_cell() -> Cell:
    return load_cell("paper-simulation")


@pytest.fixture(scope="session")
def a465(experiment_cell: Cell) -> Robot:
    return Robot.from_urdf(experiment_cell.urdf_path())


@pytest.fixture(scope="session")
def experiment_world(experiment_cell: Cell) -> CollisionWorld:
    return CollisionWorld.from_cell(experiment_cell)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)
