"""The offline roadmap: an OMPL PRM over the joint limits, clearance as state validity, DCC edges,
and the certified boxes of every edge, stored in one file.

File format: an uncompressed ``.npz`` (so it loads in milliseconds) with the arrays
``milestones`` (V, dof), ``clearance`` (V, dof) per-body obstacle distances, ``edges``
(E, 2), ``boxes_lo``/``boxes_hi`` (B, dof), ``box_edge`` (B,), and ``meta``: UTF-8 JSON
with the format version, the code version, the cell's name and hashes, the certificate
version (``Dcc.certificate_version``: motion bounds, ε, δ, collision shapes, self pairs,
DCC version), the build parameters, counts and timings, and a SHA-256 over the arrays.
``Roadmap.load`` checks all of it (the certificate version against the cell when one is
given, the DCC version always) and raises ``RoadmapError`` naming the file, the problem
and, for a stale certificate, the command that rebuilds it.
"""

from __future__ import annotations

import hashlib
import json
import time
import zipfile
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from planner.cell import Cell
from planner.collision import CollisionWorld
from planner.dcc import DCC_VERSION, Dcc
from planner.transforms import Array

FORMAT = "servoplan-roadmap"
FORMAT_VERSION = 1
ARRAYS = ("milestones", "clearance", "edges", "boxes_lo", "boxes_hi", "box_edge")


class RoadmapError(ValueError):
    """A roadmap file that cannot be used, with the file and the reason."""


def certificate_version(cell: Cell, world: CollisionWorld | None = None) -> str:
    """The certificate version a roadmap of ``cell`` built by this code carries
    (``Dcc.certificate_version``)."""
    return Dcc(world or CollisionWorld.from_cell(cell)).certificate_version()


def _rebuild(path: Path | str, cell: str | None) -> str:
    return f"rebuild it: servoplan roadmap build {cell or '<cell>'} --out {Path(str(path)).name}"


def code_version() -> str:
    try:
        return metadata.version("servoplan")
    except metadata.PackageNotFoundError:
        return "0+unknown"


@dataclass
class Roadmap:
    milestones: Array
    clearance: Array
    edges: Array
    boxes_lo: Array
    boxes_hi: Array
    box_edge: Array
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def dof(self) -> int:
        return int(self.milestones.shape[1])

    def edge_boxes(self, e: int) -> tuple[Array, Array]:
        """The boxes of edge e, in order from edges[e, 0] to edges[e, 1]."""
        lo, hi = self._edge_slices()
        return self.boxes_lo[lo[e] : hi[e]], self.boxes_hi[lo[e] : hi[e]]

    def edge_between(self, a: int, b: int) -> tuple[int, bool]:
        """(edge index, True if it runs from a to b) of the edge joining milestones a and b."""
        if not hasattr(self, "_edge_keys"):
            V = len(self.milestones)
            keys = np.minimum(self.edges[:, 0], self.edges[:, 1]) * V + np.maximum(self.edges[:, 0], self.edges[:, 1])
            self._edge_order = np.argsort(keys, kind="stable")
            self._edge_keys = keys[self._edge_order]
        key = min(a, b) * len(self.milestones) + max(a, b)
        pos = int(np.searchsorted(self._edge_keys, key))
        if pos >= len(self._edge_keys) or self._edge_keys[pos] != key:
            raise KeyError(f"no roadmap edge between milestones {a} and {b}")
        e = int(self._edge_order[pos])
        return e, int(self.edges[e, 0]) == a

    def _edge_slices(self) -> tuple[Array, Array]:
        if not hasattr(self, "_slices"):
            starts = np.searchsorted(self.box_edge, np.arange(len(self.edges)), side="left")
            ends = np.searchsorted(self.box_edge, np.arange(len(self.edges)), side="right")
            self._slices = (starts, ends)
        return self._slices

    # -------------------------------------------------------------------- files
    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        arrays = {name: np.ascontiguousarray(getattr(self, name)) for name in ARRAYS}
        meta = {**self.meta, "format": FORMAT, "format_version": FORMAT_VERSION, "checksum": _checksum(arrays)}
        tmp = path.with_name(path.name + ".tmp")
        with open(tmp, "wb") as fh:
            np.savez(fh, meta=np.frombuffer(json.dumps(meta, sort_keys=True).encode(), dtype=np.uint8), **arrays)
        tmp.replace(path)
        self.meta = meta
        return path

    @classmethod
    def load(cls, path: str | Path, cell: Cell | None = None) -> Roadmap:
        """Read and verify a roadmap file; with ``cell``, also check it was built for that cell."""
        path = Path(path)
        if not path.is_file():
            raise RoadmapError(f"{path}: roadmap file not found")
        try:
            with np.load(path, allow_pickle=False) as npz:
                names = set(npz.files)
                missing = [n for n in ("meta", *ARRAYS) if n not in names]
                if missing:
                    raise RoadmapError(f"{path}: not a servoplan roadmap (missing {', '.join(missing)})")
                meta = json.loads(bytes(npz["meta"]).decode("utf-8"))
                arrays = {n: npz[n] for n in ARRAYS}
        except RoadmapError:
            raise
        except (zipfile.BadZipFile, EOFError, OSError, ValueError, json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise RoadmapError(f"{path}: unreadable or truncated roadmap file ({type(exc).__name__}: {exc})") from None
        if not isinstance(meta, dict) or meta.get("format") != FORMAT:
            raise RoadmapError(f"{path}: not a servoplan roadmap (format {meta.get('format') if isinstance(meta, dict) else meta!r})")
        if meta.get("format_version") != FORMAT_VERSION:
            raise RoadmapError(f"{path}: roadmap format version {meta.get('format_version')}, this code reads {FORMAT_VERSION}; rebuild it")
        if meta.get("checksum") != _checksum(arrays):
            raise RoadmapError(f"{path}: checksum mismatch: the file is corrupt")
        if meta.get("dcc_version") != DCC_VERSION:
            raise RoadmapError(
                f"{path}: its boxes were certified by DCC version {meta.get('dcc_version', 'unknown')}, this code is version "
                f"{DCC_VERSION} (distances or bounds changed); {_rebuild(path, meta.get('cell'))}"
            )
        rm = cls(**arrays, meta=meta)
        rm._validate(path)
        if cell is not None:
            rm.check_cell(cell, path)
        return rm

    def _validate(self, path: Path) -> None:
        V, dof = self.milestones.shape if self.milestones.ndim == 2 else (0, -1)
        problems = []
        if self.milestones.ndim != 2 or dof != self.meta.get("dof"):
            problems.append("milestones shape does not match dof")
        if self.clearance.shape != self.milestones.shape:
            problems.append("clearance shape")
        if self.edges.ndim != 2 or self.edges.shape[1] != 2 or (self.edges.size and (self.edges.min() < 0 or self.edges.max() >= V)):
            problems.append("edges refer to missing milestones")
        if self.boxes_lo.shape != self.boxes_hi.shape or self.boxes_lo.shape[1:] != (dof,):
            problems.append("box arrays shape")
        if self.box_edge.shape != (len(self.boxes_lo),) or (self.box_edge.size and (self.box_edge.min() < 0 or self.box_edge.max() >= len(self.edges))):
            problems.append("box_edge refers to missing edges")
        elif self.box_edge.size and np.any(np.diff(self.box_edge) < 0):
            problems.append("box_edge not sorted")
        if self.boxes_lo.size and np.any(self.boxes_lo > self.boxes_hi):
            problems.append("a box has lo > hi")
        for a in (self.milestones, self.boxes_lo, self.boxes_hi):
            if a.size and not np.all(np.isfinite(a)):
                problems.append("non-finite values")
                break
        if problems:
            raise RoadmapError(f"{path}: inconsistent roadmap: {'; '.join(problems)}")

    def check_cell(self, cell: Cell, path: Path | str = "<roadmap>", world: CollisionWorld | None = None) -> None:
        """Raise RoadmapError unless this roadmap was built for ``cell``'s robot and scene,
        with the certificate version this code gives the cell (``world``: the cell's, if built)."""
        if self.meta.get("robot_hash") != cell.robot_hash():
            raise RoadmapError(
                f"{path}: built for another robot or other joint limits (cell {self.meta.get('cell')!r}), not for cell {cell.name!r}"
            )
        if self.meta.get("cell_hash") != cell.content_hash():
            raise RoadmapError(
                f"{path}: built for another scene (cell {self.meta.get('cell')!r}); the obstacles or safety margin of {cell.name!r} differ"
            )
        want = certificate_version(cell, world)
        if self.meta.get("certificate_version") != want:
            raise RoadmapError(
                f"{path}: certificate version {str(self.meta.get('certificate_version', 'none'))[:12]} does not match this code's "
                f"{want[:12]} for cell {cell.name!r} (motion bounds, distance tolerance, margin, collision shapes or "
                f"self-collision pairs changed); {_rebuild(path, cell.name)}"
            )

    def summary(self) -> dict[str, Any]:
        vol = np.prod(self.boxes_hi - self.boxes_lo, axis=1) if len(self.boxes_lo) else np.zeros(1)
        m = self.meta
        return {
            "cell": m.get("cell"),
            "cell_hash": str(m.get("cell_hash", ""))[:12],
            "code_version": m.get("code_version"),
            "certificate_version": str(m.get("certificate_version", ""))[:12],
            "dof": self.dof,
            "milestones": int(len(self.milestones)),
            "edges": int(len(self.edges)),
            "boxes": int(len(self.boxes_lo)),
            "boxes_per_edge": round(len(self.boxes_lo) / max(len(self.edges), 1), 2),
            "mean_box_volume_rad6": float(vol.mean()),
            "median_box_volume_rad6": float(np.median(vol)),
            "min_milestone_clearance_m": float(self.clearance.min()) if self.clearance.size else None,
            "motions_checked": m.get("motions_checked"),
            "motions_certified": m.get("motions_certified"),
            "certified_share": m.get("certified_share"),
            "distance_queries": m.get("distance_queries"),
            "seed": m.get("seed"),
            "k_neighbors": m.get("k_neighbors"),
            "margin_m": m.get("margin"),
            "build_seconds": m.get("build_seconds"),
            "created": m.get("created"),
        }


def _checksum(arrays: dict[str, Array]) -> str:
    h = hashlib.sha256()
    for name in ARRAYS:
        a = np.ascontiguousarray(arrays[name])
        h.update(name.encode())
        h.update(str(a.dtype).encode())
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def build_roadmap(
    cell: Cell,
    milestones: int = 1000,
    seed: int = 0,
    k_neighbors: int = 10,
    progress: Callable[[int], None] | None = None,
    world: CollisionWorld | None = None,
) -> Roadmap:
    """Grow an OMPL PRM until it holds ``milestones`` valid states; every edge DCC-certified.

    The same cell, seed and parameters give the same roadmap, in a fresh process or not:
    milestones come from a seeded numpy sampler (``SeededSampler``) and the PRM grows until
    a milestone count, not a time.
    """
    from ompl import base as ob
    from ompl import geometric as og
    from ompl import util as ou

    from planner.validity import ClearanceChecker, DccMotionValidator, SeededSampler, joint_space, state_array

    if milestones < 2:
        raise ValueError("a roadmap needs at least 2 milestones")
    ou.setLogLevel(ou.LOG_WARN)
    world = world or CollisionWorld.from_cell(cell)
    robot = world.robot
    dcc = Dcc(world)
    space = joint_space(robot.lower, robot.upper)
    si = ob.SpaceInformation(space)
    checker = ClearanceChecker(si, dcc)
    validator = DccMotionValidator(si, dcc)
    si.setStateValidityChecker(checker)
    si.setMotionValidator(validator)
    rng = np.random.default_rng(int(seed))
    samplers: list[SeededSampler] = []  # keeps the Python objects alive while OMPL uses them

    def allocate(si_: ob.SpaceInformation) -> SeededSampler:
        samplers.append(SeededSampler(si_, checker, robot.lower, robot.upper, rng))
        return samplers[-1]

    si.setValidStateSamplerAllocator(allocate)
    si.setup()
    prm = og.PRM(si)
    prm.setMaxNearestNeighbors(int(k_neighbors))
    pdef = ob.ProblemDefinition(si)
    prm.setProblemDefinition(pdef)
    prm.setup()

    t0 = time.perf_counter()

    def done() -> bool:
        n = prm.milestoneCount()
        if progress is not None:
            progress(n)
        return n >= milestones

    prm.growRoadmapPtc(ob.PlannerTerminationCondition(done))
    build_s = time.perf_counter() - t0

    pd = ob.PlannerData(si)
    prm.getPlannerData(pd)
    dof = robot.dof
    V = np.array([state_array(pd.getVertex(i).getState(), dof) for i in range(pd.numVertices())])
    edges = sorted({(min(i, j), max(i, j)) for i in range(pd.numVertices()) for j in pd.getEdges(i) if i != j})
    E = np.array(edges, dtype=np.int64).reshape(-1, 2)
    lo_parts, hi_parts, owner = [], [], []
    for e, (i, j) in enumerate(E):
        got = validator.boxes_for(V[i], V[j])
        if got is None:
            res = dcc.check(V[i], V[j])
            if not res.free:
                raise RuntimeError(f"OMPL returned edge {i}-{j} that DCC does not certify")
            got = (res.boxes_lo, res.boxes_hi)
        lo, hi = got
        if validator.boxes.get((V[i].tobytes(), V[j].tobytes())) is None:
            lo, hi = lo[::-1], hi[::-1]  # stored from j to i: keep boxes ordered from edges[e, 0]
        lo_parts.append(lo)
        hi_parts.append(hi)
        owner.append(np.full(len(lo), e, dtype=np.int64))
    clearance = np.array([dcc.eta(q) + dcc.margin + world.distance_tolerance for q in V]) if len(V) else np.zeros((0, dof))
    boxes_lo = np.concatenate(lo_parts) if lo_parts else np.zeros((0, dof))
    boxes_hi = np.concatenate(hi_parts) if hi_parts else np.zeros((0, dof))
    box_edge = np.concatenate(owner) if owner else np.zeros(0, dtype=np.int64)
    meta = {
        "cell": cell.name,
        "cell_hash": cell.content_hash(),
        "robot_hash": cell.robot_hash(),
        "robot": robot.name,
        "dof": dof,
        "lower": robot.lower.tolist(),
        "upper": robot.upper.tolist(),
        "margin": dcc.margin,
        "code_version": code_version(),
        "dcc_version": DCC_VERSION,
        "certificate_version": dcc.certificate_version(),
        "ompl_planner": "PRM",
        "milestones_requested": int(milestones),
        "seed": int(seed),
        "k_neighbors": int(k_neighbors),
        "motions_checked": validator.checked,
        "motions_certified": validator.certified,
        "certified_share": round(validator.certified / max(validator.checked, 1), 4),
        "distance_queries": dcc.queries,
        "validity_checks": checker.calls,
        "build_seconds": round(build_s, 3),
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    return Roadmap(V, clearance, E, boxes_lo, boxes_hi, box_edge, meta)
