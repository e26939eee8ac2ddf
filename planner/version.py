"""The installed servoplan version: the one lookup for roadmap files, the service, its logs and the bench record."""

from __future__ import annotations

import functools
from importlib import metadata


@functools.cache
def version() -> str:
    try:
        return metadata.version("servoplan")
    except metadata.PackageNotFoundError:  # pragma: no cover
        return "0+unknown"
