"""Per-session admission of steps, the thread pools the routes run in, and ``run_step``: one admitted step.

In one service process a step is CPU-bound work, on the loop or in a thread (with
``--workers N`` it runs in a worker process, ``service.shards``, and the rules below
that concern threads do not apply; the first does). Left to FastAPI's one shared pool, 60 concurrent
steps of one session each took a pool slot and waited there on that session's lock, and
another session's steps queued behind them for seconds (until its watchdog halted it).
Two rules make that impossible:

- *one step per session in flight, none queued*: a step of a session that already has a
  step running is answered 409 at once, on the event loop, before it takes a thread;
- *separate, explicitly sized pools*: steps run in a pool of ``max_sessions`` threads, so
  every live session always finds a thread for its one admitted step; session creation
  (cell parsing, IK, building the collision world: the costly call) runs in a pool of
  ``CREATE_THREADS``; everything else in FastAPI's default pool, sized ``OTHER_THREADS``.

``run_step`` is the one way a step is run, for the REST route, its fast lane
(``service.step_lane``) and the stream (``service.stream``): admitted, then on the event
loop when ``SessionManager.try_step`` takes it (short, no roadmap, the session's lock free:
no thread hop), else in the step pool, or (``--workers N``) awaited from a worker process;
answered as the JSON bytes of the answer body.

The cost of one admitted step is bounded by the MPC settings' bounds (horizons, iteration
cap: ``service.schemas`` / ``planner.cell``), so a session's thread is freed in bounded time.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any

import anyio
import anyio.to_thread

from service.errors import SessionBusy
from service.schemas import StepRequest

CREATE_THREADS = 2
OTHER_THREADS = 16


class StepAdmission:
    """The sessions with a step in flight. Used only from the event loop's thread, so the
    check and the mark are one atomic step without a lock."""

    def __init__(self) -> None:
        self._busy: set[str] = set()

    @contextlib.contextmanager
    def one_at_a_time(self, sid: str) -> Iterator[None]:
        if sid in self._busy:
            raise SessionBusy(f"session {sid!r} is still busy with an earlier step; send one step at a time (wait for each answer)")
        self._busy.add(sid)
        try:
            yield
        finally:
            self._busy.discard(sid)

    def __len__(self) -> int:
        return len(self._busy)


class Pools:
    """The capacity limiters of the three pools (created inside the running event loop)."""

    def __init__(self, max_sessions: int) -> None:
        self.steps = anyio.CapacityLimiter(max_sessions)
        self.create = anyio.CapacityLimiter(CREATE_THREADS)
        anyio.to_thread.current_default_thread_limiter().total_tokens = OTHER_THREADS


def _step_json(manager: Any, sid: str, req: StepRequest) -> bytes:
    return manager.step_answer(sid, req).content  # type: ignore[no-any-return]


async def run_step(state: Any, sid: str, req: StepRequest) -> bytes:
    """One step of session ``sid``, admitted (``StepAdmission``), as the JSON bytes of its
    answer (``SessionManager.step_answer``; non-finite floats cannot occur there, they are
    null). ``state``: the app's state (``sessions``, ``admission``, ``pools``). A
    ``--workers N`` manager (``service.shards``) has ``step_json`` instead: the step is a call
    to a worker process, awaited on the loop. Raises the manager's ``DomainError``s and ``SessionBusy``."""
    manager = state.sessions
    with state.admission.one_at_a_time(sid):
        step_json = getattr(manager, "step_json", None)
        if step_json is not None:
            return await step_json(sid, req)
        out = manager.try_step_answer(sid, req)
        if out is not None:
            return out.content  # type: ignore[no-any-return]
        return await anyio.to_thread.run_sync(_step_json, manager, sid, req, limiter=state.pools.steps)
