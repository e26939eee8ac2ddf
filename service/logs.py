"""Structured logs: one JSON object per line per event (session created, stopped, halted,
deleted; roadmap loaded or skipped; service start and shutdown)."""

from __future__ import annotations

import json
import logging
import math
import sys
import time
from typing import Any

EVENTS = logging.getLogger("servoplan.events")


def log_event(event: str, level: str = "info", **fields: Any) -> None:
    rec = {"ts": round(time.time(), 3), "level": level, "event": event, **{k: _plain(v) for k, v in fields.items()}}
    EVENTS.log(getattr(logging, level.upper(), logging.INFO), json.dumps(rec, default=str))


def _plain(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def configure(level: str = "info", stream: Any = None) -> None:
    """Print events as bare JSON lines on stderr (what ``servoplan serve`` does)."""
    handler = logging.StreamHandler(stream or sys.stderr)
    handler.setFormatter(logging.Formatter("%(message)s"))
    EVENTS.handlers[:] = [handler]
    EVENTS.setLevel(getattr(logging, level.upper(), logging.INFO))
    EVENTS.propagate = False
