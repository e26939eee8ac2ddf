"""The step request off the wire, fast: orjson and plain type checks, for the frames that are plainly valid.

A cell controller sends the same small object 30-100 times a second, always well formed.
``plain_step`` decodes it with orjson and checks it against the ``StepRequest`` rules by
hand (types, sizes, finiteness, the range of ``t``), about a tenth of the cost of
``json.loads`` plus pydantic validation. It accepts only what ``StepRequest`` accepts, with
the same values; anything else gives None, and the caller validates the body the ordinary
way (FastAPI for REST, ``StepRequest.model_validate`` for the stream), so every refusal
keeps its message, field names and status exactly.

Where orjson and ``json.loads`` could read the same text differently, None as well: orjson
refuses ``NaN``/``Infinity`` literals and out-of-range numbers (``json.loads`` reads them,
pydantic then refuses them with its own message), and it reads an integer literal beyond
64 bits as a float where ``json.loads`` keeps the integer; so any number of magnitude
>= ``BIG`` goes the ordinary way (no joint angle, pixel or time in range comes near it).
"""

from __future__ import annotations

import math
from typing import Any

import orjson

from planner.cell import MAX_DOF
from service.schemas import MAX_POINTS, MAX_T, StepRequest

BIG = 1e18  # below 2**63: orjson and json.loads agree on every number smaller than this
_FIELDS = frozenset(StepRequest.model_fields)
_isfinite = math.isfinite


def _num(x: Any) -> float | None:
    """x as a float when it is a JSON number pydantic's strict ``Finite`` takes unchanged (not bool)."""
    tx = type(x)
    if tx is float or tx is int:
        v = float(x)
        if _isfinite(v) and -BIG < v < BIG:
            return v
    return None


def plain_step(raw: bytes | str) -> StepRequest | None:
    """The ``StepRequest`` of ``raw`` when it is plainly valid, else None (validate it the ordinary way)."""
    try:
        data = orjson.loads(raw)
    except orjson.JSONDecodeError:
        return None
    if type(data) is not dict or not 3 <= len(data) <= 4 or not _FIELDS.issuperset(data) or "t" not in data:
        return None
    q, features, t = data.get("q"), data.get("features"), data["t"]
    if type(q) is not list or not 1 <= len(q) <= MAX_DOF or type(features) is not list or not 1 <= len(features) <= MAX_POINTS:
        return None
    qf = [_num(x) for x in q]
    if None in qf:
        return None
    pixels: list[list[float] | None] = []
    for f in features:
        if f is None:
            pixels.append(None)
            continue
        if type(f) is not list or len(f) != 2:
            return None
        u, v = _num(f[0]), _num(f[1])
        if u is None or v is None:
            return None
        pixels.append([u, v])
    tf = _num(t)
    if tf is None or not -MAX_T <= tf <= MAX_T:
        return None
    ft = None
    if "features_t" in data and data["features_t"] is not None:
        ft = _num(data["features_t"])
        if ft is None or not -MAX_T <= ft <= tf:
            return None
    return StepRequest.model_construct(q=qf, features=pixels, t=tf, features_t=ft)
