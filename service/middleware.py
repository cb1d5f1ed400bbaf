"""The request edge as one pure ASGI middleware, in this order:

1. **Authentication**: with ``Settings.auth_token`` set, every route but ``/health`` needs
   ``Authorization: Bearer <token>`` (the scheme in any case, RFC 9110; 401 otherwise).
2. **Size**: a ``Content-Length`` above ``max_request_bytes`` is answered 413 at once.
3. **Body**: a request with a body (POST, PUT, PATCH) is read *whole*, counted (413 past
   the limit) and within ``body_timeout_s`` (408 otherwise), *before* a detection slot is
   taken, so slow or stalled senders hold no slot. At most ``max_reading`` bodies are
   read at once (503 beyond), at most ``max_reading_per_client`` of one client address
   (429 beyond), so one trickling client cannot take every place.
4. **Admission** (``POST /detect`` and ``PUT /scenes/{id}``): when ``workers + max_queue``
   requests are already admitted the answer is 503 with ``Retry-After``.
5. **Access log and metrics**: one log line per request (client, method, path, status,
   bytes, milliseconds; never the body or the query; control and non-ASCII characters of
   the path escaped, so a path cannot forge a line) and the request counters.
"""

from __future__ import annotations

import hmac
import json
import logging
import re
import time
from collections.abc import Awaitable, Callable, MutableMapping
from typing import Any
from urllib.parse import parse_qs

import anyio

__all__ = ["RequestLimitsMiddleware"]

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]

access_log = logging.getLogger("dchm.access")

#: GET routes of the live page, which may carry the token as ``?token=``.
_PAGE_PATH = re.compile(r"^/scenes/[A-Za-z0-9_-]{1,64}(/view|/events|/streams/frames/[^/]+)?$")
#: Routes that need no token (liveness probes).
OPEN_PATHS = ("/health",)


_UNPRINTABLE = re.compile(r'[^\x20-\x7e]|[\\"]')


def printable(text: str, limit: int = 200) -> str:
    """``text`` for one log line: at most ``limit`` characters, every character outside
    printable ASCII (CR, LF, NUL, non-ASCII), the quote and the backslash escaped
    (``\\n``, ``\\x00``, ``\\x22``)."""
    def esc(m: re.Match[str]) -> str:
        c = m.group(0)
        if c == "\\":
            return "\\\\"
        return "\\x22" if c == '"' else c.encode("unicode_escape").decode("ascii")
    return _UNPRINTABLE.sub(esc, text[:limit])


def bearer(header: bytes) -> bytes | None:
    """The credentials of an ``Authorization: Bearer <token>`` header (the scheme
    compared without case, RFC 9110 section 11.1), or ``None``."""
    scheme, _, rest = header.strip().partition(b" ")
    if scheme.lower() != b"bearer":
        return None
    return rest.strip()


def _admitted(method: str, path: str) -> bool:
    return (method == "POST" and path == "/detect") or (
        method == "PUT" and path.startswith("/scenes/"))


class _Disconnected(Exception):
    pass


class RequestLimitsMiddleware:
    """Authentication, size, body time-out, admission, access log and metrics.

    ``get_runtime`` returns the app's :class:`~service.runtime.Runtime` (set in the
    lifespan); ``metrics`` is the app's :class:`~service.metrics.Metrics` (or ``None``).
    """

    def __init__(self, app: ASGIApp, get_runtime: Callable[[], Any],
                 metrics: Any | None = None) -> None:
        self.app = app
        self.get_runtime = get_runtime
        self.metrics = metrics
        #: client address -> bodies being read (the event loop's only: no lock needed)
        self.reading: dict[str, int] = {}

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        t0 = time.perf_counter()
        state = {"status": 0, "bytes": 0}

        async def tracking_send(message: Message) -> None:
            if message["type"] == "http.response.start":
                state["status"] = int(message["status"])
            elif message["type"] == "http.response.body":
                state["bytes"] += len(message.get("body", b""))
            await send(message)

        try:
            await self._handle(scope, receive, tracking_send)
        finally:
            self._record(scope, state["status"] or 500, state["bytes"],
                         time.perf_counter() - t0)

    def _record(self, scope: Scope, status: int, nbytes: int, seconds: float) -> None:
        method, path = scope.get("method", "?"), scope.get("path", "?")
        runtime = self.get_runtime()
        if self.metrics is not None:
            self.metrics.observe_request(path, method, status, seconds)
        if runtime is None or runtime.settings.access_log:
            client = scope.get("client") or ("-", 0)
            access_log.info('%s "%s %s" %d %dB %.1fms', printable(str(client[0]), 64),
                            printable(str(method), 16), printable(str(path)), status, nbytes,
                            seconds * 1000.0)

    def _refuse(self, reason: str) -> None:
        if self.metrics is not None:
            self.metrics.refuse(reason)

    async def _json(self, send: Send, status: int, detail: str, reason: str,
                    headers: list[tuple[bytes, bytes]] | None = None) -> None:
        self._refuse(reason)
        body = json.dumps({"detail": detail}).encode()
        await send({"type": "http.response.start", "status": status,
                    "headers": [(b"content-type", b"application/json"),
                                (b"content-length", str(len(body)).encode()),
                                *(headers or [])]})
        await send({"type": "http.response.body", "body": body})

    async def _handle(self, scope: Scope, receive: Receive, send: Send) -> None:
        runtime = self.get_runtime()
        if runtime is None:  # lifespan not run (should not happen under uvicorn)
            await self.app(scope, receive, send)
            return
        settings = runtime.settings
        method, path = scope.get("method", ""), scope.get("path", "")
        headers = dict(scope.get("headers") or [])

        token = settings.auth_token
        if token is not None and path not in OPEN_PATHS:
            given = bearer(headers.get(b"authorization", b"")) or b""
            want = token.get_secret_value().encode()
            if method == "GET" and _PAGE_PATH.match(path):
                # the live page's own requests: a browser's EventSource and <img> cannot
                # set headers, so these GETs may carry ?token= instead
                q = parse_qs((scope.get("query_string") or b"").decode("latin-1"))
                if q.get("token"):
                    given = q["token"][0].encode()
            if not given or not hmac.compare_digest(given, want):
                await self._json(send, 401, "missing or wrong bearer token (Authorization: "
                                 "Bearer <token>)", "unauthorized",
                                 [(b"www-authenticate", b"Bearer")])
                return

        limit = settings.max_request_bytes
        length = headers.get(b"content-length")
        if length is not None:
            try:
                n = int(length)
                if n < 0:
                    raise ValueError
            except ValueError:
                await self._json(send, 400, f"bad Content-Length header {length[:40]!r}",
                                 "bad_request")
                return
            if n > limit:
                await self._json(send, 413, f"request body of {n} bytes is larger than the "
                                 f"limit of {limit} bytes", "too_large")
                return

        replay = receive
        if method in ("POST", "PUT", "PATCH"):
            admission = runtime.admission
            who = str((scope.get("client") or ("-", 0))[0])
            retry = str(settings.retry_after_s)
            if self.reading.get(who, 0) >= settings.max_reading_per_client:
                await self._json(send, 429, f"this client already has "
                                 f"{settings.max_reading_per_client} request bodies being read "
                                 "(setting max_reading_per_client); retry later",
                                 "busy_client", [(b"retry-after", retry.encode())])
                return
            if not admission.reading_enter(settings.max_reading):
                await self._json(send, 503, f"busy: {settings.max_reading} request bodies "
                                 "being read (setting max_reading); retry later", "busy_reading",
                                 [(b"retry-after", retry.encode())])
                return
            self.reading[who] = self.reading.get(who, 0) + 1
            try:
                with anyio.fail_after(settings.body_timeout_s):
                    body = await self._read_body(receive, limit)
            except TimeoutError:
                await self._json(send, 408, f"request body not received within "
                                 f"{settings.body_timeout_s:g} s (setting body_timeout_s)",
                                 "body_timeout", [(b"connection", b"close")])
                return
            except _TooLarge:
                await self._json(send, 413, f"request body larger than the limit of {limit} "
                                 "bytes", "too_large")
                return
            except _Disconnected:
                return
            finally:
                admission.reading_leave()
                left = self.reading.pop(who, 1) - 1
                if left > 0:
                    self.reading[who] = left
            replay = _replaying(body, receive)

        admitted = False
        if _admitted(method, path):
            if not runtime.admission.try_enter():
                snap = runtime.admission.snapshot()
                retry = str(settings.retry_after_s)
                await self._json(
                    send, 503,
                    f"busy: {snap['in_flight']} requests in flight (workers "
                    f"{snap['workers']} + queue {snap['max_queue']}); retry after {retry} s",
                    "busy", [(b"retry-after", retry.encode())])
                return
            admitted = True
        try:
            await self.app(scope, replay, send)
        finally:
            if admitted:
                runtime.admission.leave()

    @staticmethod
    async def _read_body(receive: Receive, limit: int) -> bytes:
        chunks: list[bytes] = []
        received = 0
        while True:
            message = await receive()
            if message["type"] == "http.disconnect":
                raise _Disconnected
            chunk = message.get("body", b"")
            received += len(chunk)
            if received > limit:
                raise _TooLarge
            chunks.append(chunk)
            if not message.get("more_body", False):
                return b"".join(chunks)


class _TooLarge(Exception):
    pass


def _replaying(body: bytes, receive: Receive) -> Receive:
    """A ``receive`` that hands the already-read body over once, then waits for the
    client's disconnect as the original would."""
    sent = False

    async def replay() -> Message:
        nonlocal sent
        if not sent:
            sent = True
            return {"type": "http.request", "body": body, "more_body": False}
        return await receive()

    return replay
