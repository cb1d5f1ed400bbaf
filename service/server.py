"""Run the service with uvicorn in a background thread (``dchm demo``, tests, benchmarks)."""

from __future__ import annotations

import logging
import socket
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

from .core.config import Settings

__all__ = ["serve_in_thread", "wait_healthy", "header_timeout_protocol"]

log = logging.getLogger(__name__)


def wait_healthy(url: str, timeout: float = 30.0) -> dict:
    """Poll ``GET {url}/health`` until it answers 200; returns its JSON.

    Raises ``TimeoutError`` naming the URL when it does not within ``timeout`` seconds.
    """
    import httpx

    deadline = time.monotonic() + timeout
    last = "no answer"
    while time.monotonic() < deadline:
        try:
            r = httpx.get(f"{url}/health", timeout=2.0)
            if r.status_code == 200:
                return r.json()
            last = f"HTTP {r.status_code}"
        except httpx.HTTPError as exc:
            last = f"{type(exc).__name__}"
        time.sleep(0.05)
    raise TimeoutError(f"service at {url} not healthy after {timeout:.0f} s ({last})")


def header_timeout_protocol(timeout_s: float) -> type:
    """uvicorn's h11 protocol with a time-out on the request head: a connection that has
    not sent a whole request line and headers within ``timeout_s`` seconds of opening (or
    of its previous answer) is closed. uvicorn alone closes idle kept-alive connections,
    but waits without end for a head that trickles in or never ends; the body has its own
    time-out (``body_timeout_s``, the middleware)."""
    from uvicorn.protocols.http.h11_impl import H11Protocol

    class HeaderTimeoutProtocol(H11Protocol):
        def connection_made(self, transport) -> None:  # type: ignore[no-untyped-def]
            super().connection_made(transport)
            self._head_timer = None
            self._arm()

        def _arm(self) -> None:
            self._disarm()
            self._head_cycle = self.cycle
            self._head_timer = self.loop.call_later(timeout_s, self._head_timed_out)

        def _disarm(self) -> None:
            timer = getattr(self, "_head_timer", None)
            if timer is not None:
                timer.cancel()
            self._head_timer = None

        def _head_timed_out(self) -> None:
            self._head_timer = None
            if self.cycle is self._head_cycle and not self.transport.is_closing():
                log.info("closing %s: no whole request head within %g s", self.client,
                         timeout_s)
                self.transport.close()

        def data_received(self, data: bytes) -> None:
            super().data_received(data)
            if self._head_timer is not None and self.cycle is not self._head_cycle:
                self._disarm()  # a request head came whole

        def on_response_complete(self) -> None:
            super().on_response_complete()
            idle = self.cycle is None or self.cycle.response_complete  # not pipelined
            if idle and not self.transport.is_closing():
                self._arm()  # the next request's head gets the same time

        def connection_lost(self, exc: Exception | None) -> None:
            self._disarm()
            super().connection_lost(exc)

    return HeaderTimeoutProtocol


@contextmanager
def serve_in_thread(settings: Settings, timeout: float = 30.0,
                    app: Any | None = None) -> Iterator[str]:
    """Start uvicorn on ``settings.host``:``settings.port`` (0 = a free port) in a thread.

    ``app``: the app to serve (default ``create_app(settings)``); its lifespan has run
    (``app.state.streams`` is set) once this yields. Yields the base URL once ``/health``
    answers; stops the server on exit.
    """
    import uvicorn

    from .main import create_app

    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind((settings.host, settings.port))
    host, port = sock.getsockname()[:2]
    config = uvicorn.Config(app if app is not None else create_app(settings),
                            log_level="warning", access_log=False, lifespan="on",
                            http=header_timeout_protocol(settings.header_timeout_s))
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]},
                              name="dchm-uvicorn", daemon=True)
    thread.start()
    url = f"http://{host}:{port}"
    try:
        wait_healthy(url, timeout)
        log.debug("service up at %s", url)
        yield url
    finally:
        server.should_exit = True
        thread.join(timeout=10)
        sock.close()
