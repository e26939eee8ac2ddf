"""The recordings directory across restarts: past sessions' files by id, and unfinished files repaired.

A session's recording is ``<recordings>/<session-id>.rrd``; session ids are
``[<replica>-]<16 lowercase hex digits>`` (``service.ids``). After a restart the service no longer knows the session,
but the file is still the session's: ``past_recording`` finds it, accepting only an id of
exactly that form, so no request can name any other file.

A service killed (SIGKILL, power loss) while a session was live leaves its file without the
footer rerun writes on close: readable, but ``rerun rrd verify`` fails. ``repair_unfinished``
runs at start-up, before any session exists, and re-encodes each such file with rerun's own
``rrd optimize`` (every message that was flushed, plus a footer), replacing it atomically.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterable
from pathlib import Path

from service.ids import SESSION_ID_RE
from service.logs import log_event

def is_session_id(sid: str) -> bool:
    return SESSION_ID_RE.fullmatch(sid) is not None


def past_recording(recordings_dir: Path | None, sid: str) -> Path | None:
    """The finished recording of a session this process does not know (an earlier run's), or None."""
    if recordings_dir is None or not is_session_id(sid):
        return None
    path = recordings_dir / f"{sid}.rrd"
    return path if path.is_file() else None


def _finished(path: Path) -> bool:
    from rerun import bindings

    return bool(bindings.check_for_rrd_footer(str(path)))


def repair_unfinished(recordings_dir: Path | None, sessions: Iterable[str] | None = None) -> list[str]:
    """Give every session recording without a footer one (see the module docstring), or
    only those of ``sessions`` (ids of sessions that can no longer write: their process is
    gone); the session ids repaired. A file rerun cannot read at all is left as it is, and logged."""
    if recordings_dir is None or not recordings_dir.is_dir():
        return []
    try:
        from service.recording import snapshot
    except ImportError:  # pragma: no cover - recording unavailable: nothing to repair with
        return []
    repaired = []
    paths = sorted(recordings_dir.glob("*.rrd")) if sessions is None else [recordings_dir / f"{sid}.rrd" for sid in sessions if is_session_id(sid)]
    for path in paths:
        sid = path.stem
        if not is_session_id(sid) or not path.is_file():
            continue
        try:
            if _finished(path):
                continue
        except Exception:  # noqa: BLE001 - unreadable header: try the repair anyway
            pass
        tmp = path.with_name(f".{sid}.repair")
        try:
            snapshot(path, tmp)
            os.replace(tmp, path)
        except Exception as exc:  # noqa: BLE001 - one bad file must not stop the service
            tmp.unlink(missing_ok=True)
            log_event("recording.repair_failed", level="warning", session=sid, reason=str(exc)[:300])
            continue
        repaired.append(sid)
        log_event("recording.repaired", session=sid, reason="no footer (the service stopped without closing it): re-encoded")
    return repaired


def verifiable_snapshot(copy: Path, sid: str) -> Path:
    """A live recording's copy (no footer yet: the session still writes it) re-encoded by
    rerun with one (``service.recording.snapshot``), so it verifies as a finished file does;
    the copy itself when that fails (rerun's viewer reads it too), logged."""
    fd, out = tempfile.mkstemp(prefix=f"{sid}-", suffix=".rrd")
    os.close(fd)
    try:
        from service.recording import snapshot

        snapshot(copy, Path(out))
    except Exception as exc:  # noqa: BLE001 - the copy is still a recording
        Path(out).unlink(missing_ok=True)
        log_event("recording.snapshot_unverified", level="warning", session=sid, reason=f"{type(exc).__name__}: {exc}"[:300])
        return copy
    copy.unlink(missing_ok=True)
    return Path(out)
