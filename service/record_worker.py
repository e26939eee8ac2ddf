"""Recording off the step's critical path: a bounded queue per session, drained in batches.

A ``SessionRecorder`` (``service.recording``) does real work per step (posing the robot's
shapes, a clearance query, rerun encoding). The step only appends its row to this worker's
queue (a deque append under a lock, no wake-up) and answers. The worker's thread sleeps
``period_s`` (0.25 s), then takes everything queued and writes it in step order: runs of
consecutive steps as one ``log_steps`` batch (one ``rr.send_columns`` per entity), events in
between as they came, then flushes the file. So the recorder competes with the steps for the
interpreter a few milliseconds every ``period_s`` instead of after every step.

Guarantees:

- **clean shutdown loses nothing**: ``close()`` (session deleted, halted, service shutdown)
  wakes the writer, which writes every queued row, closes the recorder (rerun's footer)
  and ends; ``close`` joins it;
- **a crash loses at most ``period_s`` plus one batch's write and flush** (< 0.5 s): the
  writer wakes every ``period_s`` counted from its last wake (not from the end of its last
  write), writes what is queued and flushes it to the file;
- **overflow never blocks a step**: the queue holds ``maxsize`` rows (4096: over 16 s of
  steps at 250 Hz); a step that finds it full is not recorded (the newest row is dropped,
  what is queued stays, so the file has no holes before the drop), counted in ``dropped``
  (the session's state ``recording_dropped`` and the metric
  ``servoplan_recording_dropped_steps_total``) and logged once per session.

The recorder is given its *own* ``ServoTask`` (own collision world), never the controller's,
so its collision queries cannot interleave with the controller's DCC queries on shared FCL
objects. ``pause()`` holds the writer at a consistent point (everything queued before it
written and flushed) so a live recording can be copied.
"""

from __future__ import annotations

import collections
import contextlib
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from service.logs import log_event

PERIOD_S = 0.25  # the writer's sleep between batches; with the write, under the 0.5 s crash bound
MAXSIZE = 4096  # rows queued per session before steps are dropped from the recording

_STOP = ("stop", None)


def _takes_features_t(recorder: Any) -> bool:
    """Whether ``recorder.log_step`` takes the sixth row element, ``features_t`` (a parameter
    of that name, a sixth positional one, or ``*args``)."""
    import inspect

    try:
        params = list(inspect.signature(recorder.log_step).parameters.values())
    except (AttributeError, TypeError, ValueError):
        return True
    if any(p.kind is inspect.Parameter.VAR_POSITIONAL or p.name == "features_t" for p in params):
        return True
    return len([p for p in params if p.kind in (inspect.Parameter.POSITIONAL_ONLY, inspect.Parameter.POSITIONAL_OR_KEYWORD)]) >= 6


class RecorderWorker:
    def __init__(self, recorder: Any, session_id: str, path: Path, maxsize: int = MAXSIZE, period_s: float = PERIOD_S,
                 on_drop: Callable[[], None] | None = None) -> None:
        self.recorder = recorder
        self._with_features_t = _takes_features_t(recorder)  # a recorder written before rows had the capture time gets rows of five
        self.session_id = session_id
        self.path = path
        self.maxsize = int(maxsize)
        self.period_s = float(period_s)
        self.dropped = 0
        self.written = 0
        self.failed: str | None = None
        self._on_drop = on_drop
        self._items: collections.deque[tuple[str, Any]] = collections.deque()
        self._steps_queued = 0
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._closed = False
        self._thread = threading.Thread(target=self._run, name=f"recorder-{session_id}", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------ producer side
    def log_step(self, step_index: int, t: float, q: Any, features: Any, result: Any, features_t: float | None = None) -> bool:
        """Queue one step's row; False (and counted) when the queue is full or closed."""
        with self._lock:
            if self._closed:
                return False
            if self._steps_queued >= self.maxsize:
                self.dropped += 1
                first = self.dropped == 1
            else:
                self._items.append(("step", (step_index, t, q, features, result, features_t)))
                self._steps_queued += 1
                return True
        if self._on_drop is not None:
            self._on_drop()
        if first:
            log_event("recording.dropping", level="warning", session=self.session_id,
                      reason=f"recorder queue full ({self.maxsize} steps): steps are dropped from the recording until it drains")
        return False

    def log_event(self, text: str, level: str = "info") -> None:
        self._control(("event", (text, level)), wake=False)

    def _control(self, item: tuple[str, Any], wake: bool = True) -> bool:
        with self._lock:
            if self._closed:
                return False
            self._items.append(item)
        if wake:
            self._wake.set()
        return True

    @contextlib.contextmanager
    def pause(self, timeout: float = 10.0) -> Iterator[bool]:
        """Hold the writer after everything queued so far is written and flushed; yields
        False if that did not happen within ``timeout`` (the copy may then be torn)."""
        reached, release = threading.Event(), threading.Event()
        if not self._thread.is_alive() or not self._control(("pause", (reached, release))):
            yield True
            return
        try:
            yield reached.wait(timeout)
        finally:
            release.set()

    def close(self, timeout: float = 30.0) -> None:
        """Write every queued row, finish the file and end the writer (joined, up to ``timeout``)."""
        with self._lock:
            if self._closed:
                return
            self._items.append(_STOP)
            self._closed = True
        self._wake.set()
        self._thread.join(timeout)
        if self._thread.is_alive():  # pragma: no cover - writer stuck in rerun
            log_event("recording.close_failed", level="warning", session=self.session_id, reason=f"recorder did not finish within {timeout} s")

    # ------------------------------------------------------------ writer side
    def _take(self) -> list[tuple[str, Any]]:
        with self._lock:
            items = list(self._items)
            self._items.clear()
            self._steps_queued = 0
        return items

    def _run(self) -> None:
        rec = self.recorder
        due = time.monotonic() + self.period_s
        while True:
            self._wake.wait(max(0.0, due - time.monotonic()))  # every period_s from the last wake, whatever the write took
            self._wake.clear()
            due = time.monotonic() + self.period_s
            items = self._take()
            batch: list[tuple[Any, ...]] = []
            wrote = False
            for kind, args in items:
                if kind == "step":
                    batch.append(args)
                    continue
                wrote |= self._write(batch)
                batch = []
                if kind == "event":
                    self._call(rec.log_event, *args)
                    wrote = True
                elif kind == "pause":
                    reached, release = args
                    self._flush()
                    wrote = False
                    reached.set()
                    release.wait(30.0)
                else:  # stop
                    self._call(rec.close)
                    return
            if self._write(batch) or wrote:
                self._flush()

    def _write(self, batch: list[tuple[Any, ...]]) -> bool:
        if not batch:
            return False
        if not self._with_features_t:
            batch = [row[:5] for row in batch]
        many = getattr(self.recorder, "log_steps", None)
        if callable(many):
            self._call(many, batch)
        else:
            for row in batch:
                self._call(self.recorder.log_step, *row)
        self.written += len(batch)
        return True

    def _flush(self) -> None:
        flush = getattr(self.recorder, "flush", None)
        if callable(flush):
            self._call(flush)

    def _call(self, fn: Any, *args: Any) -> None:
        if self.failed is not None and fn != getattr(self.recorder, "close", None):
            return
        try:
            fn(*args)
        except Exception as exc:  # noqa: BLE001 - a recording failure never reaches the servo loop
            if self.failed is None:
                self.failed = f"{type(exc).__name__}: {exc}"
                log_event("recording.failed", level="warning", session=self.session_id, reason=self.failed)
