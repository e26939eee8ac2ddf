"""Property test (hypothesis) of inline cells over REST, against a real uvicorn: cells made by
perturbing the bundled paper-experiment cell (any number replaced by inf, nan, huge, negative,
zero, a string, a bool or null; rotation angles anywhere; obstacles added with random shapes,
sizes and poses). Whatever comes out:

- an accepted cell (201) steps without a 5xx, and the session's collision world holds every
  obstacle the request named, in order, each with a finite pose read back from FCL;
- a refused cell gets 422 whose message names a field the perturbation touched.
"""

from __future__ import annotations

import contextlib
import copy
import json
import threading
import time
import tomllib
from collections.abc import Iterator
from importlib import resources
from typing import Any

import httpx
import numpy as np
import pytest
import uvicorn
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from clients.local_service import free_port
from service.app import create_app
from service.settings import Settings


def _base() -> dict[str, Any]:
    return tomllib.loads(resources.files("planner.cells").joinpath("paper_experiment.toml").read_text())


def _leaves(node: Any, path: tuple[Any, ...] = ()) -> Iterator[tuple[tuple[Any, ...], Any]]:
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _leaves(v, (*path, k))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _leaves(v, (*path, i))
    else:
        yield path, node


BASE = _base()
NUMBERS = [p for p, v in _leaves(BASE) if isinstance(v, (int, float)) and not isinstance(v, bool)]
ROTATIONS = [p for p, v in _leaves(BASE) if p[-1] == "rot"]

hostile_number = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0, -1, 1e300, -1e300, 1e-300, 1e12, 100.0, 3601.0, 10**400]),
    st.text(max_size=4),
    st.sampled_from(["10", "0.1", "inf", None, True, False, [1.0], {}]),
)


@st.composite
def scaled(draw: st.DrawFn, original: float) -> Any:
    return original * draw(st.sampled_from([-1.0, 0.0, 0.5, 1.01, 2.0, 10.0, 1e6]))


angle = st.one_of(st.floats(-4000, 4000), st.sampled_from([1e400, -1e400, 1e300, float("nan")]))
rotation = st.builds(lambda a, b, ax: f"R{ax}({a!r}) Ry({b!r})", angle, angle, st.sampled_from("xyz"))
size_value = st.one_of(st.floats(1e-3, 10.0), st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([1e300, 1e12, 100.0, 1e-4, 0.0, -0.1]))
coord = st.one_of(st.floats(-1.5, 1.5), st.floats(-30.0, 30.0), st.sampled_from([float("inf"), float("nan"), 1e300]))


benign_rotation = st.builds(lambda a, b: f"Rz({a!r}) Rx({b!r})", st.floats(-360, 360), st.floats(-360, 360))


@st.composite
def obstacle(draw: st.DrawFn, i: int, hostile: bool) -> dict[str, Any]:
    kinds = ["box", "sphere", "cylinder", "capsule"] + (["torus"] if hostile else [])
    kind = draw(st.sampled_from(kinds))
    n = {"box": 3, "sphere": 1, "cylinder": 2, "capsule": 2}.get(kind, 2)
    if hostile:
        n = draw(st.sampled_from([n, n, n, n, max(1, n - 1), n + 1]))
    size = size_value if hostile else st.floats(1e-3, 1.0)
    xyz = coord if hostile else st.floats(-1.5, 1.5)
    return {
        "name": f"extra_{i}",
        "shape": kind,
        "size": draw(st.lists(size, min_size=n, max_size=n)),
        "pose": {"xyz": draw(st.lists(xyz, min_size=3, max_size=3)), "rot": draw(st.one_of(st.just(""), rotation if hostile else benign_rotation))},
    }


@st.composite
def hostile_cell(draw: st.DrawFn) -> tuple[dict[str, Any], list[str]]:
    """A perturbed cell and the dotted paths it touched: half the time hostile (values
    anywhere), half benign (small changes, in-range obstacles), so both outcomes are common."""
    hostile = draw(st.booleans())
    data = copy.deepcopy(BASE)
    touched: list[str] = []
    for _ in range(draw(st.integers(0, 3))):
        path = draw(st.sampled_from(NUMBERS))
        node, orig = data, BASE
        for k in path[:-1]:
            node, orig = node[k], orig[k]
        x = float(orig[path[-1]])
        if hostile:
            node[path[-1]] = draw(st.one_of(hostile_number, scaled(x)))
        elif isinstance(orig[path[-1]], float):
            node[path[-1]] = x * draw(st.floats(0.98, 1.02))
        touched.append(".".join(map(str, path)))
    if draw(st.booleans()):
        path = draw(st.sampled_from(ROTATIONS))
        node = data
        for k in path[:-1]:
            node = node[k]
        node[path[-1]] = draw(rotation if hostile else st.sampled_from(["", "Rz(0.5)", "Rx(-0.25) Ry(0.1)"]))
        touched.append(".".join(map(str, path)))
    for _ in range(draw(st.integers(0, 3))):
        i = len(data["obstacles"])
        data["obstacles"].append(draw(obstacle(i, hostile)))
        touched.append(f"obstacles.{i}")
    return data, touched


@contextlib.contextmanager
def _served() -> Iterator[tuple[str, Any]]:
    """Like tests/serving.running, but also yields the app, to look into a session's world."""
    st_ = Settings(port=free_port(), max_sessions=64)
    app = create_app(st_, recorder_factory=None)
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=st_.port, log_level="warning", lifespan="on"))
    th = threading.Thread(target=server.run, daemon=True)
    th.start()
    url = f"http://127.0.0.1:{st_.port}"
    deadline = time.monotonic() + 20
    while True:
        try:
            if httpx.get(url + "/healthz", timeout=1).status_code == 200:
                break
        except httpx.HTTPError:
            pass
        assert time.monotonic() < deadline, "server did not come up"
        time.sleep(0.02)
    try:
        yield url, app
    finally:
        server.should_exit = True
        th.join(20)


@pytest.fixture(scope="module")
def served() -> Iterator[tuple[str, Any]]:
    with _served() as s:
        yield s


def _check_world(app: Any, sid: str, data: dict[str, Any]) -> None:
    session = app.state.sessions._lookup(sid)
    world = session.task.world
    assert [o.name for o in world.obstacles] == [o["name"] for o in data["obstacles"]]
    # what the distance kernels are handed: one entry per obstacle, every pose and size finite
    n = len(data["obstacles"])
    assert len(world._kind) == len(world._oR) == len(world._ot) == len(world._opar) == n
    for arr in (world._oR, world._ot, world._opar, world._orad):
        assert np.all(np.isfinite(arr))


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.function_scoped_fixture])
@given(case=hostile_cell())
def test_inline_cells_are_refused_with_a_field_or_served_safely(served: tuple[str, Any], case: tuple[dict[str, Any], list[str]]) -> None:
    url, app = served
    data, touched = case
    raw = json.dumps({"cell": data})
    r = httpx.post(url + "/v1/sessions", content=raw.encode(), headers={"Content-Type": "application/json"}, timeout=120)
    assert r.status_code in (201, 422), (r.status_code, r.text, touched)
    event(f"HTTP {r.status_code}")
    if r.status_code == 422:
        msg = r.json()["message"]
        prefixes = {".".join(t.split(".")[:k]) for t in touched for k in range(1, len(t.split(".")) + 1)}
        assert any(f"{p}:" in msg or f"{p}." in msg for p in prefixes), (msg, touched)
        return
    sid = r.json()["id"]
    try:
        _check_world(app, sid, data)
        session = app.state.sessions._lookup(sid)
        q = session.q0
        feats = session.task.model.features(q)
        features = [f.tolist() if np.all(np.isfinite(f)) else None for f in feats]
        for k in range(2):
            s = httpx.post(f"{url}/v1/sessions/{sid}/step", json={"q": q.tolist(), "features": features, "t": float(k)}, timeout=120)
            assert s.status_code < 500, (s.status_code, s.text, touched)
    finally:
        httpx.delete(f"{url}/v1/sessions/{sid}", timeout=10)
