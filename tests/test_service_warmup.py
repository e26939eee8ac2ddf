"""The service warms the step up before it serves: a fresh process's first session loads no compiled function on its steps.

It also freezes its start-up heap, so that Python's full collection does not stop the
event loop for 80-150 ms (checked in the same fresh interpreter).

Numba reads a jitted function's machine code from its cache and links it on the function's
first call in a process: 30-100 ms, more than a 30 Hz period, so without a warm-up the
first step a fresh service answers is late (bench ``load``: one session at 30 Hz missed its
deadline on step 0). Each check runs in a fresh interpreter (numba's functions are loaded
once per process, and this test process has loaded them long ago) and counts the compiled
signatures of every numba dispatcher of ``planner`` and ``controller``: after start-up and
the session's create, stepping it must not add one.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

_CHILD = r"""
import gc, json, sys
import numpy as np
from numba.core.dispatcher import Dispatcher

def compiled() -> int:
    total = 0
    for name, mod in list(sys.modules.items()):
        if mod is None or not name.startswith(("planner.", "controller.")):
            continue
        for value in list(vars(mod).values()):
            if isinstance(value, Dispatcher):
                total += len(value.signatures)
    return total

from clients.client import ServoClient
from controller.task import ServoTask
from planner.cell import load_cell
from tests.serving import running

cell = load_cell("paper-experiment")
task = ServoTask.from_cell(cell)
with running() as url, ServoClient(url) as client:
    at_start = compiled()
    frozen, unfrozen = gc.get_freeze_count(), len(gc.get_objects())
    sid = client.create_session(cell.name)
    state = client.state(sid)
    created = compiled()  # a create may load more (IK): it is not on a controller's clock
    q = np.asarray(cell.q0, dtype=float)
    answers = []
    with client.stream(sid) as stream:
        for k in range(3):
            uv = task.camera.project(task.model.points_in_camera(q))
            a = stream.step(q, uv, k * state["dt"])
            answers.append(a["status"])
            q = q + state["dt"] * np.asarray(a["qdot"], dtype=float)
    after = compiled()
print(json.dumps({"at_start": at_start, "created": created, "after_steps": after, "answers": answers, "frozen": frozen, "unfrozen": unfrozen}))
"""


def _run() -> dict:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    r = subprocess.run([sys.executable, "-c", _CHILD], cwd=ROOT, env=env, capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


def test_first_session_loads_no_compiled_function_on_its_steps() -> None:
    got = _run()
    assert got["answers"] == ["moving"] * 3, got
    assert got["at_start"] > 0, "the warm-up loaded none of the step's compiled functions"
    assert got["after_steps"] == got["created"], f"the first session's steps loaded {got['after_steps'] - got['created']} compiled functions: the service was not warm"


def test_the_start_up_heap_is_out_of_the_collectors_reach() -> None:
    """After start-up the service froze its heap (``service.heap.freeze_heap``): a full
    collection walks only what came after (a session's few objects), not the ~200,000 of
    start-up, which took 80-150 ms with the event loop stopped."""
    got = _run()
    assert got["frozen"] > 50_000, got
    assert got["unfrozen"] < got["frozen"] / 10, got
