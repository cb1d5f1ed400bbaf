"""``GET /health`` (liveness, models, queue), ``GET /ready`` (a slot is free) and
``GET /metrics`` (Prometheus text format)."""

from __future__ import annotations

import time

from fastapi import APIRouter, Request, Response
from fastapi.responses import JSONResponse

import dchm
from dchm.models import card_task

from ...metrics import CONTENT_TYPE_LATEST
from ...runtime import Runtime
from ...schemas import (
    HealthResponse,
    ModelFolder,
    ModelSummary,
    QueueStatus,
    ReadyResponse,
    SceneLearning,
)
from ..deps import RuntimeDep
from ..errors import error_responses

router = APIRouter(tags=["health"])


@router.get("/health", response_model=HealthResponse, summary="Liveness and loaded models")
def health(runtime: RuntimeDep, request: Request) -> HealthResponse:
    m = runtime.model
    note = runtime.model_error
    if m is None and note is None:
        note = "no ONNX depth model loaded; depth 'onnx' falls back to 'cardboard'"
    return HealthResponse(
        ready=runtime.admission.ready,
        version=dchm.__version__,
        model=ModelSummary(path=m.path, name=m.name, card=m.summary()) if m else None,
        models=ModelFolder(folder=str(runtime.models.folder),
                           available=runtime.models.available("depth"),
                           others={n: card_task(runtime.models.folder / f"{n}.json") or "?"
                                   for n in runtime.models.available()
                                   if n not in runtime.models.available("depth")},
                           loaded=sorted(runtime.models.loaded())),
        memory_mb=round(runtime.memory_bytes() / 2**20, 3),
        model_note=None if m else note,
        person_boxes=runtime.person_boxes,
        depth_default=runtime.depth_default,
        segmenter_default=runtime.settings.segmenter_default,
        method_default=runtime.settings.method_default,
        scenes=len(runtime.store),
        learning=_learning(runtime),
        queue=QueueStatus(**runtime.admission.snapshot()),
        uptime_s=round(time.time() - runtime.started, 3),
        streams=streams.summary() if (streams := getattr(request.app.state, "streams",
                                                         None)) else None,
    )


def _learning(runtime: Runtime) -> dict[str, SceneLearning]:
    """Per scene with a background model: its state and frame sets learned."""
    out: dict[str, SceneLearning] = {}
    for sid in runtime.store.ids():
        scene = runtime.store.get(sid)
        st = runtime.learning_state(scene) if scene is not None else None
        if st is not None:
            out[sid] = SceneLearning(state=st["state"], frames_seen=st["frames_seen"])
    return out


@router.get("/ready", response_model=ReadyResponse, summary="Readiness: a slot is free",
            responses={503: {"model": ReadyResponse, "description": "every slot is taken"},
                       **error_responses(401)})
def ready(runtime: RuntimeDep) -> JSONResponse:
    snap = runtime.admission.snapshot()
    body = ReadyResponse(ready=runtime.admission.ready, queue=QueueStatus(**snap))
    return JSONResponse(body.model_dump(), status_code=200 if body.ready else 503)


@router.get("/metrics", summary="Prometheus metrics (text exposition format)",
            response_class=Response, responses={
                200: {"content": {CONTENT_TYPE_LATEST: {"schema": {"type": "string"}}},
                      "description": "requests by route and status, latency per stage, "
                      "queue depth, refusals"}, **error_responses(401)})
def metrics(request: Request, runtime: RuntimeDep) -> Response:
    return Response(request.app.state.metrics.render(), media_type=CONTENT_TYPE_LATEST)
