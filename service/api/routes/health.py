"""``GET /health``: liveness plus which model, segmenter and depth are in use."""

from __future__ import annotations

import time

from fastapi import APIRouter, Request

import dchm

from ...schemas import HealthResponse, ModelSummary, QueueStatus
from ..deps import RuntimeDep

router = APIRouter(tags=["health"])


@router.get("/health", response_model=HealthResponse, summary="Liveness and loaded models")
def health(runtime: RuntimeDep, request: Request) -> HealthResponse:
    m = runtime.model
    note = runtime.model_error
    if m is None and note is None:
        note = "no ONNX depth model loaded; depth 'onnx' falls back to 'cardboard'"
    return HealthResponse(
        version=dchm.__version__,
        model=ModelSummary(path=m.path, name=m.name, card=m.summary()) if m else None,
        model_note=None if m else note,
        depth_default=runtime.depth_default,
        segmenter_default=runtime.settings.segmenter_default,
        method_default=runtime.settings.method_default,
        scenes=len(runtime.store),
        queue=QueueStatus(**runtime.admission.snapshot()),
        uptime_s=round(time.time() - runtime.started, 3),
        streams=streams.summary() if (streams := getattr(request.app.state, "streams",
                                                         None)) else None,
    )
