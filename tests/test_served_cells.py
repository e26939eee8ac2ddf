"""Cells served by name (``serve --cells DIR``) over a real uvicorn: the listing, bad files
skipped, sessions on a served 7-DOF cell by name and inline, and the CLI's name lookup."""

from __future__ import annotations

import os
import subprocess
import sys
import tomllib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from serving import running

from clients.client import RemoteServo, ServoClient
from planner.cell import BUNDLED_CELLS, CellError, load_cell
from service.cells import CellRegistry
from service.settings import Settings
from sim.episode import episode_ok, run_episode
from sim.plant import Plant

PANDA_CELL = Path(__file__).parent / "data" / "cells" / "panda_table.toml"
PANDA_URDF = Path(__file__).parent / "data" / "example-robot-data" / "robots" / "panda_description" / "urdf" / "panda.urdf"


@pytest.fixture(scope="module")
def cells_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An operator's directory: the Panda cell, and three files that must be skipped."""
    d = tmp_path_factory.mktemp("cells")
    text = PANDA_CELL.read_text().replace('"../example-robot-data/robots/panda_description/urdf/panda.urdf"', f'"{PANDA_URDF}"')
    (d / "panda").mkdir()
    (d / "panda" / "panda_table.toml").write_text(text)
    (d / "broken.toml").write_text("name = [")
    (d / "no_robot.toml").write_text(text.replace(str(PANDA_URDF), "missing.urdf").replace('"panda-table"', '"ghost"'))
    (d / "clash.toml").write_text(text.replace('name = "panda-table"', 'name = "ur5-shelf"'))
    return d


@pytest.fixture(scope="module")
def url(cells_dir: Path) -> Iterator[str]:
    with running(Settings(cells_dir=cells_dir)) as u:
        yield u


def _cell_dict() -> dict[str, Any]:
    data = tomllib.loads(PANDA_CELL.read_text())
    data["robot"]["urdf"] = "panda.urdf"
    return data


def test_registry_skips_bad_files_and_names_them(cells_dir: Path) -> None:
    reg = CellRegistry(cells_dir)
    assert set(reg.items) == set(BUNDLED_CELLS) | {"panda-table"}
    skipped = {s["file"]: s["reason"] for s in reg.skipped}
    assert set(skipped) == {"broken.toml", "no_robot.toml", "clash.toml"}
    assert "not valid TOML" in skipped["broken.toml"]
    assert "robot.urdf" in skipped["no_robot.toml"] and "missing.urdf" in skipped["no_robot.toml"]
    assert "already served" in skipped["clash.toml"]
    assert all(str(cells_dir) not in r for r in skipped.values())
    assert reg.robots["panda.urdf"][0] == PANDA_URDF.resolve()


def test_skip_reasons_show_no_server_path_outside_the_cells_directory(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A cell naming a URDF by an absolute path elsewhere, and a URDF whose mesh package is
    searched in ``ROS_PACKAGE_PATH``: their skip reasons showed those server paths."""
    outside = tmp_path / "secret" / "place"
    outside.mkdir(parents=True)
    (outside / "bad.urdf").write_text("not xml")
    monkeypatch.setenv("ROS_PACKAGE_PATH", str(tmp_path / "ros" / "ws"))
    cells = tmp_path / "cells"
    cells.mkdir()
    text = PANDA_CELL.read_text().replace('"../example-robot-data/robots/panda_description/urdf/panda.urdf"', f'"{outside / "bad.urdf"}"')
    (cells / "abs.toml").write_text(text.replace('"panda-table"', '"abs"'))
    urdf = PANDA_URDF.read_text()
    mesh = urdf.index('filename="', urdf.index("<collision>"))
    (cells / "pkg.urdf").write_text(urdf[:mesh] + 'filename="package://nopkg/m.stl"' + urdf[urdf.index('"', mesh + 10) + 1:])
    (cells / "pkg.toml").write_text(text.replace(str(outside / "bad.urdf"), "pkg.urdf").replace('"panda-table"', '"pkg"'))
    reasons = {s["file"]: s["reason"] for s in CellRegistry(cells).skipped}
    assert set(reasons) == {"abs.toml", "pkg.toml"}, reasons
    assert "bad.urdf" in reasons["abs.toml"] and "not well-formed XML" in reasons["abs.toml"]
    assert "package 'nopkg'" in reasons["pkg.toml"]
    for r in reasons.values():
        assert str(tmp_path) not in r and "secret" not in r and "/ros/" not in r, r


def test_list_cells(url: str, cells_dir: Path) -> None:
    r = httpx.get(url + "/v1/cells", timeout=10)
    assert r.status_code == 200
    assert str(cells_dir) not in r.text
    body = r.json()
    cells = {c["name"]: c for c in body["cells"]}
    assert cells["panda-table"] == {
        "name": "panda-table", "robot": "panda.urdf", "dof": 7, "source": "panda/panda_table.toml",
        "content_hash": load_cell(cells_dir / "panda" / "panda_table.toml").content_hash(),
    }
    assert cells["ur5-shelf"]["dof"] == 6 and cells["ur5-shelf"]["robot"] == "ur5.urdf"
    assert cells["paper-experiment"]["robot"] == "crs_a465.urdf"
    assert {s["file"] for s in body["skipped"]} == {"broken.toml", "no_robot.toml", "clash.toml"}


def test_seven_dof_episode_over_rest_by_name(url: str, cells_dir: Path) -> None:
    """The 7-DOF served cell end to end: created by name, stepped by the simulated plant to convergence."""
    cell = load_cell(cells_dir / "panda" / "panda_table.toml")
    with ServoClient(url) as c:
        ctrl = RemoteServo(c, "panda-table", q0=cell.q0)
        res = run_episode(ctrl, Plant.from_cell(cell), max_steps=900)
        state = c.state(ctrl.session_id)
        ctrl.close()
    summary = {k: v for k, v in res.items() if k != "history"}
    assert episode_ok(summary), summary
    assert state["cell"] == "panda-table" and state["dof"] == 7 and len(state["q0"]) == len(state["lower"]) == 7


def test_inline_cell_may_name_a_served_robot(url: str) -> None:
    r = httpx.post(url + "/v1/sessions", json={"cell": _cell_dict()}, timeout=30)
    assert r.status_code == 201, r.text
    assert httpx.delete(url + r.headers["Location"], timeout=10).status_code in (200, 204)
    for urdf, needle in (("nope.urdf", "not a bundled robot file nor a served cell's"), ("../panda.urdf", "not a path")):
        data = _cell_dict()
        data["robot"]["urdf"] = urdf
        r = httpx.post(url + "/v1/sessions", json={"cell": data}, timeout=30)
        assert r.status_code == 422 and needle in r.json()["message"] and "panda.urdf" in r.json()["message"], r.text
    data = _cell_dict()
    data["robot"]["tip_link"] = "no_such_link"
    r = httpx.post(url + "/v1/sessions", json={"cell": data}, timeout=30)
    assert r.status_code == 422 and "no_such_link" in r.text and str(PANDA_URDF.parent) not in r.text, r.text
    r = httpx.post(url + "/v1/sessions", json={"cell": "ghost"}, timeout=30)
    assert r.status_code == 422 and "panda-table" in r.json()["message"]


def test_cli_takes_served_names(cells_dir: Path, tmp_path: Path) -> None:
    with pytest.raises(CellError, match="SERVOPLAN_CELLS"):
        load_cell("panda-table")
    assert load_cell("panda-table", cells_dir).robot.tip_link == "panda_link8"
    exe = Path(sys.executable).parent / "servoplan"
    env = {**os.environ, "SERVOPLAN_CELLS": str(cells_dir), "SERVOPLAN_CACHE": str(tmp_path)}
    out = tmp_path / "rm.npz"
    r = subprocess.run([str(exe), "roadmap", "build", "panda-table", "--milestones", "60", "--out", str(out)],
                       check=False, capture_output=True, text=True, env=env, timeout=900)
    assert r.returncode == 0, r.stderr[-2000:]
    assert out.stat().st_size > 0
