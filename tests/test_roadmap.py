"""The roadmap: built by OMPL PRM with DCC edges, stored, verified, and queried for regions."""

from __future__ import annotations

import json
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from planner.cell import load_cell
from planner.collision import CollisionWorld
from planner.dcc import Dcc
from planner.box_index import BoxIndex
from planner.regions import Regions
from planner.roadmap import Roadmap, RoadmapError, build_roadmap

BUILD = """
import sys, numpy as np
from planner.cell import load_cell
from planner.roadmap import build_roadmap
rm = build_roadmap(load_cell("paper-experiment"), milestones=int(sys.argv[1]), seed=int(sys.argv[2]))
rm.save(sys.argv[3])
"""


@pytest.fixture(scope="module")
def small_roadmap(tmp_path_factory: pytest.TempPathFactory) -> tuple[Roadmap, Path]:
    cell = load_cell("paper-experiment")
    rm = build_roadmap(cell, milestones=150, seed=3)
    path = tmp_path_factory.mktemp("rm") / "rm.npz"
    rm.save(path)
    return rm, path


def test_roadmap_contents(small_roadmap: tuple[Roadmap, Path], experiment_world: CollisionWorld) -> None:
    rm, _ = small_roadmap
    assert len(rm.milestones) >= 150 and len(rm.edges) > 150
    assert rm.boxes_lo.shape == rm.boxes_hi.shape and len(rm.box_edge) == len(rm.boxes_lo)
    assert set(np.unique(rm.box_edge)) == set(range(len(rm.edges))), "every edge stores its boxes"
    robot = experiment_world.robot
    assert np.all(rm.milestones >= robot.lower) and np.all(rm.milestones <= robot.upper)
    for q, clear in zip(rm.milestones[:40], rm.clearance[:40]):
        assert clear.min() > experiment_world.margin
        np.testing.assert_allclose(clear, experiment_world.body_distances(q), atol=1e-9)
    for e in range(0, len(rm.edges), 25):
        i, j = rm.edges[e]
        lo, hi = rm.edge_boxes(e)
        assert np.all(lo[0] <= rm.milestones[i] + 1e-12) and np.all(rm.milestones[i] <= hi[0] + 1e-12), "first box holds the edge's start"
        assert np.all(lo[-1] <= rm.milestones[j] + 1e-12) and np.all(rm.milestones[j] <= hi[-1] + 1e-12), "last box holds its end"
    meta = rm.meta
    assert meta["cell"] == "paper-experiment" and meta["seed"] == 3 and meta["build_seconds"] > 0
    assert 0 < meta["certified_share"] <= 1


def test_roadmap_boxes_are_free(small_roadmap: tuple[Roadmap, Path], experiment_world: CollisionWorld, rng: np.random.Generator) -> None:
    rm, _ = small_roadmap
    picks = rng.choice(len(rm.boxes_lo), size=min(300, len(rm.boxes_lo)), replace=False)
    for b in picks:
        for q in rng.uniform(rm.boxes_lo[b], rm.boxes_hi[b], size=(3, rm.dof)):
            assert experiment_world.distance(q) > experiment_world.margin - 1e-4


def test_save_load_roundtrip(small_roadmap: tuple[Roadmap, Path], experiment_cell) -> None:
    rm, path = small_roadmap
    back = Roadmap.load(path, experiment_cell)
    for name in ("milestones", "clearance", "edges", "boxes_lo", "boxes_hi", "box_edge"):
        np.testing.assert_array_equal(getattr(back, name), getattr(rm, name))
    assert back.meta["checksum"] == rm.meta["checksum"]


def test_same_seed_same_roadmap(tmp_path: Path) -> None:
    """Separate processes (as users run the CLI): same seed, same roadmap; another seed differs."""
    paths = [tmp_path / f"{k}.npz" for k in range(3)]
    for p, seed in zip(paths, (5, 5, 6)):
        subprocess.run([sys.executable, "-c", BUILD, "60", str(seed), str(p)], check=True, capture_output=True)
    a, b, c = (Roadmap.load(p) for p in paths)
    assert a.meta["checksum"] == b.meta["checksum"]
    np.testing.assert_array_equal(a.milestones, b.milestones)
    assert a.meta["checksum"] != c.meta["checksum"]
    # and in this process, after other OMPL use
    cell = load_cell("paper-experiment")
    again = [build_roadmap(cell, milestones=60, seed=5) for _ in range(2)]
    for rm in again:
        np.testing.assert_array_equal(rm.milestones, a.milestones)
        np.testing.assert_array_equal(rm.edges, a.edges)


def test_truncated_file(small_roadmap: tuple[Roadmap, Path], tmp_path: Path) -> None:
    _, path = small_roadmap
    bad = tmp_path / "cut.npz"
    bad.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(RoadmapError, match="cut.npz"):
        Roadmap.load(bad)


def test_corrupt_content_is_caught(small_roadmap: tuple[Roadmap, Path], tmp_path: Path) -> None:
    _, path = small_roadmap
    bad = tmp_path / "flip.npz"
    with zipfile.ZipFile(path) as zin, zipfile.ZipFile(bad, "w") as zout:
        for item in zin.infolist():
            data = zin.read(item.filename)
            if item.filename == "boxes_hi.npy":
                arr = bytearray(data)
                arr[-3] ^= 0xFF
                data = bytes(arr)
            zout.writestr(item, data)
    with pytest.raises(RoadmapError, match="checksum"):
        Roadmap.load(bad)


def test_not_a_roadmap(tmp_path: Path) -> None:
    p = tmp_path / "other.npz"
    np.savez(p, x=np.zeros(3))
    with pytest.raises(RoadmapError, match="not a servoplan roadmap"):
        Roadmap.load(p)
    q = tmp_path / "text.npz"
    q.write_text("hello")
    with pytest.raises(RoadmapError, match="unreadable"):
        Roadmap.load(q)
    with pytest.raises(RoadmapError, match="not found"):
        Roadmap.load(tmp_path / "missing.npz")


def _npy_header(shape: tuple[int, ...], dtype: str = "<f8") -> bytes:
    import io

    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": dtype, "fortran_order": False, "shape": shape})
    return buf.getvalue()


def test_zip_bomb_is_refused_before_decompressing(small_roadmap: tuple[Roadmap, Path], tmp_path: Path) -> None:
    """Issue 10: a small .npz whose deflated members expand to hundreds of MiB was fully
    decompressed (890 MiB peak) before it failed. Now the zip directory is read first and a
    compressed member is never expanded: the error comes with no allocation to speak of."""
    import tracemalloc

    _, path = small_roadmap
    bomb = tmp_path / "bomb.npz"
    rows = (128 << 20) // 48  # 128 MiB per box array
    chunk = bytes(1 << 20)
    with zipfile.ZipFile(path) as zin, zipfile.ZipFile(bomb, "w") as zout:
        for item in zin.infolist():
            if item.filename in ("boxes_lo.npy", "boxes_hi.npy", "box_edge.npy"):
                shape, dtype = ((rows, 6), "<f8") if item.filename != "box_edge.npy" else ((rows,), "<i8")
                info = zipfile.ZipInfo(item.filename)
                info.compress_type = zipfile.ZIP_DEFLATED
                with zout.open(info, "w", force_zip64=True) as fh:
                    fh.write(_npy_header(shape, dtype))
                    left = rows * (48 if item.filename != "box_edge.npy" else 8)
                    while left > 0:
                        fh.write(chunk[: min(left, len(chunk))])
                        left -= len(chunk)
            else:
                zout.writestr(item, zin.read(item.filename))
    with zipfile.ZipFile(bomb) as z:
        assert sum(i.file_size for i in z.infolist()) > 256 << 20 and bomb.stat().st_size < 2 << 20
        assert {i.compress_type for i in z.infolist() if i.filename == "boxes_lo.npy"} == {zipfile.ZIP_DEFLATED}
    tracemalloc.start()
    try:
        with pytest.raises(RoadmapError, match="bomb.npz: member 'boxes_lo' is compressed"):
            Roadmap.load(bomb)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 8 << 20, f"{peak / 2**20:.1f} MiB allocated while refusing the bomb"


def test_npy_header_must_match_the_member_size(small_roadmap: tuple[Roadmap, Path], tmp_path: Path) -> None:
    """A stored member whose .npy header declares 10^9 rows would make numpy allocate 48 GB."""
    _, path = small_roadmap
    bad = tmp_path / "liar.npz"
    with zipfile.ZipFile(path) as zin, zipfile.ZipFile(bad, "w") as zout:
        for item in zin.infolist():
            data = zin.read(item.filename)
            if item.filename == "milestones.npy":
                old = _npy_header(tuple(np.load(path)["milestones"].shape))
                data = _npy_header((10**9, 6)) + data[len(old):]
            zout.writestr(item, data)
    with pytest.raises(RoadmapError, match="liar.npz: member 'milestones' declares shape"):
        Roadmap.load(bad)


def test_compressed_roadmaps_are_refused_with_advice(small_roadmap: tuple[Roadmap, Path], tmp_path: Path) -> None:
    _, path = small_roadmap
    out = tmp_path / "squeezed.npz"
    with np.load(path) as npz:
        np.savez_compressed(out, **{n: npz[n] for n in npz.files})
    with pytest.raises(RoadmapError, match="compressed.*rebuild"):
        Roadmap.load(out)


def test_mismatched_cell(small_roadmap: tuple[Roadmap, Path], tmp_path: Path) -> None:
    _, path = small_roadmap
    with pytest.raises(RoadmapError, match="another robot.*rebuild it: servoplan roadmap build paper-simulation --out"):
        Roadmap.load(path, load_cell("paper-simulation"))
    from importlib import resources

    text = resources.files("planner.cells").joinpath("paper_experiment.toml").read_text()
    moved = tmp_path / "moved.toml"
    moved.write_text(text.replace("xyz = [-0.040, 0.440, 0.120]", "xyz = [-0.040, 0.420, 0.120]"))
    with pytest.raises(RoadmapError, match="another scene.*rebuild it: servoplan roadmap build moved.toml --out"):  # the file's name, not its directory
        Roadmap.load(path, load_cell(moved))
    import tomllib

    from planner.cell import parse_cell

    inline = parse_cell(tomllib.loads(moved.read_text()), source="cell")  # as the service receives one: no file
    with pytest.raises(RoadmapError, match="rebuild it: servoplan roadmap build <cell file> --out"):
        Roadmap.load(path, inline)


def _resaved(rm: Roadmap, path: Path, **meta: object) -> Path:
    """The same roadmap saved with some meta fields changed (as an older build wrote them)."""
    Roadmap(rm.milestones, rm.clearance, rm.edges, rm.boxes_lo, rm.boxes_hi, rm.box_edge, {**rm.meta, **meta}).save(path)
    return path


@pytest.mark.parametrize("change, needle", [
    ({"meta": {"cell": 5}}, "meta 'cell' is not a string"),
    ({"meta": {"code_version": [1, 2]}}, "meta 'code_version' is not a string"),
    ({"meta": {"dof": "6"}}, "meta 'dof' is not an integer"),
    ({"meta": {"margin": True}}, "meta 'margin' is not a number"),
    ({"milestones": "U"}, "milestones are not floats (dtype <U"),
    ({"milestones": "complex"}, "milestones are not floats (dtype complex128)"),
    ({"edges": "float"}, "edges are not integers (dtype float64)"),
    ({"box_edge": "float"}, "box_edge are not integers"),
    ({"clearance": "nan"}, "clearance NaN or -inf"),
    ({"milestones": "nan"}, "non-finite values"),
])
def test_a_roadmap_whose_meta_or_arrays_have_the_wrong_types_is_refused(small_roadmap: tuple[Roadmap, Path], tmp_path: Path,
                                                                        change: dict, needle: str) -> None:
    """Intact checksums over arrays or meta of the wrong types: loaded before, then
    ``GET /v1/roadmaps`` answered 500 to every client (a non-string cell) or ``roadmap info``
    printed a traceback (string or structured arrays). Each is refused naming the file, and
    the service skips it and keeps listing the others."""
    from service.roadmaps import RoadmapRegistry

    rm, path = small_roadmap
    arrays = {n: getattr(rm, n) for n in ("milestones", "clearance", "edges", "boxes_lo", "boxes_hi", "box_edge")}
    for name, how in change.items():
        if name == "meta":
            continue
        a = arrays[name]
        arrays[name] = {"U": a.astype(str), "complex": a.astype(complex), "float": a.astype(float) + 0.5,
                        "nan": np.where(np.arange(a.size).reshape(a.shape) == 0, np.nan, a)}[how]
    bad = tmp_path / "bad.npz"
    Roadmap(**arrays, meta={**rm.meta, **change.get("meta", {})}).save(bad)
    with pytest.raises(RoadmapError) as err:
        Roadmap.load(bad)
    assert "bad.npz" in str(err.value) and needle in str(err.value), str(err.value)
    import shutil

    shutil.copy(path, tmp_path / "good.npz")
    reg = RoadmapRegistry(tmp_path)
    assert list(reg.items) == ["good"] and reg.skipped[0]["file"] == "bad.npz" and needle in reg.skipped[0]["reason"]
    assert str(tmp_path) not in reg.skipped[0]["reason"]
    reg.listing()


def test_certificate_version_ages_with_the_code(small_roadmap: tuple[Roadmap, Path], experiment_cell, tmp_path: Path) -> None:
    """A roadmap certified by other bounds, tolerance, margin, shapes or DCC code is refused
    with the command that rebuilds it; the version covers each of those."""
    from planner.collision import CollisionWorld
    from planner.dcc import DCC_VERSION, Dcc
    from planner.roadmap import certificate_version

    rm, path = small_roadmap
    assert rm.meta["certificate_version"] == certificate_version(experiment_cell) and rm.meta["dcc_version"] == DCC_VERSION
    Roadmap.load(path, experiment_cell)
    rebuild = "rebuild it: servoplan roadmap build paper-experiment --out "
    old = _resaved(rm, tmp_path / "old.npz", dcc_version=DCC_VERSION - 1)
    with pytest.raises(RoadmapError, match=f"DCC version {DCC_VERSION - 1}.*{rebuild}old.npz"):
        Roadmap.load(old)  # no cell needed: the service refuses it at start-up
    other = _resaved(rm, tmp_path / "other.npz", certificate_version="0" * 64)
    Roadmap.load(other)
    with pytest.raises(RoadmapError, match=f"certificate version 000000000000 does not match.*{rebuild}other.npz"):
        Roadmap.load(other, experiment_cell)
    missing = tmp_path / "missing.npz"
    meta = dict(rm.meta)
    del meta["certificate_version"]
    Roadmap(rm.milestones, rm.clearance, rm.edges, rm.boxes_lo, rm.boxes_hi, rm.box_edge, meta).save(missing)
    with pytest.raises(RoadmapError, match="certificate version none"):
        Roadmap.load(missing, experiment_cell)
    world = CollisionWorld.from_cell(experiment_cell)
    base = Dcc(world).certificate_version()
    variants = [
        CollisionWorld(world.robot, world.obstacles, world.margin, True, [], world.distance_tolerance),  # other self pairs
        CollisionWorld(world.robot, world.obstacles, world.margin, True, [["base_link", "link2"], ["link4", "gripper"], ["link4", "camera"], ["link4", "flange"], ["link2", "link4"]], 2e-4),  # other ε
    ]
    versions = {base, Dcc(world, margin=0.02).certificate_version(), *(Dcc(w).certificate_version() for w in variants)}
    assert len(versions) == 4
    with pytest.raises(RoadmapError, match="certificate version"):
        rm.check_cell(experiment_cell, path, variants[1])


def test_box_index_matches_brute_force(small_roadmap: tuple[Roadmap, Path], rng: np.random.Generator) -> None:
    rm, _ = small_roadmap
    idx = BoxIndex(rm.boxes_lo, rm.boxes_hi)
    Q = np.vstack([rm.milestones[rng.integers(0, len(rm.milestones), 300)] + rng.normal(0, 0.05, (300, rm.dof)),
                   rng.uniform(rm.boxes_lo.min(0), rm.boxes_hi.max(0), (300, rm.dof)), rm.boxes_lo[:50], rm.boxes_hi[:50]])
    hits = 0
    for q in Q:
        brute = np.nonzero(np.all((rm.boxes_lo <= q) & (q <= rm.boxes_hi), axis=1))[0]
        assert sorted(idx.containing(q).tolist()) == brute.tolist()
        hits += len(brute) > 0
    assert hits > 100
    assert len(BoxIndex(np.zeros((0, 6)), np.zeros((0, 6))).containing(np.zeros(6))) == 0



def test_regions_containing_is_the_brute_force_set(small_roadmap: tuple[Roadmap, Path], experiment_world: CollisionWorld, rng: np.random.Generator) -> None:
    rm, _ = small_roadmap
    regions = Regions(Dcc(experiment_world), rm)
    picks = rng.integers(0, len(rm.boxes_lo), 200)
    Q = np.vstack([rm.milestones[rng.integers(0, len(rm.milestones), 200)] + rng.normal(0, 0.05, (200, rm.dof)),
                   rng.uniform(rm.boxes_lo.min(0), rm.boxes_hi.max(0), (200, rm.dof)),
                   np.where(rng.random((200, rm.dof)) < 0.5, rm.boxes_lo[picks], rm.boxes_hi[picks])])
    misses = 0
    for q in Q:
        brute = np.nonzero(np.all((rm.boxes_lo <= q) & (q <= rm.boxes_hi), axis=1))[0].tolist()
        got = regions.containing(q)
        assert [r.box for r in got] == brute
        assert all(r.source == "roadmap" and r.edge == rm.box_edge[r.box] for r in got)
        assert all(np.array_equal(r.lo, rm.boxes_lo[r.box]) and np.array_equal(r.hi, rm.boxes_hi[r.box]) for r in got)
        misses += not brute
    assert 0 < misses < len(Q)
    assert regions.containing(np.full(rm.dof, np.nan)) == []
    with pytest.raises(ValueError, match="joint values"):
        regions.containing(np.zeros(rm.dof + 1))

def test_regions_at_roadmap_boxes_and_clearance(small_roadmap: tuple[Roadmap, Path], experiment_world: CollisionWorld, experiment_cell) -> None:
    rm, _ = small_roadmap
    regions = Regions(Dcc(experiment_world), rm)
    q = rm.milestones[0]
    found = regions.at(q)
    assert found and all(r.source == "roadmap" for r in found)
    assert all(np.all(r.lo <= q) and np.all(q <= r.hi) for r in found)
    lonely = experiment_cell.q0
    got = regions.at(lonely)
    assert got and np.all(got[0].lo <= lonely) and np.all(lonely <= got[0].hi)


def test_cli_build_and_info(tmp_path: Path) -> None:
    exe = Path(sys.executable).parent / "servoplan"
    out = tmp_path / "cli.npz"
    r = subprocess.run([str(exe), "roadmap", "build", "paper-experiment", "--out", str(out), "--milestones", "40", "--seed", "1"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    info = subprocess.run([str(exe), "roadmap", "info", str(out), "--json"], capture_output=True, text=True)
    assert info.returncode == 0
    summary = json.loads(info.stdout)
    assert summary["milestones"] >= 40 and summary["cell"] == "paper-experiment"
    bad = subprocess.run([str(exe), "roadmap", "info", str(tmp_path / "nope.npz")], capture_output=True, text=True)
    assert bad.returncode == 2 and "not found" in bad.stderr
    wrong = subprocess.run([str(exe), "roadmap", "info", str(out), "--cell", "paper-simulation"], capture_output=True, text=True)
    assert wrong.returncode == 2 and "another robot" in wrong.stderr


def test_a_queried_roadmap_pickles_without_its_caches(small_roadmap: tuple[Roadmap, Path], experiment_world: CollisionWorld) -> None:
    """A roadmap a session has queried carries a compiled box index and edge keys; sent to a
    Dask worker it must pickle (it did not: '_dynfunc._Closure'), and the copy answers the same."""
    import pickle

    rm, _ = small_roadmap
    regions = Regions(Dcc(experiment_world), rm)
    q = rm.milestones[0]
    before = [r.box for r in regions.containing(q)]
    rm.edge_between(*rm.edges[0])
    copy = pickle.loads(pickle.dumps(rm))
    assert not hasattr(copy, "_box_index") and not hasattr(copy, "_edge_keys")
    assert [r.box for r in Regions(Dcc(experiment_world), copy).containing(q)] == before and before
    assert all(np.array_equal(getattr(copy, n), getattr(rm, n)) for n in ("milestones", "edges", "boxes_lo", "boxes_hi"))
