"""Hostile or mistaken cells (issue 10, the domain side): every number of a cell is finite and
in range, refused with the field named (TOML: CellError naming file and field; REST: 422);
no obstacle can vanish from the collision world; no FCL call can crash or spin; one set of
MPC bounds; inline robot files are bundled robots only; no server paths in any answer.

The REST tests run against real uvicorn servers: in a thread (tests/serving.py), or, for the
inputs that used to crash libfcl with SIGSEGV or spin inside it, a ``servoplan serve``
subprocess, so that a regression fails these tests instead of killing the test run."""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
import tomllib
from collections.abc import Iterator
from importlib import resources
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from clients.local_service import free_port, start_service, stop_service, wait_healthy
from planner.cell import CellError, MpcSpec, Pose, load_cell, parse_cell
from planner.collision import CollisionWorld, ObstacleError
from planner.robot import Robot
from planner.shapes import Shape
from planner.transforms import make_transform
from serving import running
from service.schemas import MpcOverrides


def _data() -> dict[str, Any]:
    return tomllib.loads(resources.files("planner.cells").joinpath("paper_experiment.toml").read_text())


def _create(url: str, body: Any, timeout: float = 60.0) -> httpx.Response:
    raw = json.dumps(body)  # allow_nan: Infinity / NaN, which JSON parsers accept
    return httpx.post(url + "/v1/sessions", content=raw.encode(), headers={"Content-Type": "application/json"}, timeout=timeout)


def _with_obstacle(shape: str, size: list[Any], xyz: list[float] | None = None, rot: str = "") -> dict[str, Any]:
    data = _data()
    data["obstacles"].append({"name": "intruder", "shape": shape, "size": size, "pose": {"xyz": xyz or [0.5, 0.5, 0.5], "rot": rot}})
    return data


@pytest.fixture(scope="module")
def url() -> Iterator[str]:
    with running(max_sessions=4) as u:
        yield u


# ================================================= 1. an obstacle cannot vanish
def test_non_finite_rotation_cannot_make_an_obstacle_vanish() -> None:
    """The issue's reproducer: a 10 cm box on the tool at q0 collides; with rot = "Rz(1e400)"
    the old code parsed a NaN rotation and FCL ignored the box (distance +0.149 m)."""
    cell = load_cell("paper-experiment")
    tool = Robot.from_cell(cell).fk(cell.q0)[:3, 3].tolist()
    data = _data()
    data["obstacles"].append({"name": "on_tool", "shape": "box", "size": [0.1, 0.1, 0.1], "pose": {"xyz": tool, "rot": ""}})
    assert CollisionWorld.from_cell(parse_cell(data, "ok")).distance(cell.q0) < 0.0
    for rot in ("Rz(1e400)", "Rz(-1e400) Rx(3)", "Ry(nan)", "Rx(3601)", "Rz(1e308) Rz(1e308)"):
        data["obstacles"][-1]["pose"]["rot"] = rot
        with pytest.raises(CellError) as err:
            parse_cell(data, "hostile")
        assert "hostile" in str(err.value) and "obstacles.5.pose.rot" in str(err.value), str(err.value)


def test_the_world_holds_every_obstacle_or_refuses() -> None:
    """A cell that slipped past validation (here built without it) with a NaN pose is refused by
    the structural check of the collision world, never silently left out."""
    cell = load_cell("paper-experiment")
    world = CollisionWorld.from_cell(cell)
    assert [o.name for o in world.obstacles] == [o.name for o in cell.obstacles]
    bad_pose = Pose.model_construct(xyz=[float("nan"), 0.5, 0.2], rot="")
    broken = cell.model_copy(update={"obstacles": [*cell.obstacles[:-1], cell.obstacles[-1].model_copy(update={"pose": bad_pose})]})
    with pytest.raises(ObstacleError, match="table"):
        CollisionWorld.from_cell(broken, world.robot)


@pytest.mark.parametrize(
    "kind, size, origin",
    [
        ("box", (1e300, 1e300, 1e300), None),
        ("sphere", (1e300,), None),
        ("cylinder", (1e12, 0.1), None),
        ("sphere", (100.0,), None),
        ("box", (1e11, 1e11, 1e11), None),
        ("capsule", (1000.0, 0.1), None),
        ("sphere", (float("nan"),), None),
        ("box", (0.1, 0.1, 0.1), make_transform(None, [float("nan"), 0.0, 0.0])),
        ("box", (0.1, 0.1, 0.1), make_transform(np.full((3, 3), np.nan), [0.5, 0.0, 0.0])),
        ("box", (0.1, 0.1, 0.1), make_transform(2 * np.eye(3), [0.5, 0.0, 0.0])),
        ("box", (0.1, 0.1, 0.1), make_transform(None, [100.0, 0.0, 0.0])),
    ],
)
def test_world_built_from_code_refuses_what_fcl_cannot_take(kind: str, size: tuple[float, ...], origin: Any) -> None:
    robot = Robot.from_cell(load_cell("paper-experiment"))
    shape = Shape(kind, size, np.eye(4) if origin is None else origin, "bad")
    with pytest.raises(ObstacleError, match="obstacle 'bad'"):
        CollisionWorld(robot, [shape])


# ===================================== 2. nothing crashes or freezes the service
FCL_REPRODUCERS = [
    ("box", [1e300, 1e300, 1e300]),
    ("sphere", [1e300]),
    ("cylinder", [1e12, 0.1]),
    ("sphere", [100.0]),
    ("box", [1e11, 1e11, 1e11]),
    ("capsule", [1000.0, 0.1]),
]


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, subprocess.Popen]]:
    tmp = tmp_path_factory.mktemp("serve")
    port = free_port()
    (tmp / "roadmaps").mkdir()
    proc = start_service(port, tmp / "roadmaps", None, tmp / "serve.log")
    url = f"http://127.0.0.1:{port}"
    try:
        assert wait_healthy(url, proc), (tmp / "serve.log").read_text()
        yield url, proc
    finally:
        stop_service(proc)


@pytest.mark.parametrize("kind, size", FCL_REPRODUCERS)
def test_fcl_crashers_and_spinners_get_422_and_the_service_lives(served: tuple[str, subprocess.Popen], kind: str, size: list[float]) -> None:
    """Sizes that made libfcl segfault (1e300 box/sphere, 1e12 cylinder) or spin for seconds
    with the GIL held (100 m sphere, 1e11 m box, 1000 m capsule) are refused by the cell's
    ranges, before any FCL object exists; the service keeps answering."""
    url, proc = served
    r = _create(url, {"cell": _with_obstacle(kind, size, [0.0, 0.0, 0.0])})
    assert r.status_code == 422, r.text
    assert "obstacles.5" in r.json()["message"] and "[0.001, 10] m" in r.json()["message"], r.text
    assert proc.poll() is None
    assert httpx.get(url + "/healthz", timeout=5).status_code == 200


def test_nested_round_obstacles_do_not_spin(served: tuple[str, subprocess.Popen]) -> None:
    """In-range obstacles that enclose the robot's shapes concentrically (FCL's penetration
    solver ran for seconds to forever on these: a capsule coaxial with the base column, a sphere
    centred on it, a cylinder around it): the session is created and steps answer."""
    url, proc = served
    cell = load_cell("paper-experiment")
    from controller.task import ServoTask

    task = ServoTask.from_cell(cell)
    for kind, size in (("capsule", [0.5, 0.5]), ("sphere", [1.0]), ("cylinder", [1.07, 2.42]), ("capsule", [10.0, 10.0])):
        r = _create(url, {"cell": _with_obstacle(kind, size, [0.0, 0.0, 0.0])}, timeout=120)
        assert r.status_code == 201, r.text
        sid = r.json()["id"]
        step = httpx.post(f"{url}/v1/sessions/{sid}/step", json={"q": cell.q0.tolist(), "features": task.model.features(cell.q0).tolist(), "t": 0.0}, timeout=120)
        assert step.status_code == 200 and step.json()["status"] == "stopped", step.text  # the robot is inside the obstacle
        assert httpx.delete(f"{url}/v1/sessions/{sid}", timeout=10).status_code == 200
    assert proc.poll() is None and httpx.get(url + "/healthz", timeout=5).status_code == 200


# =============================== 3. non-finite numbers: 422, nothing is created
def _hostile_numbers() -> list[tuple[dict[str, Any], str]]:
    out = []
    for field in ("Q", "W", "fov_margin_px"):
        for v in (math.inf, -math.inf, math.nan):
            d = _data()
            d["mpc"][field] = v
            out.append((d, f"mpc.{field}"))
    for rot in ("Rz(1e400)", "Ry(nan)", "Rx(-1e999)"):
        d = _data()
        d["target"]["estimate"]["rot"] = rot
        out.append((d, "target.estimate.rot"))
        d = _data()
        d["camera"]["mount"]["rot"] = rot
        out.append((d, "camera.mount.rot"))
    d = _data()
    d["target"]["estimate"]["xyz"] = [math.inf, 0.0, 0.0]
    out.append((d, "target.estimate.xyz"))
    d = _data()
    d["camera"]["f"] = math.inf
    out.append((d, "camera.f"))
    d = _data()
    d["target"]["actual"]["rot"] = "Rz(1e400)"
    out.append((d, "target.actual.rot"))
    d = _data()
    d["desired"]["camera_pose"]["rot"] = "Rx(inf)"
    out.append((d, "desired.camera_pose.rot"))
    d = _data()
    d["obstacles"][2]["pose"]["xyz"] = [0.0, math.nan, 0.1]
    out.append((d, "obstacles.2.pose.xyz"))
    return out


def test_non_finite_numbers_are_422_and_create_nothing(url: str) -> None:
    """Infinity in mpc.Q / W / fov_margin_px answered 500 yet created a session (16 of them
    locked everyone out with 429); a non-finite rotation answered 500 from the image model."""
    cases = _hostile_numbers()
    assert len(cases) >= 20
    for body, field in cases:
        r = _create(url, {"cell": body})
        assert r.status_code == 422 and field in r.json()["message"], (field, r.status_code, r.text)
    assert httpx.get(url + "/healthz").json()["sessions"] == 0
    r = _create(url, {"cell": _data()})
    assert r.status_code == 201, r.text
    assert httpx.get(url + "/healthz").json()["sessions"] == 1
    httpx.delete(f"{url}/v1/sessions/{r.json()['id']}")


# ========================================== 4. one set of MPC bounds, strict types
@pytest.mark.parametrize(
    "mpc, field",
    [
        ({"Np": 50}, "mpc.Np"),
        ({"Np": 31}, "mpc.Np"),
        ({"Nc": 10, "Np": 20}, "mpc.Nc"),
        ({"dt": 1e-300}, "mpc.dt"),
        ({"dt": 5.0}, "mpc.dt"),
        ({"solver": "slsqp"}, "mpc.solver"),
        ({"max_iter": 500}, "mpc.max_iter"),
        ({"Np": "10"}, "mpc.Np"),
        ({"W": "1e4"}, "mpc.W"),
        ({"Np": 10.0}, "mpc.Np"),
        ({"Q": 1e300}, "mpc.Q"),
    ],
)
def test_inline_mpc_has_the_override_bounds(url: str, mpc: dict[str, Any], field: str) -> None:
    data = _data()
    data["mpc"].update(mpc)
    r = _create(url, {"cell": data})
    assert r.status_code == 422 and field in r.json()["message"], r.text


@pytest.mark.parametrize("mpc, field", [({"solver": "slsqp"}, "mpc.solver"), ({"Np": "10"}, "mpc.Np"), ({"max_iter": 51}, "mpc.max_iter"), ({"Q": 0.0}, "mpc.Q")])
def test_overrides_have_the_same_bounds(url: str, mpc: dict[str, Any], field: str) -> None:
    r = _create(url, {"cell": "paper-experiment", "mpc": mpc})
    assert r.status_code == 422 and field in r.json()["message"], r.text


def test_override_schema_reuses_the_cell_bounds() -> None:
    spec = MpcSpec.model_json_schema()["properties"]
    over = MpcOverrides.model_json_schema()["properties"]
    for name, prop in over.items():
        inner = next(p for p in prop["anyOf"] if p.get("type") != "null")
        bounds = {k: v for k, v in inner.items() if k in ("minimum", "maximum", "exclusiveMinimum", "exclusiveMaximum", "enum", "const")}
        want = {k: v for k, v in spec[name].items() if k in bounds or k in ("minimum", "maximum", "const", "enum")}
        assert bounds == want, (name, bounds, want)


def test_the_same_bounds_hold_for_toml_files(tmp_path: Path) -> None:
    text = resources.files("planner.cells").joinpath("paper_experiment.toml").read_text()
    for old, new, field in (("Np = 10", "Np = 50", "mpc.Np"), ("dt = 0.1", "dt = 1e-300", "mpc.dt"), ("Np = 10", 'Np = "10"', "mpc.Np"),
                            ('rot = "Rz(60)"', 'rot = "Rz(1e400)"', "obstacles.0.pose.rot"), ("size = [0.255, 0.175, 0.025]", "size = [1e300, 0.175, 0.025]", "obstacles.0"),
                            ("xyz = [-0.030, 0.570, 0.185]", "xyz = [-0.030, 25.0, 0.185]", "obstacles.0.pose.xyz"), ("W = 10000.0", "W = inf", "mpc.W")):
        path = tmp_path / "cell.toml"
        path.write_text(text.replace(old, new, 1))
        with pytest.raises(CellError) as err:
            load_cell(path)
        assert str(path) in str(err.value) and field in str(err.value), str(err.value)


@pytest.mark.parametrize(
    "where, value, field",
    [
        (("camera", "f"), "0.0048", "camera.f"),
        (("camera", "width"), "1024", "camera.width"),
        (("camera", "width"), 1024.0, "camera.width"),
        (("robot", "velocity_scale"), "0.05", "robot.velocity_scale"),
        (("collision", "self_collision"), "false", "collision.self_collision"),
        (("collision", "self_collision"), 0, "collision.self_collision"),
        (("start", "q_deg"), ["69.6", 14.3, 76.7, -161.0, -90.2, 68.8], "start.q_deg.0"),
        (("camera", "mount", "rot"), 90, "camera.mount.rot"),
    ],
)
def test_strings_are_not_coerced_in_inline_cells(url: str, where: tuple[str, ...], value: Any, field: str) -> None:
    data = _data()
    node = data
    for k in where[:-1]:
        node = node[k]
    node[where[-1]] = value
    r = _create(url, {"cell": data})
    assert r.status_code == 422 and field in r.json()["message"], r.text


def test_integers_are_still_accepted_for_floats() -> None:
    data = _data()
    data["mpc"]["W"] = 10000
    data["camera"]["f"] = 1 if False else data["camera"]["f"]
    data["camera"]["u0"] = 512
    data["collision"]["margin"] = 0
    cell = parse_cell(data, "ints")
    assert cell.mpc.W == 10000.0 and isinstance(cell.mpc.W, float) and cell.collision.margin == 0.0


# =========================================== 10. robot files: bundled ones only
def test_inline_urdf_never_resolves_against_the_service_cwd(url: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The old code looked for an inline cell's robot.urdf in the service's working directory
    and XML-parsed whatever it found (a file-existence oracle; a copy of a robot there was even
    accepted). Now: bundled robots only, the same answer whether or not such a file exists."""
    bundled = Path(str(resources.files("planner.robots").joinpath("crs_a465.urdf")))
    monkeypatch.chdir(tmp_path)  # the in-thread server shares this process's cwd
    shutil.copy(bundled, tmp_path / "mine.urdf")
    (tmp_path / "notes.urdf").write_text("not xml at all")
    answers = {}
    for name in ("mine.urdf", "notes.urdf", "absent.urdf"):
        data = _data()
        data["robot"]["urdf"] = name
        r = _create(url, {"cell": data})
        assert r.status_code == 422 and "robot.urdf" in r.json()["message"], r.text
        answers[name] = r.json()["message"].replace(name, "<name>")
        assert str(tmp_path) not in r.text and str(bundled.parent) not in r.text, r.text
    assert len(set(answers.values())) == 1, answers


def test_robot_errors_show_no_server_paths(url: str) -> None:
    bundled_dir = str(Path(str(resources.files("planner.robots"))))
    for field, value in (("base_link", "no_such_link"), ("tip_link", "no_such_link")):
        data = _data()
        data["robot"][field] = value
        r = _create(url, {"cell": data})
        assert r.status_code == 422 and f"{field} 'no_such_link'" in r.json()["message"], r.text
        assert bundled_dir not in r.text and "/" not in r.json()["message"].split("robot.urdf:", 1)[1], r.text


def test_cell_files_still_find_a_robot_next_to_them(tmp_path: Path) -> None:
    bundled = Path(str(resources.files("planner.robots").joinpath("crs_a465.urdf")))
    shutil.copy(bundled, tmp_path / "arm.urdf")
    text = resources.files("planner.cells").joinpath("paper_experiment.toml").read_text().replace('urdf = "crs_a465.urdf"', 'urdf = "arm.urdf"')
    (tmp_path / "cell.toml").write_text(text)
    cell = load_cell(tmp_path / "cell.toml")
    assert cell.urdf_path() == tmp_path / "arm.urdf"
    with pytest.raises(CellError, match="not a bundled or served robot file"):
        parse_cell({**tomllib.loads(text)}, "inline")


def test_roadmap_skip_reasons_show_no_server_paths(tmp_path: Path) -> None:
    rdir = tmp_path / "roadmaps"
    rdir.mkdir()
    (rdir / "corrupt.npz").write_bytes(b"PK\x03\x04 definitely not a zip")
    (rdir / "empty.npz").write_bytes(b"")
    with running(roadmaps_dir=rdir) as u:
        listing = httpx.get(u + "/v1/roadmaps").json()
    assert {s["file"] for s in listing["skipped"]} == {"corrupt.npz", "empty.npz"}
    for s in listing["skipped"]:
        assert str(tmp_path) not in s["reason"] and s["file"] in s["reason"], s
    with running(roadmaps_dir=tmp_path / "nowhere") as u:
        text = httpx.get(u + "/v1/roadmaps").text
    assert str(tmp_path) not in text, text


def test_subprocess_python_sees_the_same_worktree() -> None:
    """The ``served`` fixture runs ``servoplan serve``: make sure it runs this code."""
    out = subprocess.run([sys.executable, "-c", "import planner.cell, sys; print(planner.cell.__file__)"], capture_output=True, text=True, check=True)
    assert Path(out.stdout.strip()).resolve() == Path(__import__("planner.cell").cell.__file__).resolve()
