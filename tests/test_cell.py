"""Cells: the bundled ones load and make sense; every malformed cell gets an error naming file and field."""

from __future__ import annotations

import tomllib
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from planner.cell import BUNDLED_CELLS, CellError, load_cell, parse_cell
from planner.collision import CollisionWorld
from planner.robot import Robot
from planner.transforms import inv_transform


def _bundled_text(name: str) -> str:
    return resources.files("planner.cells").joinpath(f"{name.replace('-', '_')}.toml").read_text()


@pytest.mark.parametrize("name", BUNDLED_CELLS)
def test_bundled_cells_load(name: str) -> None:
    cell = load_cell(name)
    assert cell.name == name
    assert len(cell.target.points) == 10
    P = np.asarray(cell.target.points)
    assert np.linalg.matrix_rank(P[1:] - P[0]) == 3, "target points must not be coplanar"
    robot = Robot.from_cell(cell)
    assert robot.within_limits(cell.q0)


@pytest.mark.parametrize("name", BUNDLED_CELLS)
def test_start_sees_every_point_and_is_free(name: str) -> None:
    cell = load_cell(name)
    robot = Robot.from_cell(cell)
    world = CollisionWorld.from_cell(cell, robot)
    assert world.distance(cell.q0) > cell.collision.margin
    for cam, pose in ((cell.actual_camera or cell.camera, cell.target.actual), (cell.camera, cell.target.estimate)):
        bTc = robot.fk(cell.q0) @ inv_transform(cam.mount.matrix())
        P = np.c_[np.asarray(cell.target.points), np.ones(10)]
        Pc = (inv_transform(bTc) @ pose.matrix() @ P.T)[:3].T
        assert np.all(Pc[:, 2] > 0.1)
        u = cam.f * cam.ku * Pc[:, 0] / Pc[:, 2] + cam.u0
        v = cam.f * cam.kv * Pc[:, 1] / Pc[:, 2] + cam.v0
        umin, umax, vmin, vmax = cam.bounds
        assert np.all((u > umin) & (u < umax) & (v > vmin) & (v < vmax)), (u, v)


def test_experiment_numbers_are_the_papers(experiment_cell) -> None:
    c = experiment_cell
    assert c.camera.f == 0.0048 and c.camera.bounds == (1, 1023, 1, 767)
    assert abs(c.camera.ku - 1 / 4.65e-6) < 1e-3
    assert (c.mpc.Np, c.mpc.Nc, c.mpc.dt, c.mpc.W) == (10, 1, 0.1, 10000.0)
    books = {o.name: o for o in c.obstacles}
    assert books["binder"].size == [0.290, 0.270, 0.040]
    np.testing.assert_allclose(books["textbook_1"].pose.matrix()[:3, 3], [-0.030, 0.570, 0.185])
    assert c.robot.velocity_scale == 0.05


def test_simulation_numbers_are_the_papers(simulation_cell) -> None:
    c = simulation_cell
    assert (c.mpc.Np, c.mpc.Nc, c.mpc.dt, c.mpc.W) == (5, 1, 0.01, 2500.0)
    np.testing.assert_allclose(c.target.actual.matrix()[:3, 3], [-0.28, 0.51, 0.14])


def test_unknown_name_lists_bundled(tmp_path: Path) -> None:
    with pytest.raises(CellError, match="paper-experiment"):
        load_cell("no-such-cell")


def _mutate(tmp_path: Path, old: str, new: str) -> Path:
    text = _bundled_text("paper-experiment")
    assert old in text, old
    path = tmp_path / "cell.toml"
    path.write_text(text.replace(old, new, 1))
    return path


@pytest.mark.parametrize(
    "old, new, field, needle",
    [
        ("f = 0.0048", "f = -0.0048", "camera.f", "greater than or equal to 0.0001"),
        ("tracking_tolerance_rad = 0.001", "tracking_tolerance_rad = -0.001", "execution.tracking_tolerance_rad", "greater than or equal to 0"),
        ("tracking_tolerance_rad = 0.001", "tracking_tolerance_rad = 0.6", "execution.tracking_tolerance_rad", "less than or equal to 0.5"),
        ("f = 0.0048", 'f = "big"', "camera.f", "valid number"),
        ("f = 0.0048\n", "", "camera.f", "Field required"),
        ("skew_deg = 90\numin", "skew_deg = 90\nfocal = 3\numin", "camera.focal", "unknown field"),
        ('rot = "Rz(60)"', 'rot = "Rq(60)"', "obstacles.0.pose.rot", "cannot read rotation"),
        ("size = [0.255, 0.175, 0.025]", "size = [0.255, 0.175]", "obstacles.0", "takes 3 size"),
        ("size = [0.255, 0.175, 0.025]", "size = [0.255, 0.0, 0.025]", "obstacles.0", "positive"),
        ('shape = "box"', 'shape = "torus"', "obstacles.0.shape", "box"),
        ("Np = 10", "Np = 0", "mpc.Np", "greater than or equal to 2"),
        ("Nc = 1", "Nc = 20", "mpc.Nc", "less than or equal"),
        ("margin = 0.01", "margin = -1", "collision.margin", "greater than or equal"),
        ("velocity_scale = 0.05", "velocity_scale = 5", "robot.velocity_scale", "less than or equal to 1"),
        ("umin = 1\numax = 1023", "umin = 1023\numax = 1", "camera", "umin < umax"),
        ('camera_pose = { xyz = [0.0, 0.0, 0.25], rot = "Rx(180)" }', "", "desired", "exactly one"),
        ("[-0.078,  0.000, 0.020],", "[-0.078, 0.000],", "target.points.0", "at least 3"),
        ("estimate = {", "estimated = {", "target.estimated", "unknown field"),
        # issue 10: every number finite and in range, strict types
        ('rot = "Rz(60)"', 'rot = "Rz(1e400)"', "obstacles.0.pose.rot", "finite number within ±3600 deg"),
        ("size = [0.255, 0.175, 0.025]", "size = [1e300, 0.175, 0.025]", "obstacles.0", "[0.001, 10] m"),
        ("size = [0.255, 0.175, 0.025]", "size = [0.255, nan, 0.025]", "obstacles.0.size.1", "finite number"),
        ("xyz = [-0.030, 0.570, 0.185]", "xyz = [15.0, 15.0, 0.185]", "obstacles.0.pose.xyz", "at most 20 m"),
        ("Np = 10", "Np = 31", "mpc.Np", "less than or equal to 30"),
        ("Np = 10", 'Np = "10"', "mpc.Np", "valid integer"),
        ("dt = 0.1", "dt = 1e-300", "mpc.dt", "greater than or equal to 0.01"),
        ("Q = 1.0", "Q = inf", "mpc.Q", "finite number"),
        ("fov_margin_px = 10.0", "fov_margin_px = nan", "mpc.fov_margin_px", "finite number"),
        ("u0 = 512", "u0 = 1e300", "camera.u0", "less than or equal"),
        ("ku = 215053.76344086\nkv", "ku = 1e-300\nkv", "camera.ku", "greater than or equal"),
        ("skew_deg = 90\numin", "skew_deg = 1e-9\numin", "camera.skew_deg", "greater than or equal to 45"),
        ("width = 1024", "width = 1e9", "camera.width", "valid integer"),
        ("margin = 0.01", 'margin = "0.01"', "collision.margin", "valid number"),
        ("margin = 0.01", "margin = 0.01\nself_margin = -0.001", "collision.self_margin", "greater than or equal to 0"),
        ("margin = 0.01", "margin = 0.01\nself_margin = nan", "collision.self_margin", "finite number"),
        ("margin = 0.01", "margin = 0.01\nself_margin = inf", "collision.self_margin", "finite number"),
        ("margin = 0.01", "margin = 0.01\nself_margin = 0.5", "collision.self_margin", "less than or equal to 0.2"),
        ("margin = 0.01", 'margin = 0.01\nself_margin = "0.005"', "collision.self_margin", "valid number"),
    ],
)
def test_malformed_cell_names_file_and_field(tmp_path: Path, old: str, new: str, field: str, needle: str) -> None:
    path = _mutate(tmp_path, old, new)
    with pytest.raises(CellError) as err:
        load_cell(path)
    msg = str(err.value)
    assert str(path) in msg and field in msg and needle in msg, msg


@pytest.mark.parametrize(
    "old, new, needle",
    [
        ("q_deg = [69.6, 14.3, 76.7, -161.0, -90.2, 68.8]", "q_deg = [0, 0, 0]", "start.q_deg: the robot has 6 joints"),
        ("q_deg = [69.6, 14.3, 76.7, -161.0, -90.2, 68.8]", "q_deg = [0, 0, 0, 0, 170, 0]", "outside the joint limits"),
        ('urdf = "crs_a465.urdf"', 'urdf = "missing.urdf"', "robot.urdf: file 'missing.urdf' not found"),
        ("[robot]", "[robot\n", "not valid TOML"),
    ],
)
def test_malformed_cell_semantics(tmp_path: Path, old: str, new: str, needle: str) -> None:
    path = _mutate(tmp_path, old, new)
    with pytest.raises(CellError) as err:
        load_cell(path)
    assert str(path) in str(err.value) and needle in str(err.value), str(err.value)


def test_broken_urdf_is_reported_through_the_cell(tmp_path: Path) -> None:
    (tmp_path / "broken.urdf").write_text("<robot name='x'><link name='a'/><joint name='j' type='revolute'/></robot>")
    path = _mutate(tmp_path, 'urdf = "crs_a465.urdf"', 'urdf = "broken.urdf"')
    with pytest.raises(CellError) as err:
        load_cell(path)
    assert "broken.urdf" in str(err.value) and "joint 'j'" in str(err.value)


def test_a_robot_shape_past_the_size_bounds_is_refused_when_its_cell_loads(tmp_path: Path) -> None:
    """A 50 m link passed the URDF's own checks then, so the cell loaded and was served, and
    every session on it failed with a 500 when its collision world was built (at most 10 m
    there). The URDF reader and the collision model now hold shapes to the same bounds
    (``planner/extents.py``), checked when the cell loads. A mesh may be scaled up (a
    normalised 0.1 m mesh at scale 20 is a 2 m part); its extent is what is bounded."""
    from importlib import resources

    import trimesh

    urdf = (resources.files("planner") / "robots" / "crs_a465.urdf").read_text()
    column = '<cylinder radius="0.10" length="0.30"/>'
    assert column in urdf
    trimesh.creation.box((0.1, 0.1, 0.1)).export(tmp_path / "part.stl")
    for shape, needle in (('<cylinder radius="0.10" length="50"/>', "<cylinder> attribute length='50': each value must be at most 10 m"),
                          ('<mesh filename="part.stl" scale="2000 2000 2000"/>', "attribute scale='2000 2000 2000': each value must be at most 1000"),
                          ('<mesh filename="part.stl" scale="500 500 500"/>', "mesh part.stl reaches 25 m from its origin")):
        (tmp_path / "big.urdf").write_text(urdf.replace(column, shape, 1))
        path = _mutate(tmp_path, 'urdf = "crs_a465.urdf"', 'urdf = "big.urdf"')
        with pytest.raises(CellError) as err:
            load_cell(path)
        assert str(path) in str(err.value) and "big.urdf" in str(err.value) and needle in str(err.value), str(err.value)
    (tmp_path / "big.urdf").write_text(urdf.replace(column, '<mesh filename="part.stl" scale="20 20 20"/>', 1))
    from planner.collision import CollisionWorld

    CollisionWorld.from_cell(load_cell(_mutate(tmp_path, 'urdf = "crs_a465.urdf"', 'urdf = "big.urdf"')))  # what sessions build


def test_a_cell_nested_too_deep_or_a_directory_is_refused_with_its_name(tmp_path: Path) -> None:
    deep = tmp_path / "deep.toml"
    deep.write_text("a = " + "[" * 5000 + "]" * 5000 + "\n")  # tomllib's recursion: a RecursionError traceback before
    with pytest.raises(CellError, match="deep.toml: not a cell: its TOML is nested too deep"):
        load_cell(deep)
    (tmp_path / "dir.toml").mkdir()
    with pytest.raises(CellError, match="dir.toml: is a directory, not a cell file"):
        load_cell(tmp_path / "dir.toml")


def test_collinear_points_rejected(tmp_path: Path) -> None:
    data = tomllib.loads(_bundled_text("paper-experiment"))
    data["target"]["points"] = [[0.01 * i, 0, 0] for i in range(10)]
    with pytest.raises(CellError, match="collinear"):
        parse_cell(data, "inline")


def test_desired_features_must_match_points() -> None:
    data = tomllib.loads(_bundled_text("paper-experiment"))
    data["desired"] = {"features": [[1.0, 2.0]] * 3}
    with pytest.raises(CellError, match="desired.features has 3 points"):
        parse_cell(data, "inline")


def test_not_a_table() -> None:
    with pytest.raises(CellError, match="must be a table"):
        parse_cell([1, 2], "inline")  # type: ignore[arg-type]


def test_content_hash_tracks_geometry_only() -> None:
    data = tomllib.loads(_bundled_text("paper-experiment"))
    h0 = parse_cell(data, "a").content_hash()
    data["mpc"]["W"] = 1.0
    assert parse_cell(data, "b").content_hash() == h0
    data["obstacles"][0]["size"][0] = 0.3
    assert parse_cell(data, "c").content_hash() != h0


def test_self_margin_defaults_to_the_margin_and_is_hashed_only_when_set() -> None:
    """``collision.self_margin`` (δ_s) is the margin when not given, and a cell without it
    keeps the hash it had before the field existed (its roadmaps stay valid); setting it,
    even to 0 (MoveIt's unpadded self-collision), is a different scene."""
    data = tomllib.loads(_bundled_text("paper-experiment"))
    cell = parse_cell(data, "a")
    assert cell.collision.self_margin is None and cell.collision.self_delta == cell.collision.margin == 0.01
    h0 = cell.content_hash()
    for value in (0.0, 0.005):
        data["collision"]["self_margin"] = value
        other = parse_cell(data, "b")
        assert other.collision.self_delta == value and other.content_hash() != h0
    assert parse_cell(tomllib.loads(_bundled_text("paper-simulation")), "s").collision.self_delta == 0.005
