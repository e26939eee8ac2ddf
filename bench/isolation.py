"""Section isolation: every bench section starts from the state the run started in.

A section must measure the same alone or after the others. What one section can leave
behind for the next: threads still running, child processes (a service, a pool of cell
controllers, a fresh build), garbage-collector state (disabled, frozen, other
thresholds) and large objects in the shared cache. The runner takes a ``Snapshot`` of
threads and child processes before the first section; after each section it

1. waits up to ``settle_s`` for the section's threads and child processes to end, then
   kills the child processes that are still there (threads cannot be killed: they stay,
   and every later section sees them at its start);
2. resets the garbage collector: ``gc.unfreeze()``, the run's thresholds, ``gc.enable()``,
   ``gc.collect()``;

and records, per section, what it left behind and what was there at its start. Anything
is a leak; the runner turns it into figures with ``met=False`` and a non-zero exit code.
"""

from __future__ import annotations

import gc
import multiprocessing
import os
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path


def _thread_key(t: threading.Thread) -> tuple[int | None, str]:
    return (t.ident, t.name)


def child_pids(pid: int | None = None) -> set[int]:
    """Live (not zombie) descendants of ``pid`` (default: this process), from /proc."""
    pid = os.getpid() if pid is None else pid
    parents: dict[int, list[int]] = {}
    proc = Path("/proc")
    if not proc.is_dir():  # pragma: no cover - not Linux
        try:
            import psutil

            return {c.pid for c in psutil.Process(pid).children(recursive=True) if c.status() != psutil.STATUS_ZOMBIE}
        except Exception:  # noqa: BLE001
            return set()
    for entry in proc.iterdir():
        if not entry.name.isdigit():
            continue
        try:
            rest = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        if rest[0] == "Z":
            continue
        parents.setdefault(int(rest[1]), []).append(int(entry.name))
    out: set[int] = set()
    todo = [pid]
    while todo:
        for c in parents.get(todo.pop(), []):
            if c not in out:
                out.add(c)
                todo.append(c)
    return out


def _exempt_pids() -> set[int]:
    """Children that live as long as the run by design: multiprocessing's resource tracker
    (started by the first spawn-context pool, shared by all later ones)."""
    out: set[int] = set()
    try:
        from multiprocessing import resource_tracker

        pid = getattr(resource_tracker._resource_tracker, "_pid", None)  # noqa: SLF001
        if pid:
            out.add(int(pid))
    except Exception:  # noqa: BLE001 - nothing to exempt
        pass
    return out


def _describe_pid(pid: int) -> str:
    try:
        cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace").strip()
    except OSError:
        cmd = "?"
    return f"pid {pid} ({cmd[:80]})"


@dataclass
class Snapshot:
    """Threads and child processes alive at one moment."""

    threads: dict[tuple[int | None, str], threading.Thread] = field(default_factory=dict)
    children: set[int] = field(default_factory=set)

    @classmethod
    def take(cls) -> Snapshot:
        return cls({_thread_key(t): t for t in threading.enumerate() if t.is_alive()}, child_pids() - _exempt_pids())

    def extra_over(self, base: Snapshot) -> tuple[list[threading.Thread], list[int]]:
        """Threads and children here that ``base`` did not have."""
        threads = [t for k, t in self.threads.items() if k not in base.threads and t.is_alive()]
        return threads, sorted(self.children - base.children)


@dataclass
class Leftovers:
    """What a section left behind (after waiting), and whether it was cleaned up."""

    threads: list[str] = field(default_factory=list)
    children: list[str] = field(default_factory=list)
    killed: list[int] = field(default_factory=list)

    def __bool__(self) -> bool:
        return bool(self.threads or self.children)

    def as_json(self) -> dict[str, list]:
        return {"threads": self.threads, "children": self.children, "killed": self.killed}


def settle(base: Snapshot, settle_s: float = 10.0) -> Leftovers:
    """Wait up to ``settle_s`` for threads and children beyond ``base`` to end; kill the
    children still alive (SIGTERM, then SIGKILL). Returns what was still there."""
    deadline = time.monotonic() + settle_s
    while True:
        threads, children = Snapshot.take().extra_over(base)
        if not threads and not children:
            return Leftovers()
        if time.monotonic() >= deadline:
            break
        for t in threads:
            t.join(timeout=0.05)
        multiprocessing.active_children()  # reaps finished multiprocessing children
        time.sleep(0.05)
    left = Leftovers([f"{t.name} (daemon={t.daemon})" for t in threads], [_describe_pid(p) for p in children])
    for sig in (signal.SIGTERM, signal.SIGKILL):
        alive = [p for p in children if p in child_pids()]
        for p in alive:
            try:
                os.kill(p, sig)
            except ProcessLookupError:
                pass
        end = time.monotonic() + 3.0
        while any(p in child_pids() for p in alive) and time.monotonic() < end:
            _reap(alive)
            time.sleep(0.05)
        left.killed = sorted(set(left.killed) | set(alive))
    _reap(children)
    return left


def _reap(pids: list[int]) -> None:
    """Collect the exit status of those of ``pids`` that are our own dead children."""
    multiprocessing.active_children()
    for p in pids:
        try:
            os.waitpid(p, os.WNOHANG)
        except ChildProcessError:
            pass


@dataclass
class GcState:
    """The garbage collector's state at the start of the run, restored before every section."""

    enabled: bool
    threshold: tuple[int, ...]

    @classmethod
    def take(cls) -> GcState:
        return cls(gc.isenabled(), gc.get_threshold())

    def restore(self) -> dict[str, object]:
        """Unfreeze, restore thresholds and enabled state, collect; returns what was changed."""
        changed: dict[str, object] = {}
        frozen = gc.get_freeze_count()
        if frozen:
            changed["frozen"] = frozen
            gc.unfreeze()
        if gc.get_threshold() != self.threshold:
            changed["threshold"] = list(gc.get_threshold())
            gc.set_threshold(*self.threshold)
        if gc.isenabled() != self.enabled:
            changed["enabled"] = gc.isenabled()
            (gc.enable if self.enabled else gc.disable)()
        gc.collect()
        return changed
