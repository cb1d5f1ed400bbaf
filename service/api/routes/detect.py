"""``POST /detect``: one synchronized frame set in, people on the ground plane out.

Multipart body: one image part per camera, named after it, plus either a ``scene`` field
(a registered scene) or a ``calibration`` part (ad-hoc; then optional fields
``segmenter``, ``depth``, ``method``, ``depth_model`` and optional ``background_<camera>``
parts). Optional per-camera ``mask_<camera>`` (16-bit PNG labels; the ``given``
segmenter) and ``depth_<camera>`` (16-bit PNG, millimetres; ``oracle`` depth) parts.
Optional fields ``frame_set``, ``timestamp`` (echoed; they order the frame set for the
scene's learned state) and ``learn`` (``false``: answered, not learned from), see
:mod:`service.learning`.

The path: route -> :func:`~service.api.deps.read_parts` (the body was read whole by the
middleware) -> :func:`service.detection.detect_parts` in a worker thread (parse and
validate once, decode, detect) -> :class:`~service.schemas.DetectResponse`.
"""

from __future__ import annotations

import time
from typing import Any

from fastapi import APIRouter, Request

from ...choices import DEPTHS, METHODS, SEGMENTERS
from ...detection import detect_parts
from ...events import pop_frame_set
from ...learning import learn_request
from ...schemas import Detection, DetectResponse
from ..deps import RuntimeDep, read_parts
from ..errors import error_responses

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
                                        "ad-hoc calibration JSON (docs/calibration.md "
                                        "schema) instead of a scene"},
                        "segmenter": {"type": "string", "enum": list(SEGMENTERS),
                                      "description": "ad-hoc calibration only"},
                        "depth": {"type": "string", "enum": list(DEPTHS),
                                  "description": "ad-hoc calibration only"},
                        "method": {"type": "string", "enum": list(METHODS),
                                   "description": "ad-hoc calibration only"},
                        "depth_model": {"type": "string", "pattern": "^[A-Za-z0-9_-]{1,64}$",
                                        "description": "ad-hoc calibration only: a depth "
                                        "model of the service's model folder, by name"},
                        "frame_set": {"type": "string", "maxLength": 128, "description":
                                      "frame set id, echoed; an integer orders the frame "
                                      "set for learning when no timestamp is sent"},
                        "timestamp": {"type": "number", "description": "seconds; orders "
                                      "the frame set for learning (an older or repeated "
                                      "one is answered, not learned)"},
                        "learn": {"type": "boolean", "default": True, "description":
                                  "false: answer without learning from this frame set"},
                    },
                    "additionalProperties": {
                        "type": "string", "format": "binary",
                        "description": "<camera>: that camera's image (PNG/JPEG) of the frame "
                        "set; mask_<camera>: 16-bit PNG labels (segmenter 'given'); "
                        "depth_<camera>: 16-bit PNG z-depth in mm (depth 'oracle'); "
                        "background_<camera>: empty-site frame (ad-hoc calibration)",
                    },
                },
                "example": {"scene": "terrace", "C1": "<C1.jpg>", "C2": "<C2.jpg>"},
            },
        },
    }
}


@router.post(
    "/detect", response_model=DetectResponse, summary="Detect people in one frame set",
    openapi_extra=_DETECT_BODY,
    responses=error_responses(400, 401, 404, 408, 413, 415, 422, 429, 503, what={
        404: "unknown scene",
        422: "missing / extra cameras, undecodable or corrupt image, size not matching the "
             "calibration, bad calibration JSON, unknown model name"}),
)
async def detect(request: Request, runtime: RuntimeDep) -> DetectResponse:
    t0 = time.perf_counter()
    received = time.time()
    parts = await read_parts(request, runtime.settings)
    learn = learn_request(parts)  # frame_set / timestamp order it (service.learning)
    frame_set, timestamp = pop_frame_set(parts, received)
    parse_ms = (time.perf_counter() - t0) * 1000.0
    result, queue_ms = await runtime.admission.run(detect_parts, runtime, parts, learn)
    timings = {"parse": round(parse_ms, 3), "queue": round(queue_ms, 3), **result.timings_ms,
               "total": round((time.perf_counter() - t0) * 1000.0, 3)}
    metrics = getattr(request.app.state, "metrics", None)
    if metrics is not None:
        metrics.observe_stages(timings)
    return DetectResponse(
        detections=[Detection.model_validate(d) for d in result.detections],
        timings_ms=timings, scene=result.scene, model=result.model,
        segmenter=result.segmenter, depth=result.depth, method=result.method,
        cameras=result.cameras, frame_set=frame_set, timestamp=timestamp,
        learning=result.learning, learned=result.learned, not_learned=result.not_learned)
