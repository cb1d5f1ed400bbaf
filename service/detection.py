"""One frame set through the service's pipeline, without HTTP: parse once, then detect.

:func:`parse_detect` turns the parts of a ``POST /detect`` body (see :mod:`service.forms`
for the names) into a :class:`DetectRequest`, checking everything that needs no decoding
(scene or calibration, choices, part names, every header's format and size);
:func:`run_detect` decodes the views and runs the scene's detector; :func:`detect_parts`
is both. The route adds the transport (admission, worker thread, parse and queue timings).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from .errors import ServiceInputError, UnknownScene
from .forms import (
    DEPTHS,
    METHODS,
    SEGMENTERS,
    Parts,
    check_parts,
    decode_images,
    decode_views,
    parse_calibration,
    parse_choice,
    parse_model_name,
    split_parts,
)
from .learning import LearnRequest, learn_request
from .runtime import Runtime, run_detector
from .state import SceneState

if TYPE_CHECKING:
    import numpy as np

    from dchm.calibration import Calibration
    from dchm.pipeline import Detection

__all__ = ["UnknownScene", "DetectRequest", "FrameSetResult", "parse_detect", "run_detect",
           "detect_parts"]


@dataclass(frozen=True)
class DetectRequest:
    """A ``POST /detect`` body, validated: the scene (or ``None`` for an ad-hoc
    calibration), the calibration and choices that serve it, and the file parts grouped by
    kind (``images``, ``mask_``, ``depth_``, ``background_``), every header already checked;
    learn: its order key and ``learn`` field (:mod:`service.learning`)."""

    scene: SceneState | None
    calibration: Calibration
    segmenter: str
    depth: str
    method: str
    depth_model: str | None
    groups: dict[str, dict[str, bytes]]
    learn: LearnRequest = LearnRequest()


@dataclass
class FrameSetResult:
    """detections: the detector's (best first); timings_ms: decode + the detector's stages
    (its ``total`` renamed ``detector_total``); the choices that served it; masks: camera
    name -> the label image the detector segmented (processing resolution), not sent by
    the route; learning: the scene's learning state after this frame set (``None`` when its
    segmenter does not learn); learned / not_learned: whether this frame set was learned
    from, and why not (:data:`service.learning.NotLearned`)."""

    detections: list[Detection]
    timings_ms: dict[str, float]
    scene: str | None
    model: str | None
    segmenter: str
    depth: str
    method: str
    cameras: list[str]
    masks: dict[str, np.ndarray] = field(default_factory=dict)
    learning: dict[str, Any] | None = None
    learned: bool = False
    not_learned: str | None = None


def parse_detect(runtime: Runtime, parts: Parts,
                 learn: LearnRequest | None = None) -> DetectRequest:
    """Validate a ``POST /detect`` body without decoding any image.

    learn: the frame set's order key and ``learn`` wish (:mod:`service.learning`); default
    from the body's ``frame_set``, ``timestamp`` and ``learn`` fields.
    Raises :class:`UnknownScene` (404) and :class:`~service.errors.ServiceInputError` (422).
    """
    limits = runtime.settings
    learn = learn or learn_request(parts)
    scene_id = parts.text("scene")
    cal_text = parts.text("calibration")
    if scene_id and cal_text is not None:
        raise ServiceInputError("give either a 'scene' field or a 'calibration' part, not both")
    if scene_id:
        state = runtime.store.get(scene_id)
        if state is None:
            raise UnknownScene(f"unknown scene {scene_id[:64]!r}; register it with PUT "
                               f"/scenes/{{id}}")
        given = [f for f in ("segmenter", "depth", "method", "config", "depth_model",
                             "segmentation_model") if parts.text(f)]
        if given:
            raise ServiceInputError(f"fields {given} are set when the scene is registered "
                                    f"(PUT /scenes/{scene_id}), not per request")
        cal, seg, dep, meth = state.calibration, state.segmenter, state.depth, state.method
        depth_model = state.depth_model
        prefixes: tuple[str, ...] = ("mask_", "depth_")
    elif cal_text is not None:
        state = None
        cal = parse_calibration(cal_text, limits)
        seg = (parse_choice(parts.text("segmenter"), "segmenter", SEGMENTERS)
               or limits.segmenter_default)
        depth_model = parse_model_name(parts.text("depth_model"), "depth_model")
        dep = runtime.resolve_depth(parse_choice(parts.text("depth"), "depth", DEPTHS),
                                    depth_model)
        meth = (parse_choice(parts.text("method"), "method", METHODS)
                or limits.method_default)
        for f in ("config", "segmentation_model"):
            if parts.text(f):
                raise ServiceInputError(f"field {f!r} needs a registered scene "
                                        "(PUT /scenes/{id})")
        if seg == "onnx":
            raise ServiceInputError("segmenter 'onnx' needs a registered scene naming its "
                                    "'segmentation_model' (PUT /scenes/{id})")
        prefixes = ("mask_", "depth_", "background_")
    else:
        raise ServiceInputError("missing a 'scene' field (registered scene id) or a "
                                "'calibration' part")
    groups = split_parts(parts, cal.names, allowed_prefixes=prefixes)
    check_parts(groups, cal, limits, need_masks=seg == "given", need_depths=dep == "oracle")
    return DetectRequest(state, cal, seg, dep, meth, depth_model, groups, learn)


def run_detect(runtime: Runtime, req: DetectRequest) -> FrameSetResult:
    """Decode the views of a validated request and run the scene's (or an ad-hoc) detector."""
    limits, cal = runtime.settings, req.calibration
    groups = dict(req.groups)
    if req.scene is not None:
        prepared = runtime.detector_for(req.scene)
    else:
        bg_parts = groups.pop("background_", {})
        backgrounds = decode_images(bg_parts, cal, limits, "background_") if bg_parts else None
        prepared = runtime.adhoc_detector(cal, segmenter=req.segmenter, depth=req.depth,
                                          method=req.method, backgrounds=backgrounds,
                                          depth_model=req.depth_model)
    views = decode_views(groups, cal, limits, factors=prepared.factors)
    out = run_detector(prepared.detector, views.images, views.masks, views.depths,
                       prepared.lock, request=req.learn, order=prepared.order)
    timings = {"decode": round(views.decode_ms, 3)}
    for k, v in out.timings_ms.items():
        timings["detector_total" if k == "total" else k] = round(v, 3)
    return FrameSetResult(
        detections=out.detections, timings_ms=timings,
        scene=req.scene.scene_id if req.scene else None, model=prepared.model,
        segmenter=req.segmenter, depth=req.depth, method=req.method, cameras=cal.names,
        masks=out.masks, learning=out.learning, learned=out.learned,
        not_learned=out.not_learned)


def detect_parts(runtime: Runtime, parts: Parts,
                 learn: LearnRequest | None = None) -> FrameSetResult:
    """The whole of ``POST /detect`` but the transport: :func:`parse_detect` then
    :func:`run_detect`. The route runs it in a worker thread, and
    :class:`service.replay.LocalBackend` calls it in process, so both give the same answer
    for the same files; a stream passes its own order key as ``learn``."""
    return run_detect(runtime, parse_detect(runtime, parts, learn))
