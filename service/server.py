"""How ``servoplan serve`` runs the app under uvicorn: the HTTP protocol with read deadlines, and the limits.

uvicorn times out only idle keep-alive connections. A client that connects and sends
nothing, half a request line, half the headers or half a declared body holds its socket
(and, for a body, an app task) for as long as it likes; a few hundred such sockets are a
denial of service. ``GuardedHttpTools`` adds, per connection:

- a *request deadline*: every request must arrive whole (request line, headers and body)
  within ``read_timeout_s`` of its first byte (or of the connection, for the first one);
  otherwise the service answers 408 and closes the connection;
- a *header size cap*: more than ``MAX_HEAD_BYTES`` before the headers end is answered 431.

Idle keep-alive connections are closed by uvicorn after ``timeout_keep_alive``; at most
``limit_concurrency`` connections are served at once (more: 503). A proxy in front of the
service is still a good idea on an untrusted network, but not a requirement.
"""

from __future__ import annotations

import asyncio
import json
from typing import Any

import uvicorn
from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

from service.settings import Settings

MAX_HEAD_BYTES = 64 * 1024
KEEP_ALIVE_S = 5.0
MAX_CONNECTIONS = 1000


def _answer(status: int, reason: str, code: str, message: str) -> bytes:
    body = json.dumps({"error": code, "message": message}).encode()
    head = f"HTTP/1.1 {status} {reason}\r\ncontent-type: application/json\r\ncontent-length: {len(body)}\r\nconnection: close\r\n\r\n"
    return head.encode("ascii") + body


class GuardedHttpTools(HttpToolsProtocol):
    """uvicorn's httptools protocol with a whole-request read deadline and a header size cap."""

    read_timeout_s: float = 10.0

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._deadline: asyncio.TimerHandle | None = None
        self._head_bytes: int | None = 0  # bytes received in the current request's head; None once it is complete
        self._head_size = 0  # its request target and headers, as parsed
        self._refused = False

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._arm()

    def connection_lost(self, exc: Exception | None) -> None:
        self._disarm()
        super().connection_lost(exc)

    def data_received(self, data: bytes) -> None:
        if self._refused:
            return
        if self._head_bytes is not None:
            self._head_bytes += len(data)
        super().data_received(data)
        if self._head_bytes is not None and self._head_bytes > MAX_HEAD_BYTES:  # still no end of the headers
            self._too_large()

    # parser callbacks
    def on_message_begin(self) -> None:
        if self._refused:
            return
        super().on_message_begin()
        self._head_bytes = self._head_size = 0
        if self._deadline is None:
            self._arm()

    def on_url(self, url: bytes) -> None:
        self._head_size += len(url)
        super().on_url(url)

    def on_header(self, name: bytes, value: bytes) -> None:
        self._head_size += len(name) + len(value) + 4
        super().on_header(name, value)

    def on_headers_complete(self) -> None:
        self._head_bytes = None
        if self._refused or self._head_size > MAX_HEAD_BYTES:
            self._too_large()
            return
        super().on_headers_complete()

    def on_body(self, body: bytes) -> None:
        if not self._refused:
            super().on_body(body)

    def on_message_complete(self) -> None:
        self._disarm()
        if not self._refused:
            super().on_message_complete()

    def on_response_complete(self) -> None:
        super().on_response_complete()
        self._head_bytes = 0

    # deadline
    def _arm(self) -> None:
        self._disarm()
        self._deadline = self.loop.call_later(self.read_timeout_s, self._expired)

    def _disarm(self) -> None:
        if self._deadline is not None:
            self._deadline.cancel()
            self._deadline = None

    def _expired(self) -> None:
        self._deadline = None
        self._refuse(408, "Request Timeout", "request_timeout", f"the request did not arrive whole within {self.read_timeout_s:g} s")

    def _too_large(self) -> None:
        self._refuse(431, "Request Header Fields Too Large", "headers_too_large", f"request line and headers larger than {MAX_HEAD_BYTES} bytes")

    def _refuse(self, status: int, reason: str, code: str, message: str) -> None:
        self._refused = True
        self._disarm()
        if self.transport is None or self.transport.is_closing():
            return
        cycle = self.cycle
        if cycle is None or not cycle.response_started:
            self.transport.write(_answer(status, reason, code, message))
        if cycle is not None and not cycle.response_complete:
            cycle.disconnected = True
            cycle.message_event.set()
        self.transport.close()


def protocol_class(read_timeout_s: float) -> type[GuardedHttpTools]:
    """``GuardedHttpTools`` with this read deadline (uvicorn instantiates the class itself)."""
    return type("GuardedHttpTools", (GuardedHttpTools,), {"read_timeout_s": float(read_timeout_s)})


def config(app: Any, settings: Settings, log_level: str = "warning", **kw: Any) -> uvicorn.Config:
    """The uvicorn configuration ``servoplan serve`` uses (and the tests)."""
    return uvicorn.Config(
        app,
        host=settings.host,
        port=settings.port,
        http=protocol_class(settings.read_timeout_s),  # type: ignore[arg-type]
        log_level=log_level,
        access_log=False,
        timeout_keep_alive=KEEP_ALIVE_S,
        limit_concurrency=MAX_CONNECTIONS,
        timeout_graceful_shutdown=10,
        # uvicorn's sans-I/O WebSocket protocol (websockets' framing driven straight from the
        # transport's callbacks): about a third of the service CPU per stream frame of the default
        # implementation, which runs the asyncio websockets protocol with its own tasks and queues
        ws="websockets-sansio",
        # a step stream's frames are small JSON (0.5 kB in, 6 kB out) at 30-100 Hz: zlib on every
        # frame at both ends cost more CPU than the bytes it saves (clients.client.StepStream)
        ws_per_message_deflate=False,
        # a stream frame past the body limit is refused by the WebSocket protocol itself (1009,
        # its reason names the limit in bytes) as it arrives, not buffered whole first (uvicorn's
        # default allows 16 MiB); the stream's own byte check holds under another ASGI server
        ws_max_size=settings.body_limit,
        lifespan="on",
        **kw,
    )
