"""A small Python client for the detection service's HTTP API (``dchm serve``).

::

    from dchm.client import Client

    with Client("http://127.0.0.1:8000", token=None) as api:
        api.put_scene("site", calibration, backgrounds={"C1": rgb, ...}, depth_model="site")
        answer = api.detect("site", {"C1": jpeg_bytes, "C2": rgb_array, ...})
        for d in answer["detections"]: print(d["x"], d["y"])         # metres
        api.start_stream("site", {"C1": "rtsp://...", ...})
        for event in api.events("site", limit=10): print(event["tracks"])
        print(api.view_url("site"))                                   # the live page

Every call answers the route's JSON (a ``dict``) and raises :class:`ServiceError` (the
HTTP status, the service's ``detail``, a 503's ``Retry-After``) for a refusal and
:class:`ServiceUnreachable` when the service cannot be reached; it never retries (the
caller decides, as :func:`service.replay.replay` does). Images go as they are when given as
encoded PNG / JPEG bytes, RGB ``(H, W, 3) uint8`` arrays as PNG; masks as 16-bit PNG
labels; depth maps (metres) as 16-bit PNG millimetres.

It needs ``httpx`` (the ``service`` extra), imported when a client is made, and nothing
else of the service: no torch, no FastAPI.
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Mapping, Sequence
from typing import Any
from urllib.parse import quote

import numpy as np

from .imageio import DEPTH_PNG_SCALE, encode_image

__all__ = ["Client", "ClientError", "ServiceError", "ServiceUnreachable", "Part",
           "image_part", "label_part", "depth_part", "parse_sse"]

#: One file part of a multipart body: (file name, bytes, content type).
Part = tuple[str, bytes, str]


class ClientError(Exception):
    """Base of the client's errors."""


class ServiceError(ClientError, ValueError):
    """The service answered with an error status.

    status: the HTTP status; detail: the service's ``{"detail": ...}`` (or the body's start);
    retry_after: seconds a 503 asks to wait (``None`` otherwise).
    """

    def __init__(self, status: int, detail: str, retry_after: float | None = None) -> None:
        super().__init__(f"HTTP {status}: {detail}")
        self.status = status
        self.detail = detail
        self.retry_after = retry_after


class ServiceUnreachable(ClientError, ConnectionError):
    """No answer: connection refused, time-out, broken transfer."""


def _httpx() -> Any:
    try:
        import httpx
    except ImportError:  # pragma: no cover - the service extra brings it
        raise ImportError("dchm.client needs httpx: pip install 'dchm[service]' (or httpx)"
                          ) from None
    return httpx


def _png16(a: np.ndarray) -> bytes:
    """(H, W) values 0..65535 -> a 16-bit grey PNG."""
    import cv2

    ok, buf = cv2.imencode(".png", np.ascontiguousarray(a, np.uint16))
    if not ok:
        raise ValueError(f"cannot encode an array of shape {a.shape} as PNG")
    return buf.tobytes()


def image_part(name: str, image: bytes | np.ndarray | Part) -> Part:
    """A camera picture as a part: encoded bytes as they are (PNG or JPEG, told by their
    first bytes), an RGB ``(H, W, 3) uint8`` array as PNG, a ready :data:`Part` unchanged."""
    if isinstance(image, tuple):
        return image
    if isinstance(image, (bytes, bytearray, memoryview)):
        data = bytes(image)
        jpeg = data[:2] == b"\xff\xd8"
        return (f"{name}.{'jpg' if jpeg else 'png'}", data,
                "image/jpeg" if jpeg else "image/png")
    arr = np.asarray(image)
    if arr.dtype != np.uint8 or arr.ndim != 3 or arr.shape[2] != 3:
        raise ValueError(f"image {name!r}: expected bytes or an (H, W, 3) uint8 RGB array, "
                         f"got {arr.dtype} {arr.shape}")
    return (f"{name}.png", encode_image(arr, ".png"), "image/png")


def label_part(name: str, labels: np.ndarray) -> Part:
    """A ``(H, W)`` integer label image (0 = background) as a 16-bit PNG part."""
    arr = np.asarray(labels)
    if arr.ndim != 2 or arr.min(initial=0) < 0 or arr.max(initial=0) > 65535:
        raise ValueError(f"mask {name!r}: expected (H, W) labels 0..65535, got {arr.shape}")
    return (f"mask_{name}.png", _png16(arr), "image/png")


def depth_part(name: str, depth: np.ndarray) -> Part:
    """A ``(H, W)`` depth map in metres (0 or not finite = unknown) as a 16-bit PNG of
    millimetres."""
    d = np.asarray(depth, np.float64)
    if d.ndim != 2:
        raise ValueError(f"depth {name!r}: expected (H, W) metres, got {d.shape}")
    mm = np.rint(np.where(np.isfinite(d) & (d > 0), d, 0.0) * DEPTH_PNG_SCALE)
    return (f"depth_{name}.png", _png16(np.clip(mm, 0, 65535)), "image/png")


def parse_sse(lines: Iterator[str]) -> Iterator[tuple[str, dict[str, Any]]]:
    """Server-Sent Events from text lines: ``(event type, JSON data)`` per message;
    comments and messages without data (``retry:``) are passed over."""
    kind, data = "message", []
    for raw in lines:
        line = raw.rstrip("\r")
        if not line:
            if data:
                yield kind, json.loads("\n".join(data))
            kind, data = "message", []
        elif line.startswith("event:"):
            kind = line[6:].strip()
        elif line.startswith("data:"):
            data.append(line[5:].removeprefix(" "))
    if data:
        yield kind, json.loads("\n".join(data))


class Client:
    """The service at ``base_url`` (``http://host:port``).

    token: the service's bearer token (``DCHM_AUTH_TOKEN``), sent as ``Authorization``.
    timeout: seconds per request (connect, read, write). http: an ``httpx.Client`` to use
    instead of one made here (tests hand in FastAPI's ``TestClient``); its base URL,
    headers and time-outs are then its own.
    """

    def __init__(self, base_url: str = "http://127.0.0.1:8000", *, token: str | None = None,
                 timeout: float = 60.0, http: Any | None = None) -> None:
        self._httpx = _httpx()
        self._own = http is None
        if http is None:
            headers = {"Authorization": f"Bearer {token}"} if token else {}
            http = self._httpx.Client(base_url=base_url.rstrip("/"), timeout=timeout,
                                      headers=headers)
        elif token:
            http.headers["Authorization"] = f"Bearer {token}"
        self.http = http
        self.base_url = str(http.base_url).rstrip("/")

    # -- plumbing -------------------------------------------------------------------------
    def close(self) -> None:
        if self._own:
            self.http.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def request(self, method: str, url: str, **kw: Any) -> Any:
        """One request; the response when its status is below 400, else
        :class:`ServiceError`. Transport failures raise :class:`ServiceUnreachable`."""
        try:
            resp = self.http.request(method, url, **kw)
        except self._httpx.HTTPError as exc:
            raise ServiceUnreachable(f"cannot reach the service at {self.base_url}: "
                                     f"{type(exc).__name__}: {exc}") from None
        if resp.status_code >= 400:
            raise self._error(resp)
        return resp

    @staticmethod
    def _error(resp: Any) -> ServiceError:
        try:
            detail = str(resp.json().get("detail"))
        except (ValueError, AttributeError):
            detail = resp.text[:300]
        retry = resp.headers.get("retry-after")
        try:
            retry_s = float(retry) if retry is not None else None
        except ValueError:
            retry_s = None
        return ServiceError(resp.status_code, detail, retry_s)

    def _json(self, method: str, url: str, **kw: Any) -> dict[str, Any]:
        return self.request(method, url, **kw).json()

    @staticmethod
    def _sid(scene_id: str) -> str:
        return quote(scene_id, safe="")

    # -- service --------------------------------------------------------------------------
    def health(self) -> dict[str, Any]:
        """``GET /health``: status, models, queue counters, streams."""
        return self._json("GET", "/health")

    # -- scenes ---------------------------------------------------------------------------
    def put_scene(self, scene_id: str, calibration: Any,
                  backgrounds: Mapping[str, bytes | np.ndarray] | None = None, *,
                  segmenter: str | None = None, depth: str | None = None,
                  method: str | None = None, depth_model: str | None = None,
                  segmentation_model: str | None = None,
                  config: Mapping[str, Any] | None = None) -> dict[str, Any]:
        """``PUT /scenes/{id}``: register (or replace) a scene; its summary.

        calibration: a :class:`dchm.calibration.Calibration`, its JSON dict or JSON text.
        backgrounds: camera -> the empty site (RGB array or encoded image), all cameras or
        none. The choices left ``None`` are the service's defaults.
        """
        if hasattr(calibration, "to_json"):
            cal_text = calibration.to_json()
        elif isinstance(calibration, str):
            cal_text = calibration
        else:
            cal_text = json.dumps(calibration)
        data = {k: v for k, v in (("segmenter", segmenter), ("depth", depth),
                                  ("method", method), ("depth_model", depth_model),
                                  ("segmentation_model", segmentation_model)) if v is not None}
        if config is not None:
            data["config"] = json.dumps(dict(config))
        files: list[tuple[str, Part]] = [
            ("calibration", ("calibration.json", cal_text.encode(), "application/json"))]
        files += [(f"background_{n}", image_part(n, img))
                  for n, img in (backgrounds or {}).items()]
        return self._json("PUT", f"/scenes/{self._sid(scene_id)}", data=data, files=files)

    def get_scene(self, scene_id: str) -> dict[str, Any]:
        """``GET /scenes/{id}``: the scene summary (cameras, ground, choices)."""
        return self._json("GET", f"/scenes/{self._sid(scene_id)}")

    def delete_scene(self, scene_id: str) -> dict[str, Any]:
        return self._json("DELETE", f"/scenes/{self._sid(scene_id)}")

    def scenes(self) -> dict[str, Any]:
        """``GET /scenes``: the registered scene ids."""
        return self._json("GET", "/scenes")

    # -- detection ------------------------------------------------------------------------
    def detect(self, scene_id: str | None,
               images: Mapping[str, bytes | np.ndarray | Part] | Sequence[tuple[str, Part]],
               *, masks: Mapping[str, np.ndarray] | None = None,
               depths: Mapping[str, np.ndarray] | None = None,
               frame_set: str | None = None, timestamp: float | None = None,
               fields: Mapping[str, str] | None = None) -> dict[str, Any]:
        """``POST /detect``: one frame set; the answer (``detections`` with ``x``, ``y`` in
        metres, ``confidence``, ``views``; ``timings_ms``; ...).

        images: camera -> picture (see :func:`image_part`), or ready ``(field, part)``
        pairs. masks: camera -> labels (segmenter ``given``); depths: camera -> metres
        (depth ``oracle``). scene_id ``None``: an ad-hoc request whose ``calibration``
        part is among the pairs. fields: more form fields.
        """
        if isinstance(images, Mapping):
            files = [(n, image_part(n, img)) for n, img in images.items()]
        else:
            files = list(images)
        files += [(f"mask_{n}", label_part(n, m)) for n, m in (masks or {}).items()]
        files += [(f"depth_{n}", depth_part(n, d)) for n, d in (depths or {}).items()]
        data = dict(fields or {})
        if scene_id is not None:
            data["scene"] = scene_id
        if frame_set is not None:
            data["frame_set"] = str(frame_set)
        if timestamp is not None:
            data["timestamp"] = repr(float(timestamp))
        return self._json("POST", "/detect", data=data, files=files)

    # -- streams --------------------------------------------------------------------------
    def start_stream(self, scene_id: str, sources: Mapping[str, str],
                     options: Mapping[str, Any] | None = None) -> dict[str, Any]:
        """``POST /scenes/{id}/streams``: start reading the cameras (camera -> ``rtsp://``
        / ``http://`` URL, or a file name inside the service's ``DCHM_STREAM_FILES_DIR``);
        options: :class:`service.streams.StreamOptions` fields. The stream status."""
        body: dict[str, Any] = {"sources": dict(sources)}
        if options is not None:
            body["options"] = dict(options)
        return self._json("POST", f"/scenes/{self._sid(scene_id)}/streams", json=body)

    def stream_status(self, scene_id: str) -> dict[str, Any]:
        return self._json("GET", f"/scenes/{self._sid(scene_id)}/streams")

    def stop_stream(self, scene_id: str) -> dict[str, Any]:
        return self._json("DELETE", f"/scenes/{self._sid(scene_id)}/streams")

    def frame(self, scene_id: str, camera: str, frame_set: int | None = None) -> bytes:
        """A camera's JPEG of processed frame set ``frame_set`` (``None`` = the newest);
        :class:`ServiceError` 404 once the service no longer keeps that set."""
        params = {"fs": frame_set} if frame_set is not None else None
        return self.request("GET", f"/scenes/{self._sid(scene_id)}/streams/frames/"
                            f"{quote(camera, safe='')}.jpg", params=params).content

    def events(self, scene_id: str, *, limit: int | None = None,
               timeout: float | None = None) -> Iterator[dict[str, Any]]:
        """``GET /scenes/{id}/events``: each ``frameset`` answer as it comes, until the
        stream ends (an ``end`` message, yielded last), ``limit`` frame sets or ``timeout``
        seconds (the service closes the stream then)."""
        params = {k: v for k, v in (("limit", limit), ("timeout", timeout)) if v is not None}
        url = f"/scenes/{self._sid(scene_id)}/events"
        try:
            with self.http.stream("GET", url, params=params,
                                  timeout=self._httpx.Timeout(None, connect=10.0)) as resp:
                if resp.status_code >= 400:
                    resp.read()
                    raise self._error(resp)
                for kind, data in parse_sse(resp.iter_lines()):
                    if kind in ("frameset", "end"):
                        yield data
                    if kind == "end":
                        return
        except self._httpx.HTTPError as exc:
            raise ServiceUnreachable(f"event stream of {self.base_url}{url} broke off: "
                                     f"{type(exc).__name__}: {exc}") from None

    def view_url(self, scene_id: str) -> str:
        """The live page's address (add ``?token=...`` for a service with a token; the page
        takes it out of the address bar)."""
        return f"{self.base_url}/scenes/{self._sid(scene_id)}/view"
