"""Recording off the step's critical path.

A ``SessionRecorder`` (``service.recording``) does real work per step (posing the robot's
shapes, a clearance query, a few dozen rerun log calls: milliseconds). The service answers
the step first and hands the recording to this worker: one thread per session, fed by a
bounded queue, writing in step order. The recorder is given its *own* ``ServoTask`` (own
collision world), never the controller's, so its collision queries cannot interleave
with the controller's DCC queries on shared FCL objects.

A full queue drops steps (counted, logged once) rather than slowing the servo loop.
``pause()`` stops the writer at a consistent point (everything queued before it written
and flushed) so a live recording can be copied; ``close()`` writes what is queued, closes
the recorder and joins the thread.
"""

from __future__ import annotations

import contextlib
import queue
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from service.logs import log_event

_STOP = object()


class RecorderWorker:
    def __init__(self, recorder: Any, session_id: str, path: Path, maxsize: int = 4096) -> None:
        self.recorder = recorder
        self.session_id = session_id
        self.path = path
        self.dropped = 0
        self.failed: str | None = None
        self._q: queue.Queue[Any] = queue.Queue(maxsize)
        self._closed = False
        self._thread = threading.Thread(target=self._run, name=f"recorder-{session_id}", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------ producer side
    def _put(self, item: Any) -> None:
        if self._closed:
            return
        try:
            self._q.put_nowait(item)
        except queue.Full:
            self.dropped += 1
            if self.dropped == 1:
                log_event("recording.dropping", level="warning", session=self.session_id, reason="recorder queue full: steps are dropped from the recording")

    def log_step(self, step_index: int, t: float, q: Any, features: Any, result: Any) -> None:
        self._put(("step", (step_index, t, q, features, result)))

    def log_event(self, text: str, level: str = "info") -> None:
        self._put(("event", (text, level)))

    @contextlib.contextmanager
    def pause(self, timeout: float = 10.0) -> Iterator[bool]:
        """Hold the writer after everything queued so far is written and flushed; yields
        False if that did not happen within ``timeout`` (the copy may then be torn)."""
        reached, release = threading.Event(), threading.Event()
        if self._closed or not self._thread.is_alive():
            yield True
            return
        try:
            self._q.put(("pause", (reached, release)), timeout=timeout)
        except queue.Full:
            yield False
            return
        try:
            yield reached.wait(timeout)
        finally:
            release.set()

    def close(self, timeout: float = 30.0) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self._q.put(_STOP, timeout=timeout)
        except queue.Full:  # pragma: no cover - writer stuck
            log_event("recording.close_failed", level="warning", session=self.session_id, reason="recorder queue stuck")
            return
        self._thread.join(timeout)
        if self._thread.is_alive():  # pragma: no cover
            log_event("recording.close_failed", level="warning", session=self.session_id, reason=f"recorder did not finish within {timeout} s")

    # ------------------------------------------------------------ writer side
    def _run(self) -> None:
        rec = self.recorder
        while True:
            item = self._q.get()
            if item is _STOP:
                self._call(rec.close)
                return
            kind, args = item
            if kind == "pause":
                reached, release = args
                flush = getattr(rec, "flush", None)
                if callable(flush):
                    self._call(flush)
                reached.set()
                release.wait(30.0)
            elif self.failed is None:
                self._call(rec.log_step if kind == "step" else rec.log_event, *args)

    def _call(self, fn: Any, *args: Any) -> None:
        if self.failed is not None and fn is not getattr(self.recorder, "close", None):
            return
        try:
            fn(*args)
        except Exception as exc:  # noqa: BLE001 - a recording failure never reaches the servo loop
            if self.failed is None:
                self.failed = f"{type(exc).__name__}: {exc}"
                log_event("recording.failed", level="warning", session=self.session_id, reason=self.failed)
