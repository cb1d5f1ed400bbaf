"""``PUT /scenes/{id}``, ``GET /scenes/{id}``, ``GET /scenes``, ``DELETE /scenes/{id}``.

A scene is registered with a multipart body: a ``calibration`` JSON part (docs/calibration.md
schema), optional ``background_<camera>`` image parts (one per camera, or none), and
optional fields ``segmenter`` (background | given | onnx), ``depth`` (onnx | cardboard |
oracle), ``method`` (dchm | footpoint), ``depth_model`` (a model of the service's model
folder, by name), ``segmentation_model`` (segmenter onnx, by name) and ``config`` (JSON
DetectorConfig overrides; no field may name a file). A plain JSON body with the same keys
(``calibration`` and ``config`` as objects) is accepted too (no background frames then).
Registration is admitted like detection (the same slots) and checked before anything is
built: camera count, image sizes, memory the scene will keep.
"""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Request, Response
from fastapi import Path as PathParam

from ...choices import DEPTHS, METHODS, SEGMENTERS
from ...errors import ServiceInputError
from ...events import forget_stream_state
from ...forms import (
    Parts,
    check_background_parts,
    decode_images,
    parse_calibration,
    parse_choice,
    parse_config,
    parse_model_name,
    split_parts,
)
from ...runtime import Runtime
from ...schemas import CameraSummary, SceneList, SceneSummary
from ...state import SCENE_ID_PATTERN, SceneState
from ...validation import parse_json
from ..deps import RuntimeDep, StoreDep, read_parts
from ..errors import error_responses

router = APIRouter(prefix="/scenes", tags=["scenes"])

SceneId = Annotated[str, PathParam(pattern=SCENE_ID_PATTERN,
                                   description="1 to 64 of A-Z a-z 0-9 _ -")]

_NAME = {"type": "string", "pattern": "^[A-Za-z0-9_-]{1,64}$"}
_FIELDS: dict[str, Any] = {
    "segmenter": {"type": "string", "enum": list(SEGMENTERS)},
    "depth": {"type": "string", "enum": list(DEPTHS)},
    "method": {"type": "string", "enum": list(METHODS)},
    "depth_model": {**_NAME, "description": "a depth model of the service's model folder, by "
                    "name (default: the service's default model)"},
    "segmentation_model": {**_NAME, "description": "segmenter 'onnx': an ONNX segmentation "
                           "model of the model folder, by name"},
}
_CAL_EXAMPLE = {"units": "m", "ground": {"x_range": [0, 12], "y_range": [0, 36]},
                "cameras": [{"name": "C1", "width": 360, "height": 288,
                             "K": [[300, 0, 180], [0, 300, 144], [0, 0, 1]],
                             "dist": [0, 0, 0, 0, 0],
                             "R": [[1, 0, 0], [0, 0, -1], [0, 1, 0]], "t": [-6, 1.7, 2]}]}

_PUT_BODY: dict[str, Any] = {
    "requestBody": {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["calibration"],
                    "properties": {
                        "calibration": {"type": "string", "description":
                                        "calibration JSON (docs/calibration.md schema), "
                                        "field or file"},
                        **_FIELDS,
                        "config": {"type": "string",
                                   "description": "JSON DetectorConfig overrides (an object "
                                   "of sections; no field may name a file)"},
                    },
                    "additionalProperties": {
                        "type": "string", "format": "binary",
                        "description": "background_<camera>: empty-site frame of that camera",
                    },
                },
            },
            "application/json": {
                "schema": {
                    "type": "object",
                    "required": ["calibration"],
                    "additionalProperties": False,
                    "properties": {
                        "calibration": {"type": "object", "description": "calibration "
                                        "JSON, the schema of docs/calibration.md"},
                        **_FIELDS,
                        "config": {"type": "object", "description": "DetectorConfig "
                                   "overrides: {section: {field: value}}"},
                    },
                },
                "example": {"calibration": _CAL_EXAMPLE, "depth": "cardboard",
                            "segmenter": "background"},
            },
        },
    }
}


def scene_summary(state: SceneState, runtime: Runtime | None = None) -> SceneSummary:
    """The scene as ``GET /scenes/{id}`` shows it; with ``runtime``, its learning state now
    and the order keys learned last (:mod:`service.learning`)."""
    bgs = state.backgrounds or {}
    if bgs:
        background = "frames"
    elif state.segmenter == "background":
        background = "online"
    else:
        background = "none"
    cal = state.calibration
    return SceneSummary(
        scene=state.scene_id,
        revision=state.revision,
        cameras=[CameraSummary(name=c.name, width=c.width, height=c.height,
                               center=[round(float(v), 4) for v in c.center],
                               has_background=c.name in bgs) for c in cal.cameras],
        ground={"x_range": list(cal.ground.x_range), "y_range": list(cal.ground.y_range)},
        segmenter=state.segmenter, depth=state.depth, method=state.method,
        depth_model=state.depth_model, segmentation_model=state.segmentation_model,
        config=dict(state.config), background=background,
        learning=runtime.learning_state(state) if runtime is not None else None,
        learned_keys=runtime.learned_keys(state.scene_id) if runtime is not None else {},
    )


def _scene_from_parts(scene_id: str, parts: Parts, runtime: Runtime) -> SceneState:
    """Validate a multipart registration: every check first, then background decoding."""
    limits = runtime.settings
    cal_text = parts.text("calibration")
    if cal_text is None:
        raise ServiceInputError("missing part 'calibration' (calibration JSON)")
    cal = parse_calibration(cal_text, limits)
    choices = _choices({f: parts.text(f) for f in _FIELDS}, runtime)
    config = parse_config(parts.text("config"), limits)
    groups = split_parts(parts, cal.names, allowed_prefixes=("background_",))
    if groups["images"]:
        raise ServiceInputError(f"parts {sorted(groups['images'])} are camera images; a scene "
                                "takes background_<camera> parts")
    bg_parts = groups["background_"]
    check_background_parts(bg_parts, cal, limits)
    backgrounds = decode_images(bg_parts, cal, limits, "background_") if bg_parts else None
    return SceneState(scene_id=scene_id, calibration=cal, backgrounds=backgrounds,
                      config=config, **choices)


def _choices(fields: dict[str, Any], runtime: Runtime) -> dict[str, Any]:
    """The scene's segmenter / depth / method and model names, checked."""
    limits = runtime.settings
    depth_model = parse_model_name(fields.get("depth_model"), "depth_model")
    seg_model = parse_model_name(fields.get("segmentation_model"), "segmentation_model")
    seg = parse_choice(fields.get("segmenter"), "segmenter", SEGMENTERS) or \
        limits.segmenter_default
    if seg_model is not None and seg != "onnx":
        raise ServiceInputError(f"field 'segmentation_model' needs segmenter 'onnx', got "
                                f"{seg!r}")
    dep = runtime.resolve_depth(parse_choice(fields.get("depth"), "depth", DEPTHS), depth_model)
    meth = parse_choice(fields.get("method"), "method", METHODS) or limits.method_default
    return {"segmenter": seg, "depth": dep, "method": meth, "depth_model": depth_model,
            "segmentation_model": seg_model}


def _scene_from_json(scene_id: str, raw: bytes, runtime: Runtime) -> SceneState:
    limits = runtime.settings
    body = parse_json(raw, "body", max_depth=limits.max_json_depth)
    if not isinstance(body, dict):
        raise ServiceInputError(f"body: expected a JSON object, got {type(body).__name__}")
    unknown = set(body) - {"calibration", "config", *_FIELDS}
    if unknown:
        raise ServiceInputError(f"body: unknown fields {sorted(unknown)[:20]}")
    if "calibration" not in body:
        raise ServiceInputError("body: missing field 'calibration'")
    if not isinstance(body["calibration"], dict):
        raise ServiceInputError(f"field 'calibration': expected a JSON object, got "
                                f"{type(body['calibration']).__name__}")
    cal = parse_calibration(body["calibration"], limits)
    choices = _choices({f: body.get(f) for f in _FIELDS}, runtime)
    config = body.get("config")
    if config is not None and not isinstance(config, dict):
        raise ServiceInputError(f"field 'config': expected a JSON object, got "
                                f"{type(config).__name__}")
    return SceneState(scene_id=scene_id, calibration=cal, backgrounds=None,
                      config=parse_config(config, limits), **choices)


def _register(scene_id: str, runtime: Runtime, *, parts: Parts | None = None,
              raw: bytes | None = None) -> tuple[SceneState, bool]:
    """Parse, build and store (in a worker thread, under the admission limiter)."""
    state = (_scene_from_parts(scene_id, parts, runtime) if parts is not None
             else _scene_from_json(scene_id, raw or b"", runtime))
    existed = runtime.store.get(scene_id) is not None
    return runtime.register(state), existed


@router.put("/{scene_id}", response_model=SceneSummary, responses={
    201: {"model": SceneSummary, "description": "scene created"},
    **error_responses(400, 401, 408, 409, 413, 415, 422, 429, 503)},
    summary="Register (or replace) a scene", openapi_extra=_PUT_BODY)
async def put_scene(scene_id: SceneId, request: Request, response: Response,
                    runtime: RuntimeDep) -> SceneSummary:
    if request.headers.get("content-type", "").startswith("application/json"):
        raw = await request.body()
        limit = runtime.settings.max_field_bytes
        if len(raw) > limit:  # as bounded as a multipart field
            raise HTTPException(413, f"JSON body of {len(raw)} bytes is larger than the limit "
                                     f"of {limit} bytes (setting max_field_bytes)")
        (stored, existed), _ = await runtime.admission.run(
            lambda: _register(scene_id, runtime, raw=raw))
    else:
        parts = await read_parts(request, runtime.settings)
        (stored, existed), _ = await runtime.admission.run(
            lambda: _register(scene_id, runtime, parts=parts))
    response.status_code = 200 if existed else 201
    return scene_summary(stored, runtime)


@router.get("/{scene_id}", response_model=SceneSummary, responses=error_responses(401, 404),
            summary="A registered scene's summary and learning state")
def get_scene(scene_id: SceneId, runtime: RuntimeDep) -> SceneSummary:
    state = runtime.store.get(scene_id)
    if state is None:
        raise HTTPException(404, f"unknown scene {scene_id!r}; register it with PUT "
                                 "/scenes/{id}")
    return scene_summary(state, runtime)


@router.delete("/{scene_id}", response_model=SceneSummary,
               responses=error_responses(401, 404),
               summary="Forget a scene")
def delete_scene(scene_id: SceneId, runtime: RuntimeDep, request: Request) -> SceneSummary:
    state = runtime.store.get(scene_id)
    if state is None or not runtime.store.delete(scene_id):
        raise HTTPException(404, f"unknown scene {scene_id!r}")
    runtime.forget(scene_id)
    forget_stream_state(request.app, scene_id)
    return scene_summary(state)


@router.get("", response_model=SceneList, summary="Registered scene ids",
            responses=error_responses(401))
def list_scenes(store: StoreDep) -> SceneList:
    return SceneList(scenes=store.ids())
