"""The service's optional parts stay optional.

The service never needs OMPL (roadmaps are built by the CLI, the service only loads them)
or matplotlib (figures are the simulation's). Importing ``service.app``, creating an app,
and creating and stepping a session must not import them. (trimesh is no longer optional:
the URDF reader is yourdfpy, which imports it; importing ``service.app`` still must not.) rerun is loaded when a session records, and when it is missing the
service still runs: it records nothing and says so.

Each check runs in a fresh interpreter, so what this test process has imported does not
count.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OPTIONAL = ("ompl", "matplotlib")
NOT_AT_IMPORT = ("ompl", "matplotlib", "trimesh")

# Creates an app without a roadmap and without recording, creates a session on the bundled
# cell and steps it with the plant's measurement; prints the optional modules imported.
_SESSION = r"""
import json, sys
from pathlib import Path
import tempfile

import service.app
from service.app import create_app
from service.settings import Settings
from fastapi.testclient import TestClient

after_import = sorted({m.split(".")[0] for m in sys.modules} & set(OPTIONAL))
import os
roadmaps = Path(os.environ.get("ROADMAPS") or tempfile.mkdtemp())
app = create_app(Settings().with_(roadmaps_dir=roadmaps, recordings_dir=None), recorder_factory=None)
with TestClient(app, base_url="http://127.0.0.1") as c:  # the app answers loopback only without a token
    body = {"cell": "paper-experiment"}
    if os.environ.get("ROADMAPS"):
        body["roadmap"] = "exp30"
    r = c.post("/v1/sessions", json=body)
    assert r.status_code == 201, r.text
    sid = r.json()["id"]
    q = c.get(f"/v1/sessions/{sid}").json()["q0"]
    from controller.task import ServoTask
    from planner.cell import load_cell
    task = ServoTask.from_cell(load_cell("paper-experiment"))
    import numpy as np
    f = task.model.evaluate_batch(np.asarray([q]))
    features = f.uv[0].tolist()
    statuses = []
    t = 0.0
    for _ in range(3):
        a = c.post(f"/v1/sessions/{sid}/step", json={"q": q, "features": features, "t": t})
        assert a.status_code == 200, a.text
        statuses.append(a.json()["status"])
        t += 0.1
    c.delete(f"/v1/sessions/{sid}")
print(json.dumps({"after_import": after_import,
                  "after_steps": sorted({m.split(".")[0] for m in sys.modules} & set(OPTIONAL)),
                  "statuses": statuses}))
"""

# The same without rerun installed (an import hook refuses it), recording requested.
_NO_RERUN = r"""
import importlib.abc, json, sys, tempfile
from pathlib import Path

class NoRerun(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        if name.split(".")[0] in ("rerun", "rerun_bindings"):
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
        return None

sys.meta_path.insert(0, NoRerun())
from fastapi.testclient import TestClient
from service.app import create_app
from service.settings import Settings

tmp = Path(tempfile.mkdtemp())
app = create_app(Settings().with_(roadmaps_dir=tmp / "roadmaps", recordings_dir=tmp / "recordings"))
with TestClient(app, base_url="http://127.0.0.1") as c:  # the app answers loopback only without a token
    r = c.post("/v1/sessions", json={"cell": "paper-experiment"})
    assert r.status_code == 201, r.text
    sid = r.json()["id"]
    state = c.get(f"/v1/sessions/{sid}").json()
    rec = c.get(f"/v1/sessions/{sid}/recording")
    print(json.dumps({"recording": state["recording"], "status": rec.status_code, "message": rec.json().get("message", ""),
                      "rerun": any(m.split(".")[0] == "rerun" for m in sys.modules)}))
"""


def _run(code: str, **extra_env: str) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith("SERVOPLAN_")} | extra_env
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    out = subprocess.run([sys.executable, "-c", f"OPTIONAL = {OPTIONAL!r}\n" + code], cwd=ROOT, env=env, capture_output=True, text=True, timeout=180)
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_service_import_time_modules() -> None:
    """``python -X importtime -c "import service.app"`` lists none of the optional packages."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("SERVOPLAN_")}
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    out = subprocess.run([sys.executable, "-X", "importtime", "-c", "import service.app"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    imported = {line.rsplit("|", 1)[-1].strip().split(".")[0] for line in out.stderr.splitlines() if line.startswith("import time:")}
    assert "fastapi" in imported  # the listing is real
    assert not imported & set(NOT_AT_IMPORT), sorted(imported & set(NOT_AT_IMPORT))


def test_service_session_without_optional_packages() -> None:
    got = _run(_SESSION)
    assert got["after_import"] == [] and got["after_steps"] == [], got
    assert got["statuses"][0] == "moving", got  # a real step was served


def test_service_session_with_a_roadmap_without_optional_packages(tmp_path: Path) -> None:
    """A roadmap built here (with OMPL, in this process) is loaded and used by a service
    in a fresh process that never imports OMPL: loading and querying need only numpy."""
    from planner.cell import load_cell
    from planner.roadmap import build_roadmap

    build_roadmap(load_cell("paper-experiment"), milestones=30, seed=1).save(tmp_path / "exp30.npz")
    got = _run(_SESSION, ROADMAPS=str(tmp_path))
    assert got["after_import"] == [] and got["after_steps"] == [], got
    assert got["statuses"][0] == "moving", got


def test_service_runs_without_rerun() -> None:
    """rerun missing: sessions are created and served; their recording is reported disabled."""
    got = _run(_NO_RERUN)
    assert got["rerun"] is False
    assert got["recording"] is False
    assert got["status"] == 404 and "recording" in got["message"], got
