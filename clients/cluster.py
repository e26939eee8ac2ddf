"""The compute cluster for batch work (roadmap builds, campaigns): ``dask.distributed``.

``cluster(scheduler, workers)`` connects to an existing scheduler, or starts a local cluster
of this machine's cores (one process per worker, one thread each, on 127.0.0.1, no
dashboard), and yields a ``DaskMap``: the ``map``-like executor that ``build_roadmap`` and
``run_campaign`` take. The planner and the simulation never import Dask.

What a ``DaskMap`` relies on: the mapped function is pure (its answer depends on its input
alone, so Dask may run it again after losing a worker) and picklable; it is sent to every
worker once (``scatter(broadcast=True)``), the items one per task. Workers of an existing
cluster need the same servoplan version and the cell's files (its URDF) at the same paths.
"""

from __future__ import annotations

import logging
import os
import re
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

CONNECT_TIMEOUT_S = 10.0


class ClusterError(RuntimeError):
    """No cluster to run on: a malformed or unreachable scheduler address, or no workers."""


_ADDRESS = re.compile(r"^(?:(tcp|tls)://)?(\[[0-9a-fA-F:]+\]|[A-Za-z0-9._-]+):(\d{1,5})$")


def check_address(address: str) -> str:
    """``address`` as Dask takes it (``tcp://host:port``), or ClusterError saying what is wrong."""
    m = _ADDRESS.match(address.strip())
    if not m or not 0 < int(m.group(3)) < 65536:
        raise ClusterError(f"{address!r} is not a scheduler address: expected tcp://HOST:PORT (or tls://), port 1-65535")
    return f"{m.group(1) or 'tcp'}://{m.group(2)}:{m.group(3)}"


WARM_UP = ("planner.roadmap", "sim.campaign")
_NONE = object()


def _apply(fn: Callable[[Any], Any], item: Any) -> Any:
    return fn(item)


def _import(names: tuple[str, ...]) -> None:
    import importlib

    for name in names:
        importlib.import_module(name)


class DaskMap:
    """``mapper(fn, items)``: ``fn(item)`` for each item on the cluster's workers, yielded in
    the order of the items. Tasks whose worker dies are run again elsewhere by Dask."""

    def __init__(self, client: Any) -> None:
        self.client = client

    @property
    def workers(self) -> int:
        return len(self.client.scheduler_info(n_workers=-1)["workers"])

    def __call__(self, fn: Callable[[Any], Any], items: Iterable[Any]) -> Iterator[Any]:
        """A list or tuple goes to the scheduler in one message; any other iterable (a
        generator, say) item by item as it produces them, so the workers start on the
        first items while the caller still computes the later ones."""
        if isinstance(items, (list, tuple)):
            if not items:
                return iter(())
            return self._run(fn, items[0], lambda shared: self.client.map(_apply, [shared] * len(items), items, pure=True))
        return self._stream(fn, iter(items))

    def _stream(self, fn: Callable[[Any], Any], it: Iterator[Any]) -> Iterator[Any]:
        first = next(it, _NONE)
        if first is _NONE:
            return

        def submit(shared: Any) -> list[Any]:
            futures = [self.client.submit(_apply, shared, first, pure=True)]
            for item in it:
                futures.append(self.client.submit(_apply, shared, item, pure=True))
            return futures

        yield from self._run(fn, first, submit)

    def _run(self, fn: Callable[[Any], Any], first: Any, submit: Callable[[Any], list[Any]]) -> Iterator[Any]:
        from distributed.protocol.pickle import dumps

        try:  # distributed logs a task it cannot serialize and its futures never finish: fail here instead
            dumps(fn)
            dumps(first)
        except Exception as exc:
            raise TypeError(f"cannot send {type(fn).__name__} to the Dask workers: {exc}") from exc
        shared = self.client.scatter(fn, broadcast=True, hash=False)
        futures: list[Any] = []
        try:
            futures = submit(shared)
            for fut in futures:
                yield fut.result()
        finally:
            self.client.cancel([*futures, shared])


def _local_cluster(workers: int) -> Any:
    import dask

    import planner

    # the workers import this very checkout, whatever the installed package points at
    root = str(Path(planner.__file__).resolve().parent.parent)
    path = os.pathsep.join([root, *[p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]])
    # the workers' statistical profiler samples the task thread's stack every 10 ms: CPU the
    # certification needs on a 2-core machine (the nannies pass this config to their workers)
    with dask.config.set({"distributed.worker.profile.enabled": False}):
        return _start_local(workers, path)


def _start_local(workers: int, path: str) -> Any:
    from dask.distributed import LocalCluster

    return LocalCluster(
        n_workers=workers,
        threads_per_worker=1,
        processes=True,
        host="127.0.0.1",
        dashboard_address=None,
        silence_logs=logging.ERROR,
        env={"PYTHONPATH": path, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"},
    )


@contextmanager
def cluster(scheduler: str | None = None, workers: int | None = None, timeout_s: float = CONNECT_TIMEOUT_S) -> Iterator[DaskMap]:
    """A ``DaskMap`` on the scheduler at ``scheduler`` (``tcp://host:port``; ``timeout_s`` to
    connect and find a worker), or on a local cluster of ``workers`` processes (default: one
    per core) started here and stopped after."""
    from dask.distributed import Client

    if scheduler is not None:
        scheduler = check_address(scheduler)
        try:
            client = Client(scheduler, timeout=timeout_s, set_as_default=False)
        except (OSError, TimeoutError, ValueError, TypeError) as exc:
            raise ClusterError(f"cannot reach the Dask scheduler at {scheduler!r}: {exc}") from None
        try:
            try:
                client.wait_for_workers(1, timeout=timeout_s)
            except (TimeoutError, OSError) as exc:
                raise ClusterError(f"the Dask scheduler at {scheduler!r} has no workers ({exc})") from None
            client.run(_import, WARM_UP)
            yield DaskMap(client)
        finally:
            client.close()
        return
    n = int(workers or os.cpu_count() or 1)
    if n < 1:
        raise ClusterError("a local cluster needs at least 1 worker")
    local = _local_cluster(n)
    try:
        client = Client(local, set_as_default=False)
        try:
            client.wait_for_workers(n, timeout=60)
            client.run(_import, WARM_UP)
            yield DaskMap(client)
        finally:
            client.close()
    finally:
        local.close()
