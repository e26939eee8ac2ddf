"""Service settings: plain environment variables, overridable by ``servoplan serve`` options.

| variable | default | meaning |
| --- | --- | --- |
| ``SERVOPLAN_TOKEN`` | unset | bearer token every ``/v1`` route requires; without it the service binds loopback only |
| ``SERVOPLAN_HOST`` | ``127.0.0.1`` | address to bind |
| ``SERVOPLAN_PORT`` | ``8000`` | port |
| ``SERVOPLAN_ROADMAPS`` | unset | directory whose ``*.npz`` roadmaps are loaded at start-up |
| ``SERVOPLAN_CELLS`` | unset | directory whose cell files (``*.toml``, also one level down) are served by name |
| ``SERVOPLAN_RECORDINGS`` | unset | directory for ``<session-id>.rrd`` recordings (unset: no recording) |
| ``SERVOPLAN_MAX_SESSIONS`` | ``16`` | live sessions at once (more: 429) |
| ``SERVOPLAN_WATCHDOG_S`` | ``5`` | a session not stepped for this long is halted |
| ``SERVOPLAN_BODY_LIMIT`` | ``262144`` | largest request body in bytes (more: 413) |
| ``SERVOPLAN_READ_TIMEOUT_S`` | ``10`` | a request must arrive whole (headers and body) within this (else 408) |
| ``SERVOPLAN_WORKERS`` | ``1`` | processes that hold the sessions (``servoplan serve --workers``) |
| ``SERVOPLAN_WORKER_TIMEOUT_S`` | ``30`` | longest a worker process may be on one call (then 503, and the worker is replaced), and longest a call may wait in its queue (then 503, not run) |
| ``SERVOPLAN_REPLICA`` | unset | this replica's name behind a load balancer: session ids become ``<name>-<hex>`` (``service.ids``) |
"""

from __future__ import annotations

import ipaddress
import math
import os
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any, Callable

from service.ids import valid_replica

TOKEN_ENV = "SERVOPLAN_TOKEN"
MIN_TOKEN_LENGTH = 16  # characters a token must have when the service binds beyond loopback


class SettingsError(ValueError):
    """An environment variable or option that cannot be used; ``setting``: the field it is, when one."""

    def __init__(self, message: str, setting: str | None = None) -> None:
        super().__init__(message)
        self.setting = setting


_TIME_BOUNDS = (  # (setting, largest value): each must be a finite number in (0, largest]
    ("watchdog_s", 3600.0), ("lock_timeout_s", 600.0), ("halted_ttl_s", 7 * 86400.0), ("q_tolerance", 1.0),
    ("sweep_interval_s", 60.0), ("read_timeout_s", 600.0), ("worker_timeout_s", 600.0),
)


def _text(raw: str) -> str:
    return raw


#: setting -> (the environment variable ``Settings.from_env`` reads it from, how its text is read)
_ENV: dict[str, tuple[str, Callable[[str], Any]]] = {
    "host": ("SERVOPLAN_HOST", _text), "port": ("SERVOPLAN_PORT", int),
    "roadmaps_dir": ("SERVOPLAN_ROADMAPS", Path), "cells_dir": ("SERVOPLAN_CELLS", Path), "recordings_dir": ("SERVOPLAN_RECORDINGS", Path),
    "max_sessions": ("SERVOPLAN_MAX_SESSIONS", int), "watchdog_s": ("SERVOPLAN_WATCHDOG_S", float), "body_limit": ("SERVOPLAN_BODY_LIMIT", int),
    "workers": ("SERVOPLAN_WORKERS", int), "read_timeout_s": ("SERVOPLAN_READ_TIMEOUT_S", float),
    "worker_timeout_s": ("SERVOPLAN_WORKER_TIMEOUT_S", float), "replica": ("SERVOPLAN_REPLICA", _text),
}


@dataclass(frozen=True)
class Settings:
    token: str | None = None
    host: str = "127.0.0.1"
    port: int = 8000
    roadmaps_dir: Path | None = None
    cells_dir: Path | None = None
    recordings_dir: Path | None = None
    max_sessions: int = 16
    watchdog_s: float = 5.0
    body_limit: int = 256 * 1024
    q_tolerance: float = 0.05  # rad beyond the joint limits a measured q may be before it is rejected (422)
    lock_timeout_s: float = 5.0  # a step waits this long for the session's previous step (then 409)
    halted_ttl_s: float = 3600.0  # halted sessions nobody deletes are forgotten after this long
    ended_kept: int = 1000  # how many ended sessions' recordings stay downloadable by id
    sweep_interval_s: float | None = None  # watchdog scan period; default min(1, watchdog_s / 4)
    workers: int = 1  # processes that hold sessions; 1: sessions live in the HTTP process
    read_timeout_s: float = 10.0  # a request must arrive whole within this (service.server)
    worker_timeout_s: float = 30.0  # --workers N: longest a worker may be on one call (then 503, replaced) or a call may queue (then 503, not run)
    replica: str | None = None  # name prefixed to session ids, for routing by a load balancer (service.ids)

    def __post_init__(self) -> None:
        if self.token is not None and not self.token.strip():
            object.__setattr__(self, "token", None)
        if not 0 < self.port < 65536:
            raise SettingsError(f"port must be in 1..65535, got {self.port}", "port")
        if not 1 <= self.workers <= 64:
            raise SettingsError(f"workers must be in 1..64, got {self.workers}", "workers")
        if self.max_sessions < 1:
            raise SettingsError(f"max_sessions must be >= 1, got {self.max_sessions}", "max_sessions")
        for name, hi in _TIME_BOUNDS:
            v = getattr(self, name)
            if v is None and name == "sweep_interval_s":
                continue
            if not (isinstance(v, (int, float)) and math.isfinite(v) and 0 < v <= hi):
                raise SettingsError(f"{name} must be a finite number in (0, {hi:g}], got {v}", name)
        if self.body_limit < 1024:
            raise SettingsError(f"body_limit must be at least 1024 bytes, got {self.body_limit}", "body_limit")
        if self.replica is not None and not valid_replica(self.replica):
            raise SettingsError(f"replica must be lower-case letters and digits, starting with a letter, at most 16 characters (no '-'), got {self.replica!r}", "replica")
        for name in ("roadmaps_dir", "recordings_dir", "cells_dir"):
            v = getattr(self, name)
            if v is not None and not isinstance(v, Path):
                object.__setattr__(self, name, Path(v))

    @property
    def sweep_s(self) -> float:
        return self.sweep_interval_s if self.sweep_interval_s else min(1.0, self.watchdog_s / 4)

    @classmethod
    def from_env(cls, env: dict[str, str] | None = None, token_env: str = TOKEN_ENV, **overrides: Any) -> Settings:
        """Settings from the environment (``env`` defaults to ``os.environ``); ``overrides``
        that are not None win."""
        env = os.environ if env is None else env
        vals: dict[str, Any] = {"token": env.get(token_env) or None}
        for setting, (name, read) in _ENV.items():
            raw = env.get(name)
            if raw:
                try:
                    vals[setting] = read(raw)
                except ValueError:
                    raise SettingsError(f"{name}={raw!r} is not a valid {read.__name__}", setting) from None
        given = {k: v for k, v in overrides.items() if v is not None}
        from_env = set(vals) - set(given)
        vals.update(given)
        known = {f.name for f in fields(cls)}
        unknown = set(vals) - known
        if unknown:
            raise SettingsError(f"unknown settings: {', '.join(sorted(unknown))}")
        try:
            return cls(**{k: v for k, v in vals.items() if v is not None})
        except SettingsError as exc:  # a value the environment gave: say which variable
            if exc.setting in from_env and exc.setting in _ENV:
                raise SettingsError(f"{_ENV[exc.setting][0]}: {exc}", exc.setting) from None
            raise

    def with_(self, **changes: Any) -> Settings:
        return replace(self, **changes)


def is_loopback(host: str) -> bool:
    """True for localhost and loopback addresses (127.0.0.0/8, ::1)."""
    h = host.strip().strip("[]").lower()
    if h == "localhost":
        return True
    try:
        addr = ipaddress.ip_address(h.split("%", 1)[0])
    except ValueError:
        return False  # a host name other than localhost: could resolve to anything
    mapped = getattr(addr, "ipv4_mapped", None)
    return bool((mapped or addr).is_loopback)


def check_bind(host: str, token: str | None) -> None:
    """Raise SettingsError when ``host`` is not loopback and there is no token, or the token
    is shorter than ``MIN_TOKEN_LENGTH`` characters (guessable)."""
    if is_loopback(host):
        return
    if not token:
        raise SettingsError(
            f"refusing to bind {host!r} without a token: set {TOKEN_ENV} (a long random string; clients send "
            f"'Authorization: Bearer <token>'), e.g. `docker run -e {TOKEN_ENV}=$(openssl rand -hex 32) ...`, "
            "or bind 127.0.0.1"
        )
    if len(token) < MIN_TOKEN_LENGTH:
        raise SettingsError(
            f"refusing to bind {host!r} with a {len(token)}-character token: a token must have at least {MIN_TOKEN_LENGTH} "
            f"characters beyond loopback (e.g. {TOKEN_ENV}=$(openssl rand -hex 32))"
        )
