"""MJPEG over HTTP read by the service itself (``http.client``), not by FFmpeg.

FFmpeg's HTTP client follows redirects (to any host) and reads a multipart part of any
size; an IP camera's ``multipart/x-mixed-replace`` stream needs neither. So
:class:`MjpegCapture` (the :class:`~service.streams.Capture` a reader needs):

* sends one ``GET`` to the address the source policy checked and follows **no**
  redirect (a 3xx is an error naming the ``Location``);
* takes ``multipart/x-mixed-replace`` (or ``multipart/mixed``) bodies only;
* bounds every part: at most ``max_part_bytes`` of JPEG (with or without a
  ``Content-Length``), at most :data:`MAX_PART_HEADER_BYTES` of part headers;
* reads the JPEG header first and decodes no frame over ``max_pixels`` (the reader then
  checks the calibrated size).
"""

from __future__ import annotations

import http.client
import socket
import ssl
from typing import Any

import cv2
import numpy as np

from dchm.imageio import image_info

from .sources import ParsedURL

__all__ = ["MjpegCapture", "MjpegError", "MAX_PART_HEADER_BYTES"]

#: Most bytes of one part's headers (``Content-Type``, ``Content-Length``, ...).
MAX_PART_HEADER_BYTES = 16 * 1024
_CHUNK = 64 * 1024


class MjpegError(Exception):
    """The HTTP source is not a bounded MJPEG stream of the calibrated size."""


class MjpegCapture:
    """A ``cv2.VideoCapture``-like reader of one MJPEG-over-HTTP source.

    ``target``: the parsed URL; ``address``: where to connect (the address the source
    policy checked; ``None``: ``target.host``), while TLS checks the certificate against
    ``target.host``; ``host_header``: the ``Host`` header to send; ``max_pixels``: the largest frame
    decoded, W x H (``None``: no limit but ``max_part_bytes``); ``timeout_s``: connect and
    read time-out, seconds. ``error`` holds why it failed, for the camera's status.
    """

    def __init__(self, target: ParsedURL, *, host_header: str, max_part_bytes: int,
                 address: str | None = None,
                 max_pixels: int | None = None, timeout_s: float = 5.0,
                 tls_verify: bool = True) -> None:
        self.error: str | None = None
        self.max_part_bytes = int(max_part_bytes)
        self.max_pixels = max_pixels
        self._buf = bytearray()
        self._resp: http.client.HTTPResponse | None = None
        self._conn: http.client.HTTPConnection | None = None
        try:
            self._open(target, address or target.host, host_header, timeout_s, tls_verify)
        except (OSError, http.client.HTTPException, MjpegError) as exc:
            self.error = f"{type(exc).__name__}: {exc}" if not isinstance(exc, MjpegError) \
                else str(exc)
            self.release()

    def _open(self, t: ParsedURL, address: str, host_header: str, timeout_s: float,
              tls_verify: bool) -> None:
        conn = http.client.HTTPConnection(address, t.port, timeout=timeout_s)
        self._conn = conn
        if t.scheme == "https":
            ctx = ssl.create_default_context()
            if not tls_verify:
                ctx.check_hostname = False
                ctx.verify_mode = ssl.CERT_NONE
            raw = socket.create_connection((address, t.port), timeout=timeout_s)
            try:
                conn.sock = ctx.wrap_socket(raw, server_hostname=t.host)
            except BaseException:
                raw.close()
                raise
        conn.putrequest("GET", t.target, skip_host=True, skip_accept_encoding=True)
        conn.putheader("Host", host_header)
        conn.putheader("Accept", "multipart/x-mixed-replace, multipart/mixed")
        conn.putheader("User-Agent", "dchm-stream")
        conn.endheaders()
        resp = conn.getresponse()
        self._resp = resp
        if 300 <= resp.status < 400:
            where = (resp.getheader("Location") or "")[:200]
            raise MjpegError(f"HTTP {resp.status} redirect to {where!r} not followed (the "
                             "camera URL must answer the stream itself)")
        if resp.status != 200:
            raise MjpegError(f"HTTP {resp.status} {resp.reason[:80]}")
        ctype = resp.getheader("Content-Type") or ""
        kind, _, params = ctype.partition(";")
        kind = kind.strip().lower()
        boundary = ""
        if kind in ("multipart/x-mixed-replace", "multipart/mixed"):
            for p in params.split(";"):
                k, _, v = p.strip().partition("=")
                if k.strip().lower() == "boundary":
                    boundary = v.strip().strip('"').lstrip("-")
        elif kind in ("", "application/octet-stream"):
            # No type said (FFmpeg's own HTTP server): the first line is the boundary.
            j = self._until(b"\r\n", 200, "the first line")
            first = bytes(self._buf[:j])
            if not first.startswith(b"--"):
                raise MjpegError(f"Content-Type {ctype[:80]!r} and no multipart boundary: "
                                 "not an MJPEG stream")
            boundary = first.decode("latin-1").lstrip("-").strip()
        else:
            raise MjpegError(f"Content-Type {ctype[:80]!r} is not an MJPEG stream "
                             "(multipart/x-mixed-replace)")
        if not boundary or len(boundary) > 200:
            raise MjpegError("multipart stream without a usable boundary")
        self._marker = b"--" + boundary.encode("latin-1")

    # -- the Capture protocol -----------------------------------------------------------
    def isOpened(self) -> bool:  # noqa: N802 - cv2's name
        return self._resp is not None

    def get(self, prop: int) -> float:
        return 0.0  # no frame rate: frames come at the camera's pace

    def release(self) -> None:
        if self._conn is not None:
            self._conn.close()
        self._conn = None
        self._resp = None

    def read(self) -> tuple[bool, np.ndarray | None]:
        """The next frame (BGR), or ``(False, None)`` with :attr:`error` set."""
        if self._resp is None:
            return False, None
        try:
            return True, self._frame()
        except (OSError, http.client.HTTPException, MjpegError) as exc:
            self.error = str(exc) if isinstance(exc, MjpegError) else \
                f"{type(exc).__name__}: {exc}"
            self.release()
            return False, None

    # -- parts ----------------------------------------------------------------------------
    def _fill(self) -> None:
        if self._resp is None:
            raise MjpegError("not connected")
        chunk = self._resp.read1(_CHUNK)
        if not chunk:
            raise MjpegError("the stream ended")
        self._buf += chunk

    def _until(self, token: bytes, limit: int, what: str) -> int:
        """Index of ``token`` in the buffer, reading at most ``limit`` bytes before it."""
        while True:
            i = self._buf.find(token)
            if i >= 0:
                return i
            if len(self._buf) > limit + len(token):
                raise MjpegError(f"{what} larger than {limit} bytes (setting "
                                 "DCHM_STREAM_MAX_PART_BYTES)")
            self._fill()

    def _frame(self) -> np.ndarray:
        cap = self.max_part_bytes
        i = self._until(self._marker, cap, "data before a part boundary")
        del self._buf[:i + len(self._marker)]
        j = self._until(b"\r\n\r\n", MAX_PART_HEADER_BYTES, "part headers")
        headers = _headers(bytes(self._buf[:j]))
        del self._buf[:j + 4]
        length = headers.get("content-length")
        if length is not None:
            if not length.isdigit() or int(length) > cap:
                raise MjpegError(f"part Content-Length {length[:20]!r} over the limit of "
                                 f"{cap} bytes (setting DCHM_STREAM_MAX_PART_BYTES)")
            n = int(length)
            while len(self._buf) < n:
                self._fill()
            data = bytes(self._buf[:n])
            del self._buf[:n]
        else:
            k = self._until(self._marker, cap, "a part")
            data = bytes(self._buf[:k]).rstrip(b"\r\n")
            del self._buf[:k]
        return self._decode(data)

    def _decode(self, data: bytes) -> np.ndarray:
        info = image_info(data)
        if info is None or info.format != "jpeg":
            raise MjpegError("a part is not a JPEG image")
        if self.max_pixels is not None and info.width * info.height > self.max_pixels:
            raise MjpegError(f"a JPEG part claims {info.width}x{info.height} pixels, more "
                             f"than the limit of {self.max_pixels} (setting max_image_pixels)")
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        if img is None:
            raise MjpegError("a JPEG part cannot be decoded")
        return img


def _headers(block: bytes) -> dict[str, Any]:
    out: dict[str, str] = {}
    for line in block.decode("latin-1").split("\r\n"):
        k, sep, v = line.partition(":")
        if sep:
            out[k.strip().lower()] = v.strip()
    return out
