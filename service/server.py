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

__all__ = ["serve_in_thread", "wait_healthy"]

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
                            log_level="warning", access_log=False, lifespan="on")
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
