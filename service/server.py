"""How the service's uvicorn is configured where the project starts it (`higoc api`, `higoc
serve`, tests/service's and the benchmarks' servers): slow clients are cut off and connections
capped (issue 35).

- a request's headers and body must arrive within HIGOC_REQUEST_TIMEOUT_S of the server
  starting to wait for it (the connection opened, or the answer before it sent); past that
  the client gets a 408 and the connection is closed. uvicorn bounds neither: its keep-alive
  timer stops at a request's first byte and is never set before a connection's first
  request. The bound covers receiving only, never the service's own work on a request;
- at most HIGOC_MAX_CONNECTIONS connections are served at once; a request on one past them is
  answered 503 (uvicorn's ``limit_concurrency``) until others close;
- an idle kept-alive connection is closed after KEEP_ALIVE_S, and headers may hold
  MAX_HEADER_BYTES at most (h11; past that a 400).

`uvicorn --factory service.app:create_app` started by hand gets neither of the first two
(uvicorn's own defaults: no request bound, no connection cap; the last two are its defaults). Beyond loopback, put a reverse proxy in front
all the same (docs/cluster.md).
"""

from __future__ import annotations

import asyncio
import logging
from typing import Any

import h11
import uvicorn
from uvicorn.protocols.http.h11_impl import H11Protocol

from service.settings import Settings

KEEP_ALIVE_S = 5  # uvicorn's default, written here so that docs/cluster.md can name it
MAX_HEADER_BYTES = 16 * 1024  # h11's bound on a request's head (uvicorn's default too)
# the client's side of a request once it is all in: the service's turn (or the end)
_RECEIVED = frozenset({h11.DONE, h11.MUST_CLOSE, h11.CLOSED, h11.ERROR})
_TIMEOUT_BODY = b"request not received in time (HIGOC_REQUEST_TIMEOUT_S)\n"
_TIMEOUT_ANSWER = (
    b"HTTP/1.1 408 Request Timeout\r\ncontent-type: text/plain; charset=utf-8\r\nconnection: close\r\n"
    b"content-length: " + str(len(_TIMEOUT_BODY)).encode() + b"\r\n\r\n" + _TIMEOUT_BODY
)
log = logging.getLogger("uvicorn.error")


class BoundedH11Protocol(H11Protocol):
    """uvicorn's h11 protocol with one more timer: from the moment the server waits for a
    request until the request (headers and body) is all in, ``request_timeout_s``; then a 408
    and the connection closed. Armed when the connection opens and after each answer,
    disarmed once the request is received."""

    request_timeout_s: float = 10.0
    _request_timer: asyncio.TimerHandle | None = None

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._arm()

    def connection_lost(self, exc: Exception | None) -> None:
        self._disarm()
        super().connection_lost(exc)

    def handle_events(self) -> None:
        super().handle_events()
        if self.conn.their_state in _RECEIVED:
            self._disarm()

    def on_response_complete(self) -> None:
        if not self.transport.is_closing():
            self._arm()  # the next request's wait starts now (a pipelined one may be in already)
        super().on_response_complete()

    def _arm(self) -> None:
        self._disarm()
        self._request_timer = self.loop.call_later(self.request_timeout_s, self._timed_out)

    def _disarm(self) -> None:
        if self._request_timer is not None:
            self._request_timer.cancel()
            self._request_timer = None

    def _timed_out(self) -> None:
        self._request_timer = None
        if self.transport.is_closing() or self.transport.get_protocol() is not self:
            return
        if self.conn.their_state in _RECEIVED:
            return
        # a 408 unless an answer of ours to this request has begun (then it is just cut)
        if self.conn.our_state in (h11.IDLE, h11.SEND_RESPONSE) and (
            self.cycle is None or self.cycle.response_complete or not self.cycle.response_started
        ):
            self.transport.write(_TIMEOUT_ANSWER)
        prefix = f"{self.client[0]}:{self.client[1]} - " if self.client else ""
        log.info("%sclosed: request not received within %.1f s", prefix, self.request_timeout_s)
        self.transport.close()


def bounded_protocol(request_timeout_s: float) -> type[BoundedH11Protocol]:
    """BoundedH11Protocol with the given bound (uvicorn builds protocols from a class)."""
    return type("BoundedH11Protocol", (BoundedH11Protocol,), {"request_timeout_s": request_timeout_s})


def server_config(app: Any, settings: Settings, **kwargs: Any) -> uvicorn.Config:
    """The uvicorn config of ``app`` with the slow-client bounds of ``settings``; ``kwargs``
    (host, port, log_level, ...) go to uvicorn.Config."""
    return uvicorn.Config(
        app,
        http=bounded_protocol(settings.request_timeout_s),
        ws="none",  # the service has no WebSocket route: an Upgrade is an ordinary request
        # uvicorn answers 503 once the open connections (this one included) reach the limit
        limit_concurrency=settings.max_connections + 1,
        timeout_keep_alive=KEEP_ALIVE_S,
        h11_max_incomplete_event_size=MAX_HEADER_BYTES,
        **kwargs,
    )
