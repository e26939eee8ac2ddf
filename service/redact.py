"""Server paths out of what clients see: a skip reason or an error message names files by
their name, never by where they are on the server."""

from __future__ import annotations

import re
from pathlib import Path

_ABSOLUTE = re.compile(r"(?<![\w<>.~:/-])/(?:[^\s'\"():,;/]+/)*([^\s'\"():,;/]*)")


def redact_paths(text: str, directory: Path | None = None, label: str = "<dir>") -> str:
    """``text`` with ``directory`` (as given and resolved) written as ``label`` and every
    other absolute path reduced to its last component (``/opt/ros/x.urdf`` -> ``x.urdf``)."""
    if directory is not None:
        for full in sorted({str(directory.resolve()), str(directory)}, key=len, reverse=True):
            if full not in (".", "", "/"):
                text = text.replace(full, label)
    return _ABSOLUTE.sub(lambda m: m.group(1) or "/", text)
