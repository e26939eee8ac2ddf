"""Batch work on dask.distributed: same seed, same results as in one process, also when a
worker dies mid-run. One real local cluster (2 worker processes on 127.0.0.1) for the module."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from clients.cluster import ClusterError, DaskMap, cluster
from planner.cell import Cell
from planner.roadmap import ARRAYS, _checksum, build_roadmap
from sim.campaign import run_campaign

CAMPAIGN = dict(episodes=4, seed=5, controllers=["mpc", "ibvs"], max_steps=60)
WALL_CLOCK = ("ms_per_step",)  # the only fields that measure the machine, not the episode


@pytest.fixture(scope="module")
def dask_map() -> Iterator[DaskMap]:
    with cluster(workers=2) as m:
        yield m


@pytest.fixture(scope="module")
def serial_campaign(experiment_cell: Cell) -> list[dict[str, Any]]:
    return _campaign(experiment_cell, None)


def _campaign(cell: Cell, executor: Any, progress: Any = None) -> list[dict[str, Any]]:
    c = CAMPAIGN
    out = run_campaign(cell, c["episodes"], c["seed"], c["controllers"], None, None, executor=executor, max_steps=c["max_steps"], progress=progress)
    return [{k: v for k, v in row.items() if k not in WALL_CLOCK} for row in out["rows"]]


def _checksum_of(rm: Any) -> str:
    return _checksum({n: getattr(rm, n) for n in ARRAYS})


def test_cluster_is_local_and_sized(dask_map: DaskMap) -> None:
    assert dask_map.workers == 2
    info = dask_map.client.scheduler_info(n_workers=-1)
    assert info["address"].startswith("tcp://127.0.0.1:")
    assert all(addr.startswith("tcp://127.0.0.1:") for addr in info["workers"])
    pids = dask_map.client.run(os.getpid)
    assert len(set(pids.values())) == 2 and os.getpid() not in pids.values(), "one process per worker"
    assert list(dask_map(abs, [-3, 2, -1])) == [3, 2, 1], "results in the order of the items"


def test_a_generator_is_submitted_as_it_yields(dask_map: DaskMap) -> None:
    """Items from a generator go to the workers one by one, the results in their order; an
    empty generator gives nothing."""
    made: list[int] = []

    def items() -> Iterator[int]:
        for x in range(-6, 6):
            made.append(x)
            yield x

    results = dask_map(abs, items())
    assert made == [], "nothing is drawn before the results are asked for"
    assert list(results) == [abs(x) for x in range(-6, 6)]
    assert made == list(range(-6, 6))
    assert list(dask_map(abs, iter(()))) == []


def test_a_task_that_cannot_be_sent_is_an_error_not_a_hang(dask_map: DaskMap) -> None:
    """distributed logs an unserializable task and its futures never finish; the map refuses it at once."""
    import threading

    lock = threading.Lock()
    with pytest.raises(TypeError, match="cannot send .* to the Dask workers"):
        list(dask_map(lambda x, lock=lock: x, [1, 2]))


def test_roadmap_on_dask_equals_serial(dask_map: DaskMap, experiment_cell: Cell) -> None:
    serial = build_roadmap(experiment_cell, milestones=120, seed=4)
    phases: set[str] = set()
    on_dask = build_roadmap(experiment_cell, milestones=120, seed=4, executor=dask_map, progress=lambda phase, done, total: phases.add(phase))
    assert phases == {"milestones", "edges"}
    assert _checksum_of(on_dask) == _checksum_of(serial)
    for key in ("motions_checked", "motions_certified", "distance_queries", "validity_checks"):
        assert on_dask.meta[key] == serial.meta[key], key
    other = build_roadmap(experiment_cell, milestones=120, seed=5, executor=dask_map)
    assert _checksum_of(other) != _checksum_of(serial), "the seed matters"


def test_campaign_on_dask_equals_serial(dask_map: DaskMap, experiment_cell: Cell, serial_campaign: list[dict[str, Any]]) -> None:
    on_dask = _campaign(experiment_cell, dask_map)
    assert [(r["episode"], r["controller"]) for r in on_dask] == [(e, c) for e in range(4) for c in CAMPAIGN["controllers"]]
    for a, b in zip(on_dask, serial_campaign):
        assert a == b, f"episode {a['episode']} {a['controller']} differs on Dask"
    assert len({r["final_error_px"] for r in on_dask}) == len(on_dask), "distinct episodes, not one repeated"


def test_killed_worker_loses_no_episode(dask_map: DaskMap, experiment_cell: Cell, serial_campaign: list[dict[str, Any]]) -> None:
    client = dask_map.client
    killed: list[tuple[int, list[str]]] = []

    def kill_a_busy_worker(done: int, total: int) -> None:
        if killed:
            return
        busy = {addr: keys for addr, keys in client.processing().items() if keys}
        if not busy:
            return
        addr, keys = next(iter(busy.items()))
        pid = client.run(os.getpid, workers=[addr])[addr]
        os.kill(pid, signal.SIGKILL)
        killed.append((pid, list(keys)))

    on_dask = _campaign(experiment_cell, dask_map, progress=kill_a_busy_worker)
    assert killed, "no worker was busy after the first episode: nothing was killed mid-run"
    assert len(on_dask) == len(serial_campaign)
    for a, b in zip(on_dask, serial_campaign):
        assert a == b, f"episode {a['episode']} {a['controller']} lost or changed after a worker died"
    client.wait_for_workers(2, timeout=60)  # the nanny restarts it
    assert killed[0][0] not in client.run(os.getpid).values()


@pytest.mark.parametrize("address", ["foo", "", "127.0.0.1", "tcp://127.0.0.1:99999", "inproc://x", "tcp://host:1/path"])
def test_malformed_scheduler_address_is_refused_before_connecting(address: str) -> None:
    with pytest.raises(ClusterError, match="not a scheduler address: expected tcp://HOST:PORT"):
        with cluster(scheduler=address):
            pass


def test_unreachable_scheduler_is_a_clear_error() -> None:
    with pytest.raises(ClusterError, match="cannot reach the Dask scheduler at 'tcp://127.0.0.1:9'"):
        with cluster(scheduler="tcp://127.0.0.1:9", timeout_s=2.0):
            pass


def test_cli_roadmap_build_on_an_existing_scheduler(dask_map: DaskMap, experiment_cell: Cell, tmp_path: Path) -> None:
    exe = Path(sys.executable).parent / "servoplan"
    address = dask_map.client.scheduler_info()["address"]
    out = tmp_path / "rm.npz"
    r = subprocess.run([str(exe), "roadmap", "build", "paper-experiment", "--out", str(out), "--milestones", "60", "--seed", "2", "--scheduler", address],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert f"dask: 2 workers at {address}" in r.stderr and "edges" in r.stderr
    from planner.roadmap import Roadmap

    assert _checksum_of(Roadmap.load(out, experiment_cell)) == _checksum_of(build_roadmap(experiment_cell, milestones=60, seed=2))
    bad = subprocess.run([str(exe), "roadmap", "build", "paper-experiment", "--out", str(tmp_path / "x.npz"), "--scheduler", "tcp://127.0.0.1:9"],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "--scheduler" in bad.stderr and "Traceback" not in bad.stderr
    assert not (tmp_path / "x.npz").exists()
