"""The Python client of the servoplan service, for cell controllers.

    from clients.client import ServoClient

    with ServoClient("http://127.0.0.1:8000", token=os.environ.get("SERVOPLAN_TOKEN")) as c:
        sid = c.create_session("paper-experiment")
        while True:
            q, features, t = read_robot_and_camera()          # features: (n, 2), NaN = not tracked
            answer = c.step(sid, q, features, t)
            send_joint_velocities(answer["qdot"])             # zero on a stop; see answer["reason"]
        c.delete(sid)

Steps go over a kept-alive connection of a ``urllib3.HTTPConnectionPool`` (bodies encoded
and decoded with orjson): per step it costs the client about half the CPU of an
``httpx.Client``, which the other calls (create, state, delete, recording) still use.
A connection the service closed (idle keep-alive timeout, ``Connection: close``, a restart)
is noticed before it is reused and replaced by a new one; a step is never sent twice. One
``ServoClient`` may be shared by threads (each step takes a connection of its own from the
pool). Every error answer (and a service that cannot be reached) raises
``ServiceError(status, message)`` with the server's message; ``status`` is 0 when there was
no HTTP answer at all.

``RemoteServo`` makes a service session look like an in-process controller
(``.step(q, features, t) -> StepResult``, ``.reset()``, ``.name``), so
``sim.episode.run_episode`` drives a real session unchanged.
"""

from __future__ import annotations

import collections
import json
import math
import socket
from pathlib import Path
from typing import Any
from urllib.parse import quote, urlsplit

import httpx
import numpy as np
import orjson
import urllib3

from controller.step import StepResult


class ServiceError(RuntimeError):
    """An error answer of the service (or no answer: status 0)."""

    def __init__(self, status: int, message: str, code: str | None = None, body: Any = None) -> None:
        super().__init__(f"{status}: {message}" if status else message)
        self.status = status
        self.message = message
        self.code = code
        self.body = body

    def __reduce__(self) -> tuple[Any, ...]:
        return (ServiceError, (self.status, self.message, self.code, self.body))  # picklable: crosses process pools


def _pixels(features: Any) -> list[list[float] | None]:
    """(n, 2) with NaN rows → [[u, v] | None]."""
    uv = np.asarray(features, dtype=float).reshape(-1, 2)
    return [row if ok else None for row, ok in zip(uv.tolist(), np.isfinite(uv).all(axis=1).tolist())]


def _step_body(q: Any, features: Any, t: float, features_t: float | None = None) -> bytes:
    """The step request as JSON bytes (orjson). Non-finite q, t or features_t raise
    ``ValueError`` before anything is sent, as ``json.dumps(allow_nan=False)`` did (orjson
    would write null); ``features_t`` is sent only when given."""
    qs = np.asarray(q, dtype=float).ravel()
    t = float(t)
    if not (np.isfinite(qs).all() and math.isfinite(t) and (features_t is None or math.isfinite(features_t))):
        raise ValueError("Out of range float values are not JSON compliant: q, t and features_t must be finite")
    body: dict[str, Any] = {"q": qs.tolist(), "features": _pixels(features), "t": t}
    if features_t is not None:
        body["features_t"] = float(features_t)
    return orjson.dumps(body)


def _service_error(status: int, content: bytes, reason: str) -> ServiceError:
    """The ``ServiceError`` of an error answer: the server's JSON message (or its text)."""
    text = content.decode("utf-8", errors="replace")
    try:
        data = orjson.loads(content)
        message = str(data.get("message") or data.get("detail") or text)
        code = data.get("error")
    except (ValueError, AttributeError):
        data, message, code = text, text or reason, None
    return ServiceError(status, message, code, data)


def _cell_payload(cell: Any) -> Any:
    """A cell name, a cell mapping, or a ``planner.cell.Cell`` (sent as its JSON)."""
    if isinstance(cell, (str, dict)):
        return cell
    dump = getattr(cell, "model_dump", None)
    if dump is None:
        raise TypeError(f"cell must be a name, a mapping or a Cell, got {type(cell).__name__}")
    return dump(mode="json", exclude={"source"})


class ServoClient:
    def __init__(self, base_url: str, token: str | None = None, timeout: float = 10.0, transport: httpx.BaseTransport | None = None) -> None:
        headers = {"User-Agent": "servoplan-client"}
        if token:
            headers["Authorization"] = f"Bearer {token}"
        self.base_url = base_url.rstrip("/")
        self.token = token
        self.timeout = timeout
        self._http = httpx.Client(base_url=self.base_url, headers=headers, timeout=timeout, transport=transport)
        # steps: urllib3 (unless a transport was given: then everything goes through it)
        self._steps: urllib3.HTTPConnectionPool | None = None
        if transport is None:
            self._steps = urllib3.connection_from_url(self.base_url, maxsize=16, block=False, retries=False,
                                                      timeout=urllib3.Timeout(connect=timeout, read=timeout))
            self._prefix = urlsplit(self.base_url).path.rstrip("/")
            self._step_headers = headers | {"Content-Type": "application/json"}

    # --------------------------------------------------------------- plumbing
    def close(self) -> None:
        self._http.close()
        if self._steps is not None:
            self._steps.close()

    def __enter__(self) -> ServoClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _request(self, method: str, path: str, *, body: Any = None, ok: tuple[int, ...] = (200,)) -> httpx.Response:
        kw: dict[str, Any] = {}
        if body is not None:
            kw["content"] = json.dumps(body, allow_nan=False).encode()
            kw["headers"] = {"Content-Type": "application/json"}
        try:
            r = self._http.request(method, path, **kw)
        except httpx.HTTPError as exc:
            raise ServiceError(0, f"cannot reach the servoplan service at {self.base_url}: {type(exc).__name__}: {exc}") from None
        if r.status_code not in ok:
            raise _service_error(r.status_code, r.content, r.reason_phrase)
        return r

    # -------------------------------------------------------------------- API
    def health(self) -> dict[str, Any]:
        return self._request("GET", "/healthz").json()

    def metrics(self) -> str:
        return self._request("GET", "/metrics").text

    def roadmaps(self) -> list[dict[str, Any]]:
        return self._request("GET", "/v1/roadmaps").json()["roadmaps"]

    def create_session(self, cell: Any, roadmap: str | None = None, q0: Any = None, mpc: dict[str, Any] | None = None,
                       execution: dict[str, Any] | None = None) -> str:
        return self.create_session_full(cell, roadmap, q0, mpc, execution)["id"]

    def create_session_full(self, cell: Any, roadmap: str | None = None, q0: Any = None, mpc: dict[str, Any] | None = None,
                            execution: dict[str, Any] | None = None) -> dict[str, Any]:
        """Like ``create_session`` but returns the whole 201 body (dof, n_points, dt, goal_q, ...)."""
        body: dict[str, Any] = {"cell": _cell_payload(cell)}
        if roadmap is not None:
            body["roadmap"] = roadmap
        if q0 is not None:
            body["q0"] = [float(x) for x in np.asarray(q0, dtype=float).ravel()]
        if mpc:
            body["mpc"] = mpc
        if execution:
            body["execution"] = execution
        return self._request("POST", "/v1/sessions", body=body, ok=(201,)).json()

    def step(self, session_id: str, q: Any, features: Any, t: float, features_t: float | None = None) -> dict[str, Any]:
        """One step (``POST /v1/sessions/{id}/step``): the answer body. ``features_t``: the
        image's capture time (optional, at most t). ``ValueError`` for a non-finite q or t
        (nothing sent); ``ServiceError`` for an error answer or no answer."""
        body = _step_body(q, features, t, features_t)
        path = f"/v1/sessions/{quote(str(session_id), safe='')}/step"
        if self._steps is None:
            try:
                r = self._http.request("POST", path, content=body, headers={"Content-Type": "application/json"})
            except httpx.HTTPError as exc:
                raise ServiceError(0, f"cannot reach the servoplan service at {self.base_url}: {type(exc).__name__}: {exc}") from None
            status, content, reason = r.status_code, r.content, r.reason_phrase
        else:
            try:
                u = self._steps.urlopen("POST", self._prefix + path, body=body, headers=self._step_headers, retries=False, redirect=False,
                                        assert_same_host=False)
            except (urllib3.exceptions.HTTPError, OSError) as exc:
                raise ServiceError(0, f"cannot reach the servoplan service at {self.base_url}: {type(exc).__name__}: {exc}") from None
            status, content, reason = u.status, u.data, u.reason or ""
        if status != 200:
            raise _service_error(status, content, reason)
        return orjson.loads(content)  # type: ignore[no-any-return]

    def stream(self, session_id: str) -> StepStream:
        """Open the session's WebSocket stream (``WS /v1/sessions/{id}/stream``): the same
        steps as ``step`` over one connection, for controllers stepping at a fixed rate."""
        return StepStream(self.base_url, session_id, self.token, self.timeout)

    def state(self, session_id: str) -> dict[str, Any]:
        return self._request("GET", f"/v1/sessions/{session_id}").json()

    def delete(self, session_id: str) -> dict[str, Any]:
        return self._request("DELETE", f"/v1/sessions/{session_id}").json()

    def recording(self, session_id: str, path: str | Path) -> Path:
        """Download the session's .rrd to ``path``."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        try:
            with self._http.stream("GET", f"/v1/sessions/{session_id}/recording") as r:
                if r.status_code != 200:
                    r.read()
                    try:
                        data = r.json()
                        raise ServiceError(r.status_code, str(data.get("message", r.text)), data.get("error"), data)
                    except ValueError:
                        raise ServiceError(r.status_code, r.text) from None
                tmp = path.with_name(path.name + ".part")
                with open(tmp, "wb") as fh:
                    for chunk in r.iter_bytes():
                        fh.write(chunk)
                tmp.replace(path)
        except httpx.HTTPError as exc:
            raise ServiceError(0, f"cannot reach the servoplan service at {self.base_url}: {exc}") from None
        return path


class StepStream:
    """One session's step stream. ``step(q, features, t)`` sends a step frame and returns
    the answer (the REST step body); an error frame raises ``ServiceError(status, ...)``
    and leaves the stream open; a close by the service raises ``ServiceError`` with
    ``status`` = the close code (1008 token, 1007 bad frame, 4404 unknown session, 4408
    watchdog, 4410 session ended) and its reason.

    Lean by design, for controllers stepping at 30-100 Hz: the WebSocket protocol of
    ``websockets`` (sans I/O: framing, masking, the closing handshake) over one blocking
    socket, driven in the caller's thread. ``websockets.sync`` reads in a thread of its own
    and hands each message over (two thread wake-ups per step) and offers permessage-deflate
    (zlib on every 6 kB answer, both ends); this client has neither. The service's keepalive
    pings are answered when the stream is next read, i.e. at the next step."""

    def __init__(self, base_url: str, session_id: str, token: str | None = None, timeout: float = 10.0) -> None:
        from websockets.client import ClientProtocol
        from websockets.exceptions import InvalidHandshake
        from websockets.http11 import Response
        from websockets.uri import parse_uri

        url = base_url.replace("https://", "wss://", 1).replace("http://", "ws://", 1) + f"/v1/sessions/{session_id}/stream"
        self.session_id = session_id
        self.timeout = timeout
        self._events: collections.deque[Any] = collections.deque()
        uri = parse_uri(url)
        self._proto = ClientProtocol(uri, max_size=2**24)
        try:
            sock = socket.create_connection((uri.host, uri.port), timeout=timeout)
        except OSError as exc:
            raise ServiceError(0, f"cannot open the step stream at {url}: {exc}") from None
        if uri.secure:
            import ssl

            sock = ssl.create_default_context().wrap_socket(sock, server_hostname=uri.host)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._sock = sock
        request = self._proto.connect()
        if token:
            request.headers["Authorization"] = f"Bearer {token}"
        self._proto.send_request(request)
        try:
            self._flush()
            while True:
                event = self._next_event()
                if isinstance(event, Response):
                    break
        except (OSError, EOFError) as exc:
            self._sock.close()
            raise ServiceError(0, f"cannot open the step stream at {url}: {exc}") from None
        if self._proto.handshake_exc is not None:
            self._sock.close()
            exc = self._proto.handshake_exc
            status = getattr(getattr(exc, "response", None), "status_code", 0)
            raise ServiceError(int(status), f"the service refused the step stream at {url}: {exc}", "stream_refused") from (
                None if isinstance(exc, InvalidHandshake) else exc)

    def _flush(self) -> None:
        for data in self._proto.data_to_send():
            if data:
                self._sock.sendall(data)

    def _next_event(self) -> Any:
        """The next protocol event, reading the socket as needed; EOFError at the end of the stream."""
        while not self._events:
            data = self._sock.recv(262144)
            if data:
                self._proto.receive_data(data)
            else:
                self._proto.receive_eof()
            self._events.extend(self._proto.events_received())
            self._flush()  # pongs, the close reply
            if not data and not self._events:
                raise EOFError("the service closed the connection")
        return self._events.popleft()

    def _closed(self) -> ServiceError:
        rcvd = self._proto.close_rcvd
        code, reason = (rcvd.code, rcvd.reason) if rcvd is not None else (1006, "connection lost")
        return ServiceError(int(code), f"the service closed the step stream ({code}): {reason}", "stream_closed")

    def step(self, q: Any, features: Any, t: float, features_t: float | None = None) -> dict[str, Any]:
        return self._exchange(_step_body(q, features, t, features_t), text=True)

    def send_raw(self, frame: str | bytes) -> dict[str, Any]:
        """Send one frame as is (``str``: a text frame, ``bytes``: a binary one) and return the answer (for tests and tools)."""
        return self._exchange(frame.encode() if isinstance(frame, str) else frame, text=isinstance(frame, str))

    def _exchange(self, data: bytes, text: bool) -> dict[str, Any]:
        from websockets.exceptions import InvalidState
        from websockets.frames import Opcode

        proto = self._proto
        try:
            if text:
                proto.send_text(data)
            else:
                proto.send_binary(data)
            self._flush()
            parts: list[bytes] = []
            while True:
                event = self._next_event()
                if event.opcode in (Opcode.TEXT, Opcode.BINARY, Opcode.CONT):
                    parts.append(event.data)
                    if event.fin:
                        break
                elif event.opcode == Opcode.CLOSE:
                    raise self._closed()
        except InvalidState:
            raise self._closed() from None
        except TimeoutError:
            raise ServiceError(0, f"no answer on the step stream within {self.timeout:g} s") from None
        except (EOFError, OSError):
            raise self._closed() from None
        answer = orjson.loads(parts[0] if len(parts) == 1 else b"".join(parts))
        if "error" in answer:
            raise ServiceError(int(answer.get("status", 0)), str(answer.get("message", "")), answer.get("error"), answer)
        return answer  # type: ignore[no-any-return]

    def close(self) -> None:
        """The closing handshake (bounded by the timeout), then the socket."""
        from websockets.protocol import State

        proto = self._proto
        try:
            if proto.state is State.OPEN:
                proto.send_close(1000)
                self._flush()
                while proto.state is not State.CLOSED:
                    self._next_event()
        except (OSError, EOFError):
            pass
        finally:
            self._sock.close()

    def __enter__(self) -> StepStream:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def step_result_from_json(d: dict[str, Any]) -> StepResult:
    """A step answer as a ``controller.step.StepResult`` (None → NaN)."""

    def arr(x: Any) -> np.ndarray:
        return np.asarray(x, dtype=float)  # None becomes nan

    region = d.get("region")
    pred = d.get("prediction")
    err = d.get("error_px")
    return StepResult(
        qdot=arr(d["qdot"]),
        q_ref=arr(d["q_ref"]),
        status=d["status"],
        reason=d.get("reason", ""),
        error_px=float("nan") if err is None else float(err),
        region=None if region is None else (arr(region["lo"]), arr(region["hi"])),
        region_source="" if region is None else region.get("source", ""),
        prediction_q=None if pred is None else arr(pred["q"]),
        prediction_uv=None if pred is None else arr(pred["features"]),
        certified_fraction=float(d.get("certified_fraction", math.nan)),
        timings=dict(d.get("timings_ms", {})),
        extra={"detail": d.get("detail", ""), "step": d.get("step")},
        boxes=None if not d.get("boxes") else (arr([b["lo"] for b in d["boxes"]]), arr([b["hi"] for b in d["boxes"]])),
        valid_until=None if d.get("valid_until") is None else float(d["valid_until"]),
        q_start=None if d.get("q_start") is None else arr(d["q_start"]),
    )


class RemoteServo:
    """A service session as a controller: ``.step(q, features, t) -> StepResult``.

    ``reset()`` (which ``run_episode`` calls first) deletes the current session, if any,
    and creates a fresh one; ``close()`` deletes it. ``session_id`` is the live (or last)
    session's id."""

    def __init__(self, client: ServoClient, cell: Any, roadmap: str | None = None, q0: Any = None, mpc: dict[str, Any] | None = None, name: str = "mpc",
                 execution: dict[str, Any] | None = None, stream: bool = False) -> None:
        self.client = client
        self.execution = execution
        self.use_stream = stream
        self._stream: StepStream | None = None
        self.cell = cell
        self.roadmap = roadmap
        self.q0 = q0
        self.mpc = mpc
        self.name = name
        self.session_id: str | None = None
        self.created: dict[str, Any] | None = None
        self._live = False

    def reset(self) -> None:
        self.close()
        self.created = self.client.create_session_full(self.cell, self.roadmap, self.q0, self.mpc, self.execution)
        self.session_id = self.created["id"]
        self._live = True
        if self.use_stream:
            self._stream = self.client.stream(self.session_id)

    def step(self, q: Any, features: Any, t: float = 0.0, features_t: float | None = None) -> StepResult:
        if not self._live:
            self.reset()
        assert self.session_id is not None
        if self._stream is not None:
            return step_result_from_json(self._stream.step(q, features, t, features_t))
        return step_result_from_json(self.client.step(self.session_id, q, features, t, features_t))

    def close(self) -> dict[str, Any] | None:
        if self._stream is not None:
            self._stream.close()
            self._stream = None
        if self._live and self.session_id is not None:
            self._live = False
            try:
                return self.client.delete(self.session_id)
            except ServiceError as exc:
                if exc.status != 404:
                    raise
        return None
