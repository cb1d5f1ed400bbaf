"""Streams of a registered scene and their answers.

* ``POST /scenes/{id}/streams``: JSON ``{"sources": {"C1": "rtsp://...", ...},
  "options": {...}}`` (:class:`service.streams.StreamOptions`) starts reading the cameras;
  201 with the stream status. File sources are names inside ``DCHM_STREAM_FILES_DIR``.
* ``GET /scenes/{id}/streams``: the status (cameras' states, counts, latency).
* ``DELETE /scenes/{id}/streams``: stops it; the final status.
* ``GET /scenes/{id}/streams/frames/{camera}.jpg?fs=N``: a camera's frame of processed
  frame set N while it is one of the last 8 (404 after: never another set's frame; no
  ``fs`` = the newest), at most 640 px wide (the live page's tiles).
* ``GET /scenes/{id}/events``: Server-Sent Events, one ``frameset`` message per processed
  frame set (frame set id, timestamp, detections with track ids and their pixel positions
  per camera, tracks, per-stage timings, skipped count) and an ``end`` message when the
  stream stops. ``?limit=N`` closes after N frame sets, ``?timeout=S`` after S seconds.
  404 for a scene not registered; 503 past the subscriber caps (per scene and in all,
  ``DCHM_STREAM_MAX_SUBSCRIBERS*``), counted when the request comes.

URL sources must pass the operator's allow list (``DCHM_STREAM_ALLOW``,
:mod:`service.sources`); a started stream's definition is kept in the scene store, so a
restarted service starts it again.
"""

from __future__ import annotations

import asyncio
import time
from typing import Annotated, Any

import cv2
from fastapi import APIRouter, Body, HTTPException, Query, Request, Response
from fastapi import Path as PathParam
from fastapi.responses import StreamingResponse
from pydantic import BaseModel, Field

from ...events import EventBus, TooManySubscribers, format_sse
from ...schemas import ErrorResponse
from ...state import SCENE_ID_PATTERN
from ...streams import StreamConflict, StreamError, StreamManager
from ..errors import error_responses

router = APIRouter(prefix="/scenes", tags=["streams"])


class CameraStatus(BaseModel):
    source: str = Field(..., description="file or URL (a URL's password hidden)")
    state: str = Field(..., description="connecting | live | stalled | reconnecting | ended "
                       "| failed")
    frames_read: int
    frames_skipped: int = Field(..., description="dropped from a full buffer or passed over")
    reconnects: int
    buffered: int
    last_frame_age_s: float | None
    error: str | None


class StreamStatus(BaseModel):
    scene: str
    state: str = Field(..., description="starting | running | finished | stopped | failed")
    sync: str = Field(..., description="index (files) or time (live sources)")
    options: dict[str, Any]
    started: float = Field(..., description="UNIX time")
    frame_sets: int = Field(..., description="frame sets answered")
    skipped: int = Field(..., description="frame sets passed over (newest-set policy)")
    latency_ms: dict[str, float | None] = Field(
        ..., description="frame-to-answer p50 / p95 / max over the last 512 frame sets")
    cameras: dict[str, CameraStatus]
    cameras_down: list[str] = Field(..., description="cameras not live (ended files aside)")
    error: str | None

SceneId = Annotated[str, PathParam(pattern=SCENE_ID_PATTERN,
                                   description="1 to 64 of A-Z a-z 0-9 _ -")]
_ERRORS: dict[int | str, dict[str, Any]] = {
    **error_responses(401),
    404: {"model": ErrorResponse, "description": "unknown scene / no stream"},
    409: {"model": ErrorResponse, "description": "already streaming, too many streams, or "
          "the stream memory budget full"},
    422: {"model": ErrorResponse, "description": "bad sources or options (a URL not allowed, "
          "an option out of range)"},
}
#: What a body can add (the request edge: parse, size, time-out, bodies being read).
_BODY_ERRORS = {**_ERRORS, **error_responses(400, 408, 413, 429, 503)}


def _manager(request: Request) -> StreamManager:
    m = getattr(request.app.state, "streams", None)
    if m is None:
        raise HTTPException(503, "service is starting: streams not ready yet")
    return m


def _bus(request: Request) -> EventBus:
    b = getattr(request.app.state, "events", None)
    if b is None:
        raise HTTPException(503, "service is starting: events not ready yet")
    return b


@router.post("/{scene_id}/streams", status_code=201, responses=_BODY_ERRORS,
             response_model=StreamStatus,
             summary="Start reading a scene's cameras (video files or RTSP/HTTP URLs)")
def start_stream(
    scene_id: SceneId, request: Request,
    body: Annotated[dict[str, Any], Body(examples=[{
        "sources": {"C1": "rtsp://10.0.0.5/stream1", "C2": "http://10.0.0.6/video.mjpg"},
        "options": {"policy": "newest", "tolerance_s": 0.1}}])],
) -> dict[str, Any]:
    manager = _manager(request)
    extra = sorted(set(body) - {"sources", "options"})
    if extra:
        raise HTTPException(422, f"unknown keys {extra}; expected 'sources' and 'options'")
    try:
        session = manager.start(scene_id, body.get("sources") or {}, body.get("options"))
    except LookupError as exc:
        raise HTTPException(404, str(exc)) from None
    except StreamConflict as exc:
        raise HTTPException(409, str(exc)) from None
    except StreamError as exc:
        raise HTTPException(422, str(exc)) from None
    return session.status()


@router.get("/{scene_id}/streams", responses=_ERRORS, response_model=StreamStatus,
            summary="A scene's stream status")
def stream_status(scene_id: SceneId, request: Request) -> dict[str, Any]:
    session = _manager(request).get(scene_id)
    if session is None:
        raise HTTPException(404, f"scene {scene_id!r} has no stream; start one with POST "
                                 f"/scenes/{scene_id}/streams")
    return session.status()


@router.delete("/{scene_id}/streams", responses=_ERRORS, response_model=StreamStatus,
               summary="Stop a scene's stream")
def stop_stream(scene_id: SceneId, request: Request) -> dict[str, Any]:
    session = _manager(request).stop(scene_id)
    if session is None:
        raise HTTPException(404, f"scene {scene_id!r} has no stream")
    return session.status()


@router.get("/{scene_id}/streams/frames/{camera}.jpg", responses=_ERRORS,
            response_class=Response, summary="One camera's frame of a processed frame set")
def stream_frame(
    scene_id: SceneId, camera: str, request: Request,
    fs: Annotated[int | None, Query(description="that frame set's frame while it is one of "
                                    "the last 8 processed (404 after); none = the newest")
                  ] = None,
) -> Response:
    session = _manager(request).get(scene_id)
    img = session.frame_image(camera, fs) if session is not None else None
    if img is None:
        which = "yet" if fs is None else f"in frame set {fs} (only the last 8 are kept)"
        raise HTTPException(404, f"no processed frame of camera {camera!r} in scene "
                                 f"{scene_id!r} {which}")
    h, w = img.shape[:2]
    if w > 640:
        img = cv2.resize(img, (640, round(h * 640 / w)), interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR),
                           [cv2.IMWRITE_JPEG_QUALITY, 80])
    if not ok:
        raise HTTPException(500, "cannot encode the frame")
    return Response(buf.tobytes(), media_type="image/jpeg",
                    headers={"Cache-Control": "no-store"})


@router.get("/{scene_id}/events", summary="Server-Sent Events: one message per frame set",
            response_class=StreamingResponse, responses=error_responses(
                401, 404, 503, what={503: "too many event subscribers (of the scene, or in "
                                          "all); see Retry-After"}))
async def events(
    scene_id: SceneId, request: Request,
    limit: Annotated[int | None, Query(ge=1, description="close after N frame sets")] = None,
    timeout: Annotated[float | None, Query(gt=0, description="close after S seconds")] = None,
) -> StreamingResponse:
    bus = _bus(request)
    runtime = getattr(request.app.state, "runtime", None)
    if runtime is None or runtime.store.get(scene_id) is None:
        raise HTTPException(404, f"unknown scene {scene_id!r}; register it with PUT "
                                 f"/scenes/{scene_id}")
    try:
        sub = bus.reserve(scene_id)  # counted now: the cap holds for requests at once
    except TooManySubscribers as exc:
        raise HTTPException(503, f"busy: {exc}; retry later",
                            headers={"Retry-After": "5"}) from None

    async def gen():
        deadline = None if timeout is None else time.monotonic() + timeout
        sent = 0
        q = sub.queue
        try:
            yield "retry: 1000\n\n"
            last = bus.last.get(scene_id)
            if last is not None:  # the newest answer at once, so a page has something
                yield format_sse(last)
                sent += 1
            while limit is None or sent < limit:
                wait = 10.0 if deadline is None else min(10.0, deadline - time.monotonic())
                if wait <= 0:
                    break
                try:
                    ev = await asyncio.wait_for(q.get(), wait)
                except asyncio.TimeoutError:
                    if await request.is_disconnected():
                        break
                    yield ": keep-alive\n\n"
                    continue
                yield format_sse(ev)
                if ev.get("type") == "frameset":
                    sent += 1
        finally:
            sub.close()

    return _EventStream(gen(), sub, media_type="text/event-stream",
                        headers={"Cache-Control": "no-store", "X-Accel-Buffering": "no"})


class _EventStream(StreamingResponse):
    """An event stream that gives its subscriber place back however it ends (done, the
    client gone, cancelled), not when the garbage collector finds its generator."""

    def __init__(self, content: Any, sub: Any, **kw: Any) -> None:
        super().__init__(content, **kw)
        self._sub = sub

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        try:
            await super().__call__(scope, receive, send)
        finally:
            self._sub.close()
            aclose = getattr(self.body_iterator, "aclose", None)
            if aclose is not None:
                try:
                    await aclose()
                except RuntimeError:  # still running (cancelled mid-step): it ends itself
                    pass
