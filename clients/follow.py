"""Follow a running session's recording (``servoplan replay --follow URL SESSION_ID``).

``LiveRecording`` reads the service's ``GET /v1/sessions/{id}/recording/live`` (the
``.rrd`` as it is written, see ``service.live``) and hands the bytes to a sink, here the
stdin of ``rerun -`` (native or ``--serve-web``), so the viewer shows the session while it
runs. A dropped connection is resumed from the byte reached (``offset``); the copy ends
when the service ends the answer, i.e. when the session is no longer active.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import httpx

from clients.client import ServiceError

MAX_RESUMES = 5  # consecutive reconnections that bring no new byte before giving up


class LiveRecording:
    def __init__(self, base_url: str, session_id: str, token: str | None = None, read_timeout: float = 30.0) -> None:
        headers = {"User-Agent": "servoplan-follow"}
        if token:
            headers["Authorization"] = f"Bearer {token}"
        self.base_url = base_url.rstrip("/")
        self.session_id = session_id
        self.received = 0
        self._http = httpx.Client(base_url=self.base_url, headers=headers, timeout=httpx.Timeout(10.0, read=read_timeout))
        self._response: httpx.Response | None = None
        self._stop = threading.Event()

    def _connect(self) -> httpx.Response:
        path = f"/v1/sessions/{self.session_id}/recording/live"
        try:
            r = self._http.send(self._http.build_request("GET", path, params={"offset": self.received}), stream=True)
        except httpx.HTTPError as exc:
            raise ServiceError(0, f"cannot reach the servoplan service at {self.base_url}: {type(exc).__name__}: {exc}") from None
        if r.status_code != 200:
            r.read()
            r.close()
            try:
                data = r.json()
                raise ServiceError(r.status_code, str(data.get("message", r.text)), data.get("error"), data)
            except ValueError:
                raise ServiceError(r.status_code, r.text or r.reason_phrase) from None
        return r

    def open(self) -> None:
        """First connection: raises ``ServiceError`` with the service's message (unknown
        session, recording disabled, wrong token) before any viewer is started."""
        self._response = self._connect()

    def copy_to(self, sink: Callable[[bytes], None]) -> None:
        """Copy the stream into ``sink`` until the service ends it (the session is over) or
        ``stop()``; resumes dropped connections."""
        fruitless = 0
        while not self._stop.is_set():
            before = self.received
            r: httpx.Response | None = None
            try:
                if self._response is not None:
                    r, self._response = self._response, None
                else:
                    r = self._connect()
                for chunk in r.iter_bytes():
                    if self._stop.is_set():
                        return
                    sink(chunk)
                    self.received += len(chunk)
                return
            except (httpx.TransportError, ServiceError) as exc:
                if isinstance(exc, ServiceError) and exc.status != 0:
                    raise  # an answer (e.g. 404, 503 from a balancer): resuming will not help
                fruitless = 0 if self.received > before else fruitless + 1
                if fruitless >= MAX_RESUMES:
                    raise ServiceError(0, f"lost the live recording of session {self.session_id} at {self.base_url} ({type(exc).__name__}: {exc})") from None
                time.sleep(1.0)
            finally:
                if r is not None:
                    r.close()

    def stop(self) -> None:
        self._stop.set()

    def close(self) -> None:
        self._stop.set()
        self._http.close()
