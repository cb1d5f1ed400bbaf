"""Pydantic response models (``response_model`` on every route) and the error body."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from .choices import DepthKind, Method, Segmenter

__all__ = [
    "ErrorResponse",
    "HealthResponse",
    "ModelSummary",
    "ModelFolder",
    "QueueStatus",
    "CameraSummary",
    "SceneSummary",
    "SceneList",
    "ReadyResponse",
    "Detection",
    "DetectResponse",
    "LearningStatus",
    "SceneLearning",
]


class ErrorResponse(BaseModel):
    """Every 4xx/5xx answer: ``detail`` says what is wrong (camera names, sizes, ...)."""

    detail: str = Field(..., examples=["missing camera parts ['C3']; expected ['C1', 'C2', 'C3']"])


class ModelSummary(BaseModel):
    path: str
    name: str
    card: dict[str, Any] = Field(default_factory=dict, description="model card summary")


class ModelFolder(BaseModel):
    folder: str = Field(..., description="the service's model folder (models are chosen "
                        "from it by name)")
    available: list[str] = Field(..., description="depth models in the folder (with a "
                                 "depth card): what 'depth_model' may name")
    others: dict[str, str] = Field(default_factory=dict, description="the folder's other "
                                   "models and the task their card names (segmentation "
                                   "models: what 'segmentation_model' may name)")
    loaded: list[str] = Field(..., description="models loaded (each once, shared by scenes)")


class QueueStatus(BaseModel):
    workers: int = Field(..., description="detections that run at once")
    max_queue: int = Field(..., description="requests that may wait for a worker")
    in_flight: int
    running: int
    waiting: int
    served: int
    refused: int = Field(..., description="requests answered 503 since start")
    reading: int = Field(0, description="request bodies being read (before admission; "
                         "they hold no slot)")


class LearningStatus(BaseModel):
    """How far a scene's background model has learned its site
    (:class:`dchm.segmentation.LearningState`; docs/live-learning.md)."""

    state: Literal["warming_up", "ready", "fixed"] = Field(
        ..., description="warming_up: an online model still learning the empty site (answers "
        "may miss people or hold ghosts); ready: learned (registered backgrounds that adapt "
        "to the light are ready at once); fixed: registered backgrounds that do not adapt")
    frames_seen: int = Field(..., description="frame sets learned from (the fewest over the "
                             "cameras)")
    frames_needed: int = Field(..., description="frame sets of the warm-up "
                               "(segmentation.bg_warmup)")
    trusted: dict[str, float] = Field(
        ..., description="per camera, the fraction of its pixels whose background has been "
        "seen, as background, in at least segmentation.bg_trust_frames frames ([0, 1]; 1 for "
        "registered backgrounds)")


class SceneLearning(BaseModel):
    """A scene's learning state in ``/health``: small on purpose."""

    state: Literal["warming_up", "ready", "fixed"]
    frames_seen: int


class HealthResponse(BaseModel):
    status: Literal["ok"] = "ok"
    ready: bool = Field(..., description="a detection would be admitted now (a slot is "
                        "free); false while every slot is taken")
    version: str
    model: ModelSummary | None = Field(None, description="the default ONNX depth model, if any")
    models: ModelFolder
    memory_mb: float = Field(..., description="memory the scenes' and ad-hoc detectors keep "
                             "(estimate), MiB")
    model_note: str | None = Field(None, description="why no model is loaded, when none is")
    person_boxes: str | None = Field(None, description="the person-box model loaded for "
                                     "feet that masks lose (config box_feet), if any")
    depth_default: str = Field(..., description="depth provider for scenes that choose none")
    segmenter_default: str
    method_default: str
    scenes: int = Field(..., description="registered scenes")
    queue: QueueStatus
    uptime_s: float
    learning: dict[str, SceneLearning] = Field(
        default_factory=dict, description="per scene with a background model, its learning "
        "state and frame sets learned")
    streams: dict[str, Any] | None = Field(
        None, description="running streams: {active, streams: {scene: {state, frame_sets, "
        "skipped, cameras_down: {camera: state}, latency_ms}}}")


class CameraSummary(BaseModel):
    name: str
    width: int
    height: int
    center: list[float] = Field(..., description="camera centre in world metres [x, y, z]")
    has_background: bool


class SceneSummary(BaseModel):
    scene: str
    revision: int
    cameras: list[CameraSummary]
    ground: dict[str, list[float]] = Field(
        ..., description="{'x_range': [lo, hi], 'y_range': [lo, hi]}, metres")
    segmenter: Segmenter
    depth: DepthKind
    method: Method
    depth_model: str | None = Field(None, description="the scene's depth model (a name in "
                                    "the model folder); null = the service's default")
    segmentation_model: str | None = None
    config: dict[str, Any] = Field(default_factory=dict, description="DetectorConfig overrides")
    background: Literal["frames", "online", "none"] = Field(
        ..., description="frames = registered background frames; online = learned from posted "
        "frames; none = the segmenter needs no background")
    learning: LearningStatus | None = Field(
        None, description="the background model's learning state now (null for segmenters "
        "that do not learn)")
    learned_keys: dict[str, float] = Field(
        default_factory=dict, description="per order clock (timestamp, frame_set, "
        "stream:<n>), the key of the frame set learned last; an older or equal one is "
        "answered, not learned")


class Detection(BaseModel):
    """One person: built straight from :class:`dchm.pipeline.Detection` (attributes)."""

    model_config = ConfigDict(from_attributes=True)

    x: float = Field(..., description="ground position, metres")
    y: float = Field(..., description="ground position, metres")
    confidence: float
    views: list[str] = Field(..., description="cameras that see this person")


class DetectResponse(BaseModel):
    detections: list[Detection]
    timings_ms: dict[str, float] = Field(
        ..., description="per-stage milliseconds: decode, queue, the detector's stages, total")
    scene: str | None = Field(None, description="scene id, or null for an ad-hoc calibration")
    model: str | None = Field(None, description="depth model name when ONNX depth was used")
    segmenter: Segmenter
    depth: DepthKind
    method: Method
    cameras: list[str]
    frame_set: str | None = Field(None, description="the request's 'frame_set' field, echoed")
    timestamp: float | None = Field(
        None, description="the request's 'timestamp' field (seconds), echoed; else the time "
        "the service received the request (UNIX seconds)")
    learning: LearningStatus | None = Field(
        None, description="the scene's learning state after this frame set (null for "
        "segmenters that do not learn)")
    learned: bool = Field(False, description="whether the scene's model was let learn from "
                          "this frame set (a view almost all foreground, over "
                          "segmentation.bg_max_foreground, is still left out by the model)")
    not_learned: Literal["older", "repeat", "asked", "not_learning"] | None = Field(
        None, description="why not: older / repeat = its timestamp (or integer frame_set) is "
        "below / equal to the last learned one; asked = learn=false; not_learning = the scene "
        "does not learn (fixed backgrounds, given masks, YOLO-seg)")


class SceneList(BaseModel):
    scenes: list[str]


class ReadyResponse(BaseModel):
    ready: bool = Field(..., description="a detection would be admitted now")
    queue: QueueStatus
