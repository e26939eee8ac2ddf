"""System packages some tests need (docs/system-packages.md): a missing one fails the test
with the package's name, never skips it."""

from __future__ import annotations

import shutil

import pytest

PACKAGES = {"haproxy": "haproxy", "chromium": "chromium"}


def require(executable: str) -> str:
    """The path of ``executable``; fails the test, naming the Debian package, when it is missing."""
    found = shutil.which(executable) or shutil.which(executable, path="/usr/sbin:/usr/bin:/sbin:/bin")
    if found is None:
        pkg = PACKAGES.get(executable, executable)
        pytest.fail(f"this test needs the system package {pkg!r} ({executable} is not on PATH): apt-get install -y {pkg} (or run .ci/run, which installs it)", pytrace=False)
    return found
