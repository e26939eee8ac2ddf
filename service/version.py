"""The installed servoplan version (one lookup for the app, the routes and the logs)."""

from __future__ import annotations

import functools
from importlib import metadata


@functools.cache
def version() -> str:
    try:
        return metadata.version("servoplan")
    except metadata.PackageNotFoundError:  # pragma: no cover
        return "0+unknown"
