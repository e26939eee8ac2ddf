"""GET /v1/sessions/{id}/recording/live against a real uvicorn: the bytes streamed while a
session steps are exactly the finished recording; resuming by offset; clear refusals.
And the session ids of a named replica."""

from __future__ import annotations

import threading
from pathlib import Path

import httpx
import numpy as np
import pytest

from clients.follow import LiveRecording
from planner.cell import load_cell
from service.ids import SESSION_ID_RE, new_session_id, replica_of
from service.settings import Settings, SettingsError
from sim.plant import Plant
from tests.serving import running


def _step(http: httpx.Client, sid: str, plant: Plant, n: int) -> None:
    for _ in range(n):
        q, f, t = plant.measure()
        r = http.post(f"/v1/sessions/{sid}/step", json={"q": q.tolist(), "features": [x.tolist() if np.all(np.isfinite(x)) else None for x in f], "t": t})
        assert r.status_code == 200, r.text
        plant.apply(r.json()["qdot"])


def test_live_stream_is_the_finished_recording_byte_for_byte(tmp_path: Path) -> None:
    settings = Settings(recordings_dir=tmp_path / "rec", replica="r7")
    with running(settings, recorder_factory="default") as url, httpx.Client(base_url=url, timeout=30) as http:
        sid = http.post("/v1/sessions", json={"cell": "paper-experiment"}).json()["id"]
        assert replica_of(sid) == "r7"
        live = LiveRecording(url, sid)
        live.open()
        got = bytearray()
        copier = threading.Thread(target=live.copy_to, args=(got.extend,), daemon=True)
        copier.start()
        plant = Plant.from_cell(load_cell("paper-experiment"))
        _step(http, sid, plant, 8)
        assert copier.is_alive(), "the stream ended while the session was active"
        assert http.delete(f"/v1/sessions/{sid}").status_code == 200
        copier.join(60)
        assert not copier.is_alive(), "the stream did not end after the session did"
        finished = (settings.recordings_dir / f"{sid}.rrd").read_bytes()
        assert bytes(got) == finished
        assert finished[-12:-4] == b"RRF2FOOT"

        r = http.get(f"/v1/sessions/{sid}/recording/live", params={"offset": 1000})  # an ended session: the rest of its file
        assert r.status_code == 200 and r.content == finished[1000:]
        r = http.get(f"/v1/sessions/{sid}/recording/live", params={"offset": len(finished) + 1})
        assert r.status_code == 422 and "offset" in r.json()["message"]
        live.close()


def test_live_stream_refusals(tmp_path: Path) -> None:
    with running(Settings(recordings_dir=tmp_path / "rec"), recorder_factory="default") as url:
        for sid in ("0123456789abcdef", "r1-0123456789abcdef", "..%2F..%2Fetc%2Fpasswd", "x" * 200):
            r = httpx.get(f"{url}/v1/sessions/{sid}/recording/live", timeout=10)
            assert r.status_code == 404 and r.json()["error"] in ("not_found",), (sid, r.text)
        r = httpx.get(f"{url}/v1/sessions/0123456789abcdef/recording/live", params={"offset": -1}, timeout=10)
        assert r.status_code == 422 and "offset" in r.json()["message"]
    with running(Settings(), recorder_factory=None) as url:
        sid = httpx.post(url + "/v1/sessions", json={"cell": "paper-experiment"}, timeout=30).json()["id"]
        r = httpx.get(f"{url}/v1/sessions/{sid}/recording/live", timeout=10)
        assert r.status_code == 404 and "--recordings" in r.json()["message"]
    with running(Settings(token="s3cret-token-for-the-test"), recorder_factory=None) as url:
        assert httpx.get(f"{url}/v1/sessions/0123456789abcdef/recording/live", timeout=10).status_code == 401


def test_replica_ids() -> None:
    for replica in (None, "r1", "eu2", "a" * 16):
        sid = new_session_id(replica)
        assert SESSION_ID_RE.fullmatch(sid) and replica_of(sid) == replica
    assert Settings.from_env({"SERVOPLAN_REPLICA": "r2"}).replica == "r2"
    for bad in ("R1", "r-1", "1r", "a" * 17, "r 1", "r1/"):
        with pytest.raises(SettingsError, match="replica"):
            Settings(replica=bad)
    with pytest.raises(ValueError):
        replica_of("r1-xyz")
