"""Allowed-collision matrix: the robot's link pairs that self-collision does not check.

Placeholder: loading only (the generator follows)."""

from __future__ import annotations

from pathlib import Path


def acm_path(urdf: Path) -> Path:
    return urdf.with_suffix(".acm.toml")


def robot_ignore_pairs(urdf: Path) -> list[list[str]]:
    return []
