"""``POST /detect``: one synchronized frame set in, people on the ground plane out.

Multipart body: one image part per camera, named after it, plus either a ``scene`` field
(a registered scene) or a ``calibration`` part (ad-hoc; then optional fields
``segmenter``, ``depth``, ``method`` and optional ``background_<camera>`` parts). Optional
per-camera ``mask_<camera>`` (16-bit PNG labels; the ``given`` segmenter) and
``depth_<camera>`` (16-bit PNG, millimetres; ``oracle`` depth, for evaluation) parts.

An ad-hoc calibration is served without scene state, except that the background segmenter
without background parts learns an online background model per calibration (cached by the
calibration's hash); register a scene with ``PUT /scenes/{id}`` for a lasting site.
"""

from __future__ import annotations

import time
from typing import Any

from fastapi import APIRouter, HTTPException, Request

from ...detection import UnknownScene, detect_parts
from ...events import pop_frame_set
from ...forms import DEPTHS, METHODS, SEGMENTERS
from ...schemas import Detection, DetectResponse, ErrorResponse
from ..deps import RuntimeDep, read_parts

router = APIRouter(tags=["detect"])

_DETECT_BODY: dict[str, Any] = {
    "requestBody": {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "properties": {
                        "scene": {"type": "string", "description": "a registered scene id"},
                        "calibration": {"type": "string", "description":
                                        "ad-hoc calibration JSON instead of a scene"},
                        "segmenter": {"type": "string", "enum": list(SEGMENTERS),
                                      "description": "ad-hoc calibration only"},
                        "depth": {"type": "string", "enum": list(DEPTHS),
                                  "description": "ad-hoc calibration only"},
                        "method": {"type": "string", "enum": list(METHODS),
                                   "description": "ad-hoc calibration only"},
                    },
                    "additionalProperties": {
                        "type": "string", "format": "binary",
                        "description": "<camera>: that camera's image (PNG/JPEG) of the frame "
                        "set; mask_<camera>: 16-bit PNG labels (segmenter 'given'); "
                        "depth_<camera>: 16-bit PNG z-depth in mm (depth 'oracle'); "
                        "background_<camera>: empty-site frame (ad-hoc calibration)",
                    },
                },
            },
        },
    }
}


@router.post(
    "/detect", response_model=DetectResponse, summary="Detect people in one frame set",
    openapi_extra=_DETECT_BODY,
    responses={
        404: {"model": ErrorResponse, "description": "unknown scene"},
        413: {"model": ErrorResponse, "description": "request body too large"},
        415: {"model": ErrorResponse, "description": "not a multipart body"},
        422: {"model": ErrorResponse, "description": "missing / extra cameras, undecodable "
              "image, size not matching the calibration, bad calibration JSON"},
        503: {"model": ErrorResponse, "description": "busy: queue full; see Retry-After",
              "headers": {"Retry-After": {"schema": {"type": "integer"},
                                          "description": "seconds to wait"}}},
    },
)
async def detect(request: Request, runtime: RuntimeDep) -> DetectResponse:
    t0 = time.perf_counter()
    received = time.time()
    parts = await read_parts(request, runtime.settings)
    frame_set, timestamp = pop_frame_set(parts, received)
    parse_ms = (time.perf_counter() - t0) * 1000.0
    try:
        result, queue_ms = await runtime.admission.run(detect_parts, runtime, parts)
    except UnknownScene as exc:
        raise HTTPException(404, str(exc)) from None
    timings = {"parse": round(parse_ms, 3), "queue": round(queue_ms, 3), **result.timings_ms,
               "total": round((time.perf_counter() - t0) * 1000.0, 3)}
    return DetectResponse(
        detections=[Detection(x=x, y=y, confidence=c, views=v)
                    for x, y, c, v in result.detections],
        timings_ms=timings, scene=result.scene, model=result.model,
        segmenter=result.segmenter, depth=result.depth, method=result.method,
        cameras=result.cameras, frame_set=frame_set, timestamp=timestamp)
