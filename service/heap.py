"""The service process's start-up heap, kept out of the garbage collector's reach.

A started service holds about 200,000 objects (modules, FastAPI's routes, the cells,
roadmaps, numba's dispatchers). Python's full collection walks all of them whenever the
long-lived objects grow by a quarter, with the event loop (and every session's step)
stopped: 50-150 ms measured in a service process, two to four 30 Hz periods. Frozen after
the warm-up, they are never walked again; a full collection walks only what came later
(about 120 objects per session). Used by the HTTP process (``service.app``) and by each
``--workers`` process (``service.shards``).
"""

from __future__ import annotations

import gc


def freeze_heap() -> int:
    """Collect once, then freeze every object alive (``gc.freeze``); returns how many. Objects
    alive now are never collected (they live as long as the service anyway)."""
    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()


def thaw_heap() -> None:
    """Undo ``freeze_heap`` at shutdown, so an app served and stopped in a longer-lived process
    (the tests) can be collected."""
    gc.unfreeze()
