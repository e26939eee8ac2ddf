"""Session ids: ``<replica>-<16 hex digits>`` on a named replica, ``<16 hex digits>`` otherwise.

A load balancer in front of several replicas routes every ``/v1/sessions/<id>...`` request
by the id's prefix (``deploy/haproxy.cfg``): a session lives in exactly one replica's
memory. A replica name is lower-case letters and digits, starting with a letter, at most
16 characters; it cannot contain ``-``, so the first ``-`` of an id ends the prefix.
"""

from __future__ import annotations

import re
import secrets

REPLICA_PATTERN = r"[a-z][a-z0-9]{0,15}"
SESSION_ID_RE = re.compile(rf"(?:(?P<replica>{REPLICA_PATTERN})-)?(?P<token>[0-9a-f]{{16}})")


def valid_replica(name: str) -> bool:
    return re.fullmatch(REPLICA_PATTERN, name) is not None


def new_session_id(replica: str | None = None) -> str:
    """64 random bits, prefixed by the replica's name when there is one."""
    token = secrets.token_hex(8)
    return f"{replica}-{token}" if replica else token


def replica_of(session_id: str) -> str | None:
    """The replica prefix of a valid id (None without one); ValueError for an invalid id."""
    m = SESSION_ID_RE.fullmatch(session_id)
    if m is None:
        raise ValueError(f"{session_id!r} is not a session id ([<replica>-]<16 hex digits>)")
    return m.group("replica")


def recording_name(session_id: str) -> str:
    """The file name of a session's recording in the recordings directory."""
    return f"{session_id}.rrd"
