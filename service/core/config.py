"""Service settings (pydantic-settings; environment prefix ``DCHM_``).

Every limit the service enforces is a field here, with its default and unit:

* ``max_request_bytes`` -> 413 (checked on ``Content-Length`` and while streaming the body);
* ``workers`` detections run at once (in a thread pool, so the event loop stays free);
* ``max_queue`` more may wait; beyond ``workers + max_queue`` in flight -> 503 with
  ``Retry-After: retry_after_s`` (scene registrations share these slots);
* ``body_timeout_s``: a body must arrive within this many seconds (else 408), and it is read
  whole *before* a detection slot is taken, so slow senders cannot hold slots;
* ``max_image_pixels`` (per image, checked from the PNG / JPEG header before decoding),
  ``max_cameras``, ``max_mask_labels``, ``max_bg_history``, ``max_scene_mb`` (memory a
  scene may keep) and ``max_total_scene_mb`` (all scenes and ad-hoc detectors together);
* ``model_dir``: the only folder models are loaded from, by name (no request names a path);
* ``auth_token``: when set, every route but ``/health`` needs ``Authorization: Bearer <token>``
  (the scheme in any case);
* ``max_reading_per_client`` (429), ``header_timeout_s`` (connection closed);
* ``state_dir``: where the scene registry is kept (SQLite), or memory only.

Stream limits (camera URL allow list, frame memory, time options, event subscribers) are
:class:`service.streams.StreamSettings` (``DCHM_STREAM_*``).
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Literal

from pydantic import Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from dchm.models import SHIPPED_MODELS_DIR as MODELS_DIR

from ..choices import DepthKind, Method, Segmenter

__all__ = ["Settings", "find_shipped_model", "MODELS_DIR"]

log = logging.getLogger(__name__)



def find_shipped_model(models_dir: Path = MODELS_DIR) -> Path | None:
    """The first ``models/*.onnx`` (sorted by name) with a depth model card beside it (cards
    that name another ``task``, such as the person-box detector, are skipped)."""
    if not models_dir.is_dir():
        return None
    for onnx in sorted(models_dir.glob("*.onnx")):
        card = onnx.with_suffix(".json")
        if card.is_file():
            try:
                data = json.loads(card.read_text())
            except (OSError, json.JSONDecodeError) as exc:
                log.warning("model card %s unreadable (%s); skipping %s", card, exc, onnx.name)
                continue
            if isinstance(data, dict) and data.get("task", "depth") != "depth":
                continue
            return onnx
    return None


class Settings(BaseSettings):
    """Service configuration; every field can be set as ``DCHM_<FIELD>`` in the environment."""

    model_config = SettingsConfigDict(env_prefix="DCHM_", extra="ignore")

    #: Address the service binds (``0.0.0.0`` in the image).
    host: str = "127.0.0.1"
    #: TCP port.
    port: int = Field(8000, ge=0, le=65535)
    #: ONNX depth model; ``None`` = the shipped one in ``models/`` if any.
    model_path: Path | None = None
    #: Load no depth model at all (``onnx`` depth then falls back to ``cardboard``).
    no_model: bool = False
    #: Depth provider for scenes that do not choose one; ``onnx`` falls back to
    #: ``cardboard`` when no model is loaded (``/health`` says so).
    depth_default: DepthKind = "onnx"
    #: Segmenter for scenes that do not choose one.
    segmenter_default: Segmenter = "background"
    #: Method (``dchm`` or the ``footpoint`` baseline) for scenes that do not choose one.
    method_default: Method = "dchm"
    #: Largest accepted request body, bytes (default 64 MiB); larger -> 413.
    max_request_bytes: int = Field(64 * 1024 * 1024, ge=1)
    #: Largest non-file form field (e.g. a calibration sent as text), bytes.
    max_field_bytes: int = Field(1024 * 1024, ge=1)
    #: Detections that run at the same time (worker threads; 2 = the cores of the target
    #: machine: about 10 % more frame sets per second than 1 with two clients).
    workers: int = Field(2, ge=1, le=64)
    #: Requests that may wait for a worker; beyond that -> 503 + Retry-After.
    max_queue: int = Field(4, ge=0, le=1024)
    #: Decode JPEG views straight at 1/2, 1/4 or 1/8 scale when the detector's processing
    #: resolution is that small anyway (same processing cameras, several times cheaper).
    reduced_decode: bool = True
    #: Seconds a client is told to wait before retrying after a 503.
    retry_after_s: int = Field(1, ge=0)
    #: Where the scene registry (scenes and stream definitions) is kept: a folder holding
    #: an SQLite database (``scenes.sqlite3``), written before each answer and read back on
    #: start; ``None`` or ``:memory:`` = memory only (lost on restart). ``dchm serve``
    #: defaults to ``./dchm-state``; ``create_app(Settings())`` (tests) to memory.
    state_dir: str | None = None
    #: Most scenes kept; registering one more is refused with 409.
    max_scenes: int = Field(256, ge=1)
    #: uvicorn log level (debug, info, warning, error).
    log_level: str = "info"
    #: The model folder: depth (and segmentation) models are loaded from here only, chosen
    #: by name (``<name>.onnx`` + card ``<name>.json``); default: the shipped ``models/``.
    model_dir: Path | None = None
    #: Seconds a request body may take to arrive (whole); slower -> 408. Bodies are read
    #: before a detection slot is taken.
    body_timeout_s: float = Field(30.0, gt=0, le=3600)
    #: Request bodies read at the same time (before admission); more -> 503. Bounds the
    #: memory that many slow uploads can hold (each up to ``max_request_bytes``).
    max_reading: int = Field(32, ge=1, le=4096)
    #: Most pixels of one image (camera view, background, mask, depth map; W x H), checked
    #: from the header before decoding; also the largest calibrated camera.
    max_image_pixels: int = Field(4096 * 3072, ge=1)
    #: Most cameras in one calibration.
    max_cameras: int = Field(16, ge=1, le=256)
    #: Most distinct person labels in one mask (``given`` segmenter).
    max_mask_labels: int = Field(1024, ge=1, le=65535)
    #: Largest ``segmentation.bg_history`` a scene may ask for (frames kept per camera).
    max_bg_history: int = Field(64, ge=1)
    #: Memory one scene (or ad-hoc detector) may keep: background frames plus the online
    #: background model's history, MiB (estimated from the calibration before building).
    max_scene_mb: float = Field(512.0, gt=0)
    #: Memory all scenes and ad-hoc detectors together may keep, MiB; beyond it -> 409.
    max_total_scene_mb: float = Field(4096.0, gt=0)
    #: Deepest JSON nesting accepted in a calibration or config (objects and arrays).
    max_json_depth: int = Field(16, ge=2, le=200)
    #: Optional bearer token: when set, every route but ``/health`` needs
    #: ``Authorization: Bearer <token>`` (401 otherwise). Unset: no authentication.
    auth_token: SecretStr | None = None
    #: Where the ONNX models run: ``cpu`` or ``cuda`` (needs ``onnxruntime-gpu`` in place
    #: of ``onnxruntime``; refused at start-up otherwise).
    device: Literal["cpu", "cuda"] = "cpu"
    #: One log line per request (method, path, status, bytes, ms; never the body).
    access_log: bool = True
    #: Request bodies one client (IP address) may have being read at once; more -> 429.
    #: Keeps one slow client from taking every ``max_reading`` place.
    max_reading_per_client: int = Field(8, ge=1, le=4096)
    #: Seconds a connection may take to send its request line and headers (a new one, or
    #: the next request on a kept-alive one) before it is closed.
    header_timeout_s: float = Field(10.0, gt=0, le=3600)

    @field_validator("model_path", "model_dir", "auth_token", "state_dir", mode="before")
    @classmethod
    def _empty_is_none(cls, v: object) -> object:
        return None if v == "" else v

    def resolved_model_dir(self) -> Path:
        """The model folder: ``model_dir`` if set, else the shipped models."""
        return Path(self.model_dir) if self.model_dir is not None else MODELS_DIR

    def resolved_model_path(self) -> Path | None:
        """The default model: ``model_path`` if given, else the first in the model folder."""
        if self.no_model:
            return None
        if self.model_path is not None:
            return Path(self.model_path)
        return find_shipped_model(self.resolved_model_dir())
