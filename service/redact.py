"""Server paths out of what clients see: a skip reason or an error message names files by
their name, never by where they are on the server."""

from __future__ import annotations

import re
from pathlib import Path

_FILE_URI = re.compile(r"file://(?:/[^\s'\"():,;]*/)?")
_ABSOLUTE = re.compile(r"(?<![\w<>.~:/-])[~]?/(?:[^\s'\"():,;/]+/)*([^\s'\"():,;/]*)")


def redact_paths(text: str, directory: Path | None = None, label: str = "<dir>") -> str:
    """``text`` with ``directory`` (resolved, and as given when absolute) written as ``label``
    where it starts a path, and every other absolute path (``/…``, ``~/…``, ``file:///…``)
    reduced to its last component (``/opt/ros/x.urdf`` -> ``x.urdf``). A path with a space
    in it keeps the words after the space."""
    if directory is not None:
        forms = {str(directory.resolve())} | ({str(directory)} if directory.is_absolute() else set())
        for full in sorted(forms, key=len, reverse=True):
            if full != "/":
                text = re.sub(rf"(?<![\w.~/-]){re.escape(full)}(?=/|$|[\s'\":,;)])", label, text)
    text = _FILE_URI.sub("", text)
    return _ABSOLUTE.sub(lambda m: m.group(1) or "/", text)
