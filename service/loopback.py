"""A loopback TCP listener that records every connection made to it.

The SSRF checks (``tests/test_security.py``, ``bench/fuzz_service.py``) point camera URLs
at it: a service that refuses them makes no connection, and the count says so.
"""

from __future__ import annotations

import socket
import threading
from collections.abc import Callable

__all__ = ["ConnectionRecorder"]

Answer = bytes | Callable[[socket.socket], None]


class ConnectionRecorder:
    """A TCP server on 127.0.0.1 (a free port, :attr:`port`) in a daemon thread: counts
    each connection (:attr:`connections`) and closes it after answering: ``answer`` bytes
    are sent once the first bytes came (kept in :attr:`requests`); a callable ``answer``
    gets the socket as it is (it reads and writes what it likes)."""

    def __init__(self, answer: Answer = b"HTTP/1.0 200 OK\r\n\r\n") -> None:
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(64)
        self.sock.settimeout(0.2)
        self.port: int = self.sock.getsockname()[1]
        self.answer = answer
        self.connections = 0
        self.requests: list[bytes] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="loopback-recorder",
                                        daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self.sock.accept()
            except OSError:
                continue
            self.connections += 1
            with conn:
                conn.settimeout(2.0)
                try:
                    if callable(self.answer):  # it reads what it needs itself
                        self.answer(conn)
                        continue
                    self.requests.append(conn.recv(4096))
                    if self.answer:
                        conn.sendall(self.answer)
                except OSError:  # ssl.SSLError included
                    pass

    def close(self) -> None:
        """Stop accepting and close the socket (waits up to 5 s for the thread)."""
        self._stop.set()
        self._thread.join(5)
        self.sock.close()
