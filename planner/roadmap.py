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

Before any member is decompressed or allocated, ``Roadmap.load`` reads the zip directory and
each member's ``.npy`` header (a few hundred bytes): members must be stored uncompressed (so
what is loaded is at most what is on disk: no zip bomb), each member's size must equal what
its header declares (shape × item size), the shapes must agree ((V, dof), (E, 2), (B, dof),
(B,), dof <= 32), ``meta`` must be under 1 MiB and the whole file under ``MAX_FILE_BYTES``.
"""

from __future__ import annotations

import hashlib
import json
import time
import zipfile
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from planner.cell import BUNDLED_CELLS, MAX_DOF, Cell
from planner.collision import CollisionWorld
from planner.dcc import DCC_VERSION, Dcc
from planner.dcc_batch import check_edges, eta_rows
from planner.transforms import Array
from planner.version import version

FORMAT = "servoplan-roadmap"
FORMAT_VERSION = 1
ARRAYS = ("milestones", "clearance", "edges", "boxes_lo", "boxes_hi", "box_edge")
MAX_META_BYTES = 1 << 20
MAX_FILE_BYTES = 8 << 30  # generous: a 100k-milestone roadmap is about 0.2 GiB


class RoadmapError(ValueError):
    """A roadmap file that cannot be used, with the file and the reason."""


def certificate_version(cell: Cell, world: CollisionWorld | None = None) -> str:
    """The certificate version a roadmap of ``cell`` built by this code carries
    (``Dcc.certificate_version``)."""
    return Dcc(world or CollisionWorld.from_cell(cell)).certificate_version()


def _rebuild(path: Path | str, cell: str | None) -> str:
    return f"rebuild it: servoplan roadmap build {cell or '<cell>'} --out {Path(str(path)).name}"


def _cell_arg(cell: Cell) -> str:
    """How ``servoplan roadmap build`` is told of ``cell``: a bundled one by its name, one read
    from a file by the file's name (never its directory: the message may reach a client of the
    service), an inline one as ``<cell file>``."""
    source = Path(cell.source) if cell.source else None
    if source is not None and source.is_file():
        bundled = cell.name in BUNDLED_CELLS and source.resolve().parent == Path(__file__).resolve().parent / "cells"
        return cell.name if bundled else source.name
    return "<cell file>"


_META_TYPES: dict[str, tuple[type | tuple[type, ...], str]] = {  # what the code and GET /v1/roadmaps read from a roadmap's meta
    **{k: (str, "a string") for k in ("cell", "cell_hash", "robot_hash", "certificate_version", "code_version", "created", "robot", "planner")},
    **{k: (int, "an integer") for k in ("dof", "seed", "k_neighbors", "motions_checked", "motions_certified", "distance_queries", "milestones_requested")},
    **{k: ((int, float), "a number") for k in ("margin", "certified_share", "build_seconds")},
}
_ARRAY_KINDS = {  # dtype kinds each array may have
    "milestones": ("f", "floats"), "clearance": ("f", "floats"), "boxes_lo": ("f", "floats"), "boxes_hi": ("f", "floats"),
    "edges": ("iu", "integers"), "box_edge": ("iu", "integers"),
}


@dataclass
class Roadmap:
    milestones: Array
    clearance: Array
    edges: Array
    boxes_lo: Array
    boxes_hi: Array
    box_edge: Array
    meta: dict[str, Any] = field(default_factory=dict)

    def __getstate__(self) -> dict[str, Any]:
        """The roadmap's fields only: the query caches a process attaches (box index with its
        compiled entry point, edge keys, search structures) are rebuilt where it is unpickled."""
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @property
    def dof(self) -> int:
        return int(self.milestones.shape[1])

    def edge_boxes(self, e: int) -> tuple[Array, Array]:
        """The boxes of edge e, in order from edges[e, 0] to edges[e, 1]."""
        lo, hi = self._edge_slices()
        return self.boxes_lo[lo[e] : hi[e]], self.boxes_hi[lo[e] : hi[e]]

    def edges_by_ends(self) -> dict[tuple[bytes, bytes], tuple[Array, Array]]:
        """Every edge keyed by its two milestones' coordinates (smaller bytes first), with its
        boxes ordered from the first key to the second: the graph without its numbering."""
        out = {}
        for e, (i, j) in enumerate(self.edges):
            lo, hi = self.edge_boxes(e)
            a, b = self.milestones[i].tobytes(), self.milestones[j].tobytes()
            if a > b:
                a, b, lo, hi = b, a, lo[::-1], hi[::-1]
            out[(a, b)] = (lo, hi)
        return out

    def same_graph(self, other: Roadmap) -> bool:
        """The same milestones joined by the same edges with the same boxes, numbering aside."""
        mine, theirs = self.edges_by_ends(), other.edges_by_ends()
        return mine.keys() == theirs.keys() and all(
            np.array_equal(lo, theirs[k][0]) and np.array_equal(hi, theirs[k][1]) for k, (lo, hi) in mine.items()
        )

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
        _check_members(path)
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
        except RecursionError:
            raise RoadmapError(f"{path}: not a servoplan roadmap (its meta is nested too deep to read)") from None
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
        problems = [f"meta {key!r} is not {what}" for key, (types, what) in _META_TYPES.items()
                    if key in self.meta and (not isinstance(self.meta[key], types) or isinstance(self.meta[key], bool))]
        for name in ARRAYS:
            kind = getattr(self, name).dtype.kind
            if kind not in _ARRAY_KINDS[name][0]:
                problems.append(f"{name} are not {_ARRAY_KINDS[name][1]} (dtype {getattr(self, name).dtype})")
        if problems:
            raise RoadmapError(f"{path}: inconsistent roadmap: {'; '.join(problems)}")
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
        if self.clearance.size and (np.isnan(self.clearance).any() or (self.clearance == -np.inf).any()):
            problems.append("clearance NaN or -inf (+inf is a body with nothing to meet)")
        if problems:
            raise RoadmapError(f"{path}: inconsistent roadmap: {'; '.join(problems)}")

    def check_cell(self, cell: Cell, path: Path | str = "<roadmap>", world: CollisionWorld | None = None) -> None:
        """Raise RoadmapError unless this roadmap was built for ``cell``'s robot and scene,
        with the certificate version this code gives the cell (``world``: the cell's, if built)."""
        if self.meta.get("robot_hash") != cell.robot_hash():
            raise RoadmapError(
                f"{path}: built for another robot or other joint limits (cell {self.meta.get('cell')!r}), not for cell {cell.name!r}; "
                f"{_rebuild(path, _cell_arg(cell))}"
            )
        if self.meta.get("cell_hash") != cell.content_hash():
            raise RoadmapError(
                f"{path}: built for another scene (cell {self.meta.get('cell')!r}); the obstacles or safety margin of {cell.name!r} differ; "
                f"{_rebuild(path, _cell_arg(cell))}"
            )
        want = certificate_version(cell, world)
        if self.meta.get("certificate_version") != want:
            raise RoadmapError(
                f"{path}: certificate version {str(self.meta.get('certificate_version', 'none'))[:12]} does not match this code's "
                f"{want[:12]} for cell {cell.name!r} (motion bounds, distance tolerance, margin, collision shapes or "
                f"self-collision pairs changed); {_rebuild(path, _cell_arg(cell))}"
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


def _check_members(path: Path) -> None:
    """The zip-level checks of the module docstring; reads only the directory and the .npy headers."""
    try:
        with zipfile.ZipFile(path) as zf:
            infos = zf.infolist()
            if len(infos) > len(ARRAYS) + 1:
                raise RoadmapError(f"{path}: not a servoplan roadmap ({len(infos)} members, expected {len(ARRAYS) + 1})")
            shapes: dict[str, tuple[int, ...]] = {}
            total = 0
            for info in infos:
                name = info.filename.removesuffix(".npy")
                if name not in ("meta", *ARRAYS):
                    raise RoadmapError(f"{path}: not a servoplan roadmap (unexpected member {info.filename!r})")
                if info.compress_type != zipfile.ZIP_STORED:
                    raise RoadmapError(
                        f"{path}: member {name!r} is compressed; roadmaps are stored uncompressed (Roadmap.save) and a compressed "
                        "member is not expanded (it could be a zip bomb): rebuild the roadmap"
                    )
                total += info.file_size
                if total > MAX_FILE_BYTES:
                    raise RoadmapError(f"{path}: members larger than {MAX_FILE_BYTES >> 30} GiB in all")
                with zf.open(info) as fh:
                    version = np.lib.format.read_magic(fh)
                    if version == (1, 0):
                        shape, _, dtype = np.lib.format.read_array_header_1_0(fh, max_header_size=10000)
                    elif version == (2, 0):
                        shape, _, dtype = np.lib.format.read_array_header_2_0(fh, max_header_size=10000)
                    else:
                        raise RoadmapError(f"{path}: member {name!r} has .npy version {version}")
                    header = fh.tell()
                declared = header + int(np.prod(shape, dtype=object)) * dtype.itemsize
                if declared != info.file_size:
                    raise RoadmapError(f"{path}: member {name!r} declares shape {shape} ({declared} bytes) but holds {info.file_size} bytes")
                shapes[name] = tuple(int(x) for x in shape)
        if "meta" in shapes and shapes["meta"] and shapes["meta"][0] > MAX_META_BYTES:
            raise RoadmapError(f"{path}: meta is {shapes['meta'][0]} bytes, at most {MAX_META_BYTES}")
    except RoadmapError:
        raise
    except (zipfile.BadZipFile, EOFError, OSError, ValueError, TypeError, KeyError) as exc:
        raise RoadmapError(f"{path}: unreadable or truncated roadmap file ({type(exc).__name__}: {exc})") from None
    if all(n in shapes for n in ARRAYS):
        m, c, e, lo, hi, be = (shapes[n] for n in ARRAYS)
        ok = (
            len(m) == 2 and m[1] <= MAX_DOF and c == m and len(e) == 2 and e[1] == 2
            and len(lo) == 2 and lo == hi and lo[1] == m[1] and be == (lo[0],)
        )
        if not ok:
            raise RoadmapError(f"{path}: inconsistent roadmap: array shapes {dict(zip(ARRAYS, (m, c, e, lo, hi, be)))}")


def _checksum(arrays: dict[str, Array]) -> str:
    h = hashlib.sha256()
    for name in ARRAYS:
        a = np.ascontiguousarray(arrays[name])
        h.update(name.encode())
        h.update(str(a.dtype).encode())
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


Mapper = Callable[[Callable[[Any], Any], Iterable[Any]], Iterable[Any]]
"""``map``-like executor: ``mapper(fn, items)`` gives ``fn(item)`` for every item, in the order
of the items. ``builtins.map`` is the serial one; the function is pure and picklable, so a
mapper may run it in other processes or on other machines, and run an item again."""

CANDIDATE_BLOCK = 512
SAMPLE_BATCH = 1024
EDGE_BATCH = 1024

_PROCESS_DCC: dict[tuple[str, str], Dcc] = {}


def _process_dcc(cell: Cell) -> Dcc:
    """This process's DCC for ``cell`` (built once per process and cell content)."""
    key = (cell.content_hash(), cell.robot_hash())
    dcc = _PROCESS_DCC.get(key)
    if dcc is None:
        if len(_PROCESS_DCC) >= 4:
            _PROCESS_DCC.clear()
        dcc = _PROCESS_DCC[key] = Dcc(CollisionWorld.from_cell(cell))
    return dcc


class _LocalDcc:
    """Pickles to its cell alone: in the building process it uses the caller's DCC, elsewhere
    one built from the cell (``CollisionWorld.from_cell``), so both give the same answers."""

    _transient: tuple[str, ...] = ("_dcc",)

    def __init__(self, cell: Cell, dcc: Dcc | None) -> None:
        self.cell = cell
        self._dcc = dcc

    def __getstate__(self) -> dict[str, Any]:
        return {k: v for k, v in self.__dict__.items() if k not in self._transient}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self.__dict__.update(dict.fromkeys(self._transient))

    def dcc(self) -> Dcc:
        if self._dcc is None:
            self._dcc = _process_dcc(self.cell)
        return self._dcc


def _scene_meta(cell: Cell, robot: Any, dcc: Dcc) -> dict[str, Any]:
    """What a roadmap was built for and certified with (``Roadmap.load`` checks it)."""
    return {
        "cell": cell.name,
        "dcc_version": DCC_VERSION,
        "certificate_version": dcc.certificate_version(),
        "cell_hash": cell.content_hash(),
        "robot_hash": cell.robot_hash(),
        "robot": robot.name,
        "dof": robot.dof,
        "lower": robot.lower.tolist(),
        "upper": robot.upper.tolist(),
        "margin": dcc.margin,
        "code_version": version(),
    }


class ClearanceBatch(_LocalDcc):
    """Pure: configurations (B, dof) -> η (B, channels), the clearance beyond the margin per
    DCC channel (``Dcc.eta_channels``: bodies, then self-collision body pairs); a
    configuration is a valid milestone when every η > 0."""

    def __call__(self, qs: Array) -> Array:
        return eta_rows(self.dcc(), qs)


class EdgeCertifier(_LocalDcc):
    """Pure: candidate edges (C, 2) of milestone indices -> their DCC verdicts.

    Each motion runs from ``milestones[a]`` to ``milestones[b]`` (the direction OMPL's PRM
    checks it in: from the earlier milestone to the new one). The milestones' η travel with
    the certifier, so no endpoint is measured twice; the checks run in one compiled call
    (``planner.dcc_batch.check_edges``: ``Dcc.check`` bit for bit). Returns
    ``(free (C,) bool, boxes per edge (C,) int, boxes_lo, boxes_hi, distance queries)``, the
    boxes of the free edges in order, each edge's boxes ordered from a to b.
    """

    def __init__(self, cell: Cell, milestones: Array, eta: Array, dcc: Dcc | None = None) -> None:
        super().__init__(cell, dcc)
        self.milestones = np.ascontiguousarray(milestones, dtype=float)
        self.eta = np.asarray(eta, dtype=float)

    def __call__(self, pairs: Array) -> tuple[Array, Array, Array, Array, int]:
        return check_edges(self.dcc(), self.milestones, self.eta, pairs)


def candidate_edges(milestones: Array, k: int, block: int = CANDIDATE_BLOCK) -> Array:
    """The motions OMPL's PRM (``og.PRM``, k-nearest connection) tries, all at once: for each
    milestone m, in sampling order, its ``k`` nearest earlier milestones n < m (Euclidean
    joint distance), nearest first; rows (n, m).

    PRM's connection rule tries every one of them whatever the earlier checks said, so the
    candidate set is fixed by the milestones alone and the checks can run in any order or
    in parallel. Blocks of ``block`` milestones (``candidate_blocks``): a k-d tree over all
    earlier blocks plus exact distances within the block; O(V·log V) per block.
    """
    rows = list(candidate_blocks(milestones, k, block))
    return np.concatenate(rows) if rows else np.zeros((0, 2), dtype=np.int64)


def candidate_count(n: int, k: int) -> int:
    """How many rows ``candidate_edges`` gives for n milestones: Σ_m min(k, m)."""
    return int(np.minimum(np.arange(n), k).sum())


def candidate_blocks(milestones: Array, k: int, block: int = CANDIDATE_BLOCK) -> Iterator[Array]:
    """``candidate_edges`` block by block of ``block`` milestones, as each is computed."""
    from scipy.spatial import cKDTree

    Q = np.ascontiguousarray(milestones, dtype=float)
    V = len(Q)
    for s in range(0, V, block):
        e = min(s + block, V)
        B = Q[s:e]
        inner = np.sqrt(((B[:, None, :] - B[None, :, :]) ** 2).sum(axis=2))
        inner[np.triu_indices(e - s)] = np.inf  # only earlier milestones of the block
        d_parts, i_parts = [inner], [np.broadcast_to(np.arange(s, e), inner.shape)]
        if s > 0:
            kk = min(k, s)
            d, i = cKDTree(Q[:s]).query(B, k=kk)
            d_parts.append(np.asarray(d).reshape(len(B), kk))
            i_parts.append(np.asarray(i).reshape(len(B), kk))
        D = np.concatenate(d_parts, axis=1)
        I = np.concatenate(i_parts, axis=1)
        order = np.lexsort((I, D), axis=1)[:, :k]
        Dk = np.take_along_axis(D, order, axis=1)
        Ik = np.take_along_axis(I, order, axis=1)
        m = np.broadcast_to(np.arange(s, e)[:, None], Ik.shape)
        keep = np.isfinite(Dk)
        yield np.stack([Ik[keep], m[keep]], axis=1).astype(np.int64)


def _sample_milestones(
    sampler: ClearanceBatch, lower: Array, upper: Array, n: int, rng: np.random.Generator, run: Mapper,
    progress: Callable[[str, int, int], None] | None,
) -> tuple[Array, Array, int]:
    """The first ``n`` valid draws of ``rng.uniform(lower, upper)``: the same sequence
    ``SeededSampler`` gives OMPL, drawn in blocks (numpy draws a block as it draws its rows
    one by one) and measured in batches over ``run``. Returns (milestones, η, draws measured)."""
    dof = len(lower)
    got_q: list[Array] = []
    got_e: list[Array] = []
    drawn = 0
    limit = 1000 * n
    while len(got_q) < n:
        need = n - len(got_q)
        rate = len(got_q) / drawn if drawn else 1.0
        size = min(int(np.ceil(need / max(rate, 0.01) * 1.05)) + 8, limit - drawn)
        if size <= 0:
            raise RuntimeError(
                f"only {len(got_q)} of {n} milestones in {drawn} uniform draws: the obstacles and margin leave almost no free joint space"
            )
        Q = rng.uniform(lower, upper, size=(size, dof))
        batches = [Q[i : i + SAMPLE_BATCH] for i in range(0, size, SAMPLE_BATCH)]
        for qs, eta in zip(batches, run(sampler, batches)):
            drawn += len(qs)
            _keep_valid(qs, eta, got_q, got_e, n)
            if progress is not None:
                progress("milestones", len(got_q), n)
    return np.array(got_q), np.array(got_e), drawn


def _keep_valid(qs: Array, eta: Array, got_q: list[Array], got_e: list[Array], n: int) -> None:
    """Append, in draw order, the draws with η > 0 for every body until there are n."""
    ok = np.all(eta > 0, axis=1)
    for q, e in zip(qs[ok], eta[ok]):
        if len(got_q) >= n:
            return
        got_q.append(q)
        got_e.append(e)


def _view_box(cell: Cell, world: CollisionWorld) -> tuple[Array, Array]:
    """The joint box of the start and the goal configuration (IK of the desired camera pose;
    the start alone when there is none), padded by ``cell.roadmap.view_pad_deg``, within the limits."""
    from planner.ik import goal_configuration

    robot = world.robot
    pts = [cell.q0]
    try:
        pts.append(goal_configuration(cell, robot=robot, world=world).q)
    except ValueError:
        pass
    pad = np.radians(cell.roadmap.view_pad_deg)
    P = np.vstack(pts)
    return np.maximum(P.min(axis=0) - pad, robot.lower), np.minimum(P.max(axis=0) + pad, robot.upper)


def _sample_view_milestones(
    sampler: ClearanceBatch, cell: Cell, world: CollisionWorld, n: int, rng: np.random.Generator, run: Mapper,
) -> tuple[Array, Array, int]:
    """The first ``n`` draws of ``rng.uniform`` over ``_view_box`` that lie in the cell's view
    set (``planner.view.ViewSet``, margin ``view_margin_px``) with η > 0 for every body."""
    from planner.view import ViewSet

    lo, hi = _view_box(cell, world)
    view = ViewSet.from_cell(cell, world.robot, cell.roadmap.view_margin_px)
    got_q: list[Array] = []
    got_e: list[Array] = []
    drawn = 0
    for _ in range(1000):
        if len(got_q) >= n:
            break
        Q = rng.uniform(lo, hi, size=(4096, len(lo)))
        Q = Q[view.contains(Q)]
        batches = [Q[i : i + SAMPLE_BATCH] for i in range(0, len(Q), SAMPLE_BATCH)]
        for qs, eta in zip(batches, run(sampler, batches)):
            drawn += len(qs)
            _keep_valid(qs, eta, got_q, got_e, n)
    if len(got_q) < n:
        raise RuntimeError(f"{cell.name}: only {len(got_q)} of {n} view-set milestones in 4M draws; lower roadmap.view_share or view_margin_px")
    return np.array(got_q).reshape(-1, len(lo)), np.array(got_e).reshape(len(got_q), -1), drawn


def build_roadmap(
    cell: Cell,
    milestones: int = 1000,
    seed: int = 0,
    k_neighbors: int = 10,
    progress: Callable[[str, int, int], None] | None = None,
    world: CollisionWorld | None = None,
    executor: Mapper | None = None,
) -> Roadmap:
    """A PRM of ``milestones`` valid states with every edge DCC-certified: OMPL's ``og.PRM``
    (k-nearest connection, ``build_roadmap_ompl``) computed in batches.

    1. milestones: the first ``milestones`` draws of ``default_rng(seed).uniform`` over the
       joint box with η > 0 for every body (``ClearanceBatch``);
    2. candidates: each milestone's ``k_neighbors`` nearest earlier ones (``candidate_edges``);
    3. certification: DCC on every candidate, from the earlier milestone to the later
       (``EdgeCertifier``, mapped; the parallel part);
    4. the certified candidates are the edges; milestones without one are dropped (as OMPL's
       ``PlannerData`` drops them), the rest keep their sampling order.

    With ``cell.roadmap.view_share`` = s > 0, the last round(s·milestones) milestones are
    drawn instead from ``default_rng([seed, 1])`` over the start-goal joint box
    (``_view_box``) among the configurations that see the whole target
    (``planner.view.ViewSet``): the task's view set, where a servo corridor has to run, is
    a tiny share of the joint box (0.4 % on a465-post) and uniform draws almost never land in it.

    ``executor`` maps step 3 over batches of ``EDGE_BATCH`` candidates (``Mapper``; default
    serial, in this process, with ``world`` if given, which must be
    ``CollisionWorld.from_cell(cell)``), handed to it as step 2 finds them, block by block,
    so a parallel executor certifies while the k-d tree still runs. Steps 1 and 2 run in
    this process (step 1 is one compiled distance query per draw, about 2 % of a build's
    queries: shipping it costs more than it takes). The same cell, seed and parameters give
    the same roadmap, bit for bit, whatever the executor, the number of workers or the
    process. ``progress(phase, done, total)`` with phase "milestones" then "edges". The
    phase times in ``meta["phase_seconds"]`` add up to the build: "candidates" is the k-d
    tree's time, "certification" the rest of steps 2-3 (waiting for the executor).
    """
    if milestones < 2:
        raise ValueError("a roadmap needs at least 2 milestones")
    if k_neighbors < 1:
        raise ValueError("k_neighbors must be at least 1")
    world = world or CollisionWorld.from_cell(cell)
    robot = world.robot
    dof = robot.dof
    dcc = Dcc(world)
    run: Mapper = executor if executor is not None else map
    rng = np.random.default_rng(int(seed))
    timings: dict[str, float] = {}

    t0 = time.perf_counter()
    n_view = int(round(cell.roadmap.view_share * int(milestones)))
    sampler = ClearanceBatch(cell, dcc)
    Q, eta, drawn = _sample_milestones(sampler, robot.lower, robot.upper, int(milestones) - n_view, rng, map, progress)
    if n_view:
        Qv, etav, drawn_v = _sample_view_milestones(sampler, cell, world, n_view, np.random.default_rng([int(seed), 1]), map)
        Q, eta, drawn = np.vstack([Q, Qv]), np.vstack([eta, etav]), drawn + drawn_v
    t1 = time.perf_counter()
    timings["milestones"] = t1 - t0

    certifier = EdgeCertifier(cell, Q, eta, dcc)
    total = candidate_count(len(Q), int(k_neighbors))
    pair_parts: list[Array] = []
    spent = [0.0]

    def batches() -> Iterator[Array]:
        """Edge batches of ``EDGE_BATCH`` candidates, handed out as the candidate blocks are found."""
        pending = np.zeros((0, 2), dtype=np.int64)
        blocks = candidate_blocks(Q, int(k_neighbors))
        while True:
            tb = time.perf_counter()
            rows = next(blocks, None)
            spent[0] += time.perf_counter() - tb
            if rows is None:
                break
            pair_parts.append(rows)
            pending = np.concatenate([pending, rows])
            while len(pending) >= EDGE_BATCH:
                yield pending[:EDGE_BATCH]
                pending = pending[EDGE_BATCH:]
        if len(pending):
            yield pending

    free_parts, count_parts, lo_parts, hi_parts = [], [], [], []
    queries = drawn
    done = 0
    for free, count, lo, hi, nq in run(certifier, batches()):
        free_parts.append(free)
        count_parts.append(count)
        lo_parts.append(lo)
        hi_parts.append(hi)
        queries += int(nq)
        done += len(free)
        if progress is not None:
            progress("edges", done, total)
    t3 = time.perf_counter()
    pairs = np.concatenate(pair_parts) if pair_parts else np.zeros((0, 2), dtype=np.int64)
    if len(pairs) != total or done != total:
        raise RuntimeError(f"roadmap build: {len(pairs)} candidate edges found, {done} checked, {total} expected")
    timings["candidates"] = spent[0]
    timings["certification"] = t3 - t1 - spent[0]

    free = np.concatenate(free_parts) if free_parts else np.zeros(0, dtype=bool)
    count = np.concatenate(count_parts)[free] if count_parts else np.zeros(0, dtype=np.int64)
    lo_all = np.concatenate(lo_parts) if lo_parts else np.zeros((0, dof))
    hi_all = np.concatenate(hi_parts) if hi_parts else np.zeros((0, dof))
    found = pairs[free]
    used = np.unique(found)
    renumber = np.full(len(Q), -1, dtype=np.int64)
    renumber[used] = np.arange(len(used))
    E = renumber[found].reshape(-1, 2)
    order = np.lexsort((E[:, 1], E[:, 0]))
    starts = np.cumsum(count) - count  # each certified candidate's first box in lo_all
    n_sorted = count[order]
    first = np.cumsum(n_sorted) - n_sorted
    take = np.repeat(starts[order] - first, n_sorted) + np.arange(int(n_sorted.sum()))
    E = E[order]
    boxes_lo, boxes_hi = lo_all[take], hi_all[take]
    box_edge = np.repeat(np.arange(len(E), dtype=np.int64), n_sorted)
    V = Q[used] if len(used) else np.zeros((0, dof))
    clearance = dcc.fold(eta[used]) + dcc.margin + world.distance_tolerance if len(used) else np.zeros((0, dof))
    timings["assembly"] = time.perf_counter() - t3
    build_s = time.perf_counter() - t0
    meta = {
        **_scene_meta(cell, robot, dcc),
        "planner": "PRM",
        "connection": f"{int(k_neighbors)} nearest earlier milestones (og.PRM's rule)",
        "milestones_requested": int(milestones),
        "view_milestones": int(n_view),
        "milestones_isolated": int(len(Q) - len(used)),
        "seed": int(seed),
        "k_neighbors": int(k_neighbors),
        "motions_checked": int(len(pairs)),
        "motions_certified": int(free.sum()),
        "certified_share": round(int(free.sum()) / max(len(pairs), 1), 4),
        "distance_queries": int(queries),
        "validity_checks": int(drawn),
        "build_seconds": round(build_s, 3),
        "phase_seconds": {k: round(v, 3) for k, v in timings.items()},
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    return Roadmap(V, clearance, E, boxes_lo, boxes_hi, box_edge, meta)


def build_roadmap_ompl(
    cell: Cell,
    milestones: int = 1000,
    seed: int = 0,
    k_neighbors: int = 10,
    progress: Callable[[int], None] | None = None,
    world: CollisionWorld | None = None,
) -> Roadmap:
    """The reference build: OMPL's own ``og.PRM`` grown to ``milestones`` valid states with DCC
    as its motion validator, every motion checked inline, in one process.

    ``build_roadmap`` makes the same graph (same milestones, edges and boxes; the milestones
    numbered in another order: OMPL's ``PlannerData`` numbers them by first edge) with the
    edge checks batched and mapped over an executor; the tests hold the two against each
    other and the bench times both.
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
        **_scene_meta(cell, robot, dcc),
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
