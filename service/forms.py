"""Multipart parsing and validation of the service's requests (no HTTP types leak out).

Part names (DESIGN.md "Interfaces people expect"):

* ``<camera>``: one image part per camera, named after it (PNG, JPEG, ... as a file part);
* ``background_<camera>``: an empty-site frame (``PUT /scenes``, or ad-hoc ``POST /detect``);
* ``mask_<camera>``: a 16-bit PNG label image (0 = background) for the ``given`` segmenter;
* ``depth_<camera>``: a 16-bit PNG of z-depth in millimetres for ``oracle`` depth;
* fields ``scene``, ``calibration`` (JSON, as a field or a file part), ``segmenter``,
  ``depth``, ``method``, ``config`` (JSON DetectorConfig overrides), and on ``POST /detect``
  ``frame_set``, ``timestamp`` and ``learn`` (:mod:`service.learning`).

Every problem raises :class:`~service.runtime.ServiceInputError` with a message naming the
parts, the cameras and the expected versus received sizes; routes answer it with 422.
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Mapping
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dchm.calibration import Calibration, CalibrationError
from dchm.imageio import (
    DEPTH_PNG_SCALE,
    ImageDecodeError,
    decode_image,
    decode_label_png,
    image_info,
)
from dchm.models import valid_model_name

from .choices import DEPTHS, METHODS, SEGMENTERS
from .core.config import Settings
from .errors import ServiceInputError
from .validation import check_calibration, check_calibration_dict, check_config, parse_json

__all__ = [
    "RESERVED_FIELDS",
    "PREFIXES",
    "SEGMENTERS",
    "DEPTHS",
    "METHODS",
    "Parts",
    "parse_calibration",
    "check_camera_names",
    "check_parts",
    "check_background_parts",
    "split_parts",
    "decode_views",
    "decode_images",
    "DecodedViews",
    "parse_choice",
    "parse_config",
    "parse_model_name",
]

RESERVED_FIELDS = ("scene", "calibration", "segmenter", "depth", "method", "config",
                   "depth_model", "segmentation_model", "frame_set", "timestamp", "learn")
PREFIXES = ("background_", "mask_", "depth_")


@dataclass
class Parts:
    """A parsed multipart body: text fields and file parts (name -> bytes)."""

    fields: dict[str, str] = field(default_factory=dict)
    files: dict[str, bytes] = field(default_factory=dict)

    def text(self, name: str) -> str | None:
        """A part as text, whether it came as a form field or as a file part."""
        if name in self.fields:
            return self.fields[name]
        if name in self.files:
            try:
                return self.files[name].decode("utf-8")
            except UnicodeDecodeError:
                raise ServiceInputError(f"part {name!r}: not UTF-8 text") from None
        return None


def parse_calibration(text: str | bytes | Mapping[str, Any], limits: Settings) -> Calibration:
    """Calibration JSON (DESIGN.md schema) -> :class:`Calibration`; 422 message on failure.

    The raw JSON is checked first (nesting, number sizes, camera count, image sizes, types),
    so nothing large is built from a bad calibration; then values no real camera has.
    """
    if not isinstance(text, Mapping) and len(text) > limits.max_field_bytes:
        raise ServiceInputError(f"bad calibration: {len(text)} bytes, more than the limit of "
                                f"{limits.max_field_bytes} (setting max_field_bytes)")
    d = text if isinstance(text, Mapping) else parse_json(
        text, "bad calibration", max_depth=limits.max_json_depth)
    check_calibration_dict(d, max_cameras=limits.max_cameras,
                           max_image_pixels=limits.max_image_pixels)
    try:
        cal = Calibration.from_dict(d)
    except CalibrationError as exc:
        raise ServiceInputError(f"bad calibration: {exc}") from None
    except (TypeError, ValueError, OverflowError, KeyError, AttributeError, IndexError) as exc:
        raise ServiceInputError(f"bad calibration: {type(exc).__name__}: {exc}") from None
    check_camera_names(cal.names)
    check_calibration(cal)
    return cal


def check_camera_names(names: Iterable[str]) -> None:
    """Camera names must not collide with the reserved part names or prefixes."""
    bad = [n for n in names if n in RESERVED_FIELDS or n.startswith(PREFIXES)
           or any(p + n in RESERVED_FIELDS for p in PREFIXES)]
    if bad:
        raise ServiceInputError(
            f"bad calibration: camera names {bad} collide with reserved part names "
            f"{list(RESERVED_FIELDS)} (also with a prefix {list(PREFIXES)} before them)")


def parse_choice(value: object, name: str, options: tuple[str, ...]) -> str | None:
    if value is None or value == "":
        return None
    if not isinstance(value, str) or value not in options:
        raise ServiceInputError(f"field {name!r}: expected one of {list(options)}, got "
                                f"{str(value)[:80]!r}")
    return value


def parse_model_name(value: object, name: str) -> str | None:
    """A model *name* (``depth_model`` / ``segmentation_model``), never a path."""
    if value is None or value == "":
        return None
    if not valid_model_name(value):
        raise ServiceInputError(f"field {name!r}: {str(value)[:80]!r} is not a model name "
                                "(1 to 64 of A-Z a-z 0-9 _ -); models are chosen by name "
                                "from the service's model folder, never by path")
    return str(value)


def parse_config(text: str | Mapping[str, Any] | None, limits: Settings) -> dict[str, Any]:
    """DetectorConfig overrides (JSON text or an object) checked by :func:`check_config`."""
    if text is None or (isinstance(text, str) and text.strip() == ""):
        return {}
    d = text if not isinstance(text, str) else parse_json(
        text, "field 'config'", max_depth=limits.max_json_depth)
    return check_config(d, max_bg_history=limits.max_bg_history)


def split_parts(parts: Parts, cameras: list[str], *, allowed_prefixes: tuple[str, ...],
                ) -> dict[str, dict[str, bytes]]:
    """Group file parts by kind and check names against the calibration's cameras.

    Returns ``{"images": {cam: bytes}, "background_": {...}, "mask_": {...}, ...}``.
    Raises :class:`ServiceInputError` for unknown (extra) parts and camera images sent as
    plain text fields.
    """
    groups: dict[str, dict[str, bytes]] = {"images": {}, **{p: {} for p in allowed_prefixes}}
    extra: list[str] = []
    camset = set(cameras)
    for name, data in parts.files.items():
        if name in RESERVED_FIELDS:
            continue
        if name in camset:
            groups["images"][name] = data
            continue
        for prefix in allowed_prefixes:
            if name.startswith(prefix) and name[len(prefix):] in camset:
                groups[prefix][name[len(prefix):]] = data
                break
        else:
            extra.append(name)
    text_cams = sorted(n for n in parts.fields if n not in RESERVED_FIELDS
                       and (n in camset or n.startswith(PREFIXES)))
    if text_cams:
        raise ServiceInputError(f"parts {text_cams} came as text fields; send images as file "
                                "parts (with a filename)")
    extra += [n for n in parts.fields if n not in RESERVED_FIELDS]
    if extra:
        raise ServiceInputError(
            f"extra parts {sorted(extra)[:20]} match no camera of the calibration; cameras are "
            f"{cameras}" + (f", optional per-camera prefixes {list(allowed_prefixes)}"
                            if allowed_prefixes else ""))
    return groups


def _check_header(data: bytes, name: str, cal: Calibration, cam: str, limits: Settings,
                  *, labels: bool) -> None:
    c = cal.camera(cam)
    info = image_info(data) if data else None
    if not data:
        raise ServiceInputError(f"part {name!r}: empty")
    if info is None:
        raise ServiceInputError(f"part {name!r}: not a PNG or JPEG image ({len(data)} bytes)")
    if labels and (info.format != "png" or info.channels != 1 or info.bit_depth not in (8, 16)):
        raise ServiceInputError(f"part {name!r}: expected a one-channel 8- or 16-bit PNG, got "
                                f"{info.format} with {info.channels} channel(s) of "
                                f"{info.bit_depth} bits")
    if info.width * info.height > limits.max_image_pixels:
        raise ServiceInputError(
            f"part {name!r}: header says {info.width}x{info.height} pixels, more than the "
            f"limit of {limits.max_image_pixels} (setting max_image_pixels)")
    if (info.width, info.height) != (c.width, c.height):
        raise ServiceInputError(
            f"part {name!r}: image is {info.width}x{info.height} (W x H) but camera {cam!r} "
            f"is calibrated for {c.width}x{c.height}")


def check_parts(groups: Mapping[str, Mapping[str, bytes]], cal: Calibration, limits: Settings,
                *, need_masks: bool, need_depths: bool) -> None:
    """Everything that can be checked without decoding (DESIGN.md step 1): every camera
    has its image, the masks / depths the choices need are there, backgrounds come for all
    cameras or none, and every part's header has the calibrated size and an allowed format.
    """
    images = groups.get("images", {})
    missing = [c for c in cal.names if c not in images]
    if missing:
        raise ServiceInputError(
            f"missing camera parts {missing}; the calibration has cameras {cal.names}")
    mask_parts, depth_parts = groups.get("mask_", {}), groups.get("depth_", {})
    if need_masks:
        miss = [f"mask_{c}" for c in cal.names if c not in mask_parts]
        if miss:
            raise ServiceInputError(f"segmenter 'given' needs a mask part per camera; missing "
                                    f"{miss}")
    if need_depths:
        miss = [f"depth_{c}" for c in cal.names if c not in depth_parts]
        if miss:
            raise ServiceInputError(f"depth 'oracle' needs a depth part per camera; missing "
                                    f"{miss}")
    check_background_parts(groups.get("background_", {}), cal, limits)
    for cam, data in images.items():
        _check_header(data, cam, cal, cam, limits, labels=False)
    for prefix, group in (("mask_", mask_parts), ("depth_", depth_parts)):
        for cam, data in group.items():
            _check_header(data, prefix + cam, cal, cam, limits, labels=True)


def check_background_parts(bgs: Mapping[str, bytes], cal: Calibration, limits: Settings
                           ) -> None:
    """Background frames come for every camera or none, each with the calibrated size."""
    if not bgs:
        return
    miss = [f"background_{c}" for c in cal.names if c not in bgs]
    if miss:
        raise ServiceInputError(f"background frames must come for every camera or none; "
                                f"missing {miss}")
    for cam, data in bgs.items():
        _check_header(data, f"background_{cam}", cal, cam, limits, labels=False)


def _decode_labels(data: bytes, name: str, cal: Calibration, cam: str,
                   limits: Settings) -> np.ndarray:
    c = cal.camera(cam)
    try:
        return decode_label_png(data, name, size=(c.width, c.height),
                                max_pixels=limits.max_image_pixels)
    except ImageDecodeError as exc:
        raise ServiceInputError(f"part {exc}") from None


@dataclass
class DecodedViews:
    """A validated frame set: RGB images, optional label masks and depth maps, per camera.

    images: name -> (H, W, 3) uint8 RGB; masks: name -> (H, W) int32 labels;
    depths: name -> (H, W) float32 metres; backgrounds: name -> (H, W, 3) uint8 RGB.
    decode_ms: time spent decoding and validating.
    """

    images: dict[str, np.ndarray]
    masks: dict[str, np.ndarray] | None
    depths: dict[str, np.ndarray] | None
    backgrounds: dict[str, np.ndarray] | None
    decode_ms: float


_POOL: ThreadPoolExecutor | None = None


def _pool() -> ThreadPoolExecutor:
    """Threads for decoding the views of one request in parallel (OpenCV drops the GIL)."""
    global _POOL
    if _POOL is None:
        _POOL = ThreadPoolExecutor(max_workers=4, thread_name_prefix="dchm-decode")
    return _POOL


def decode_images(files: Mapping[str, bytes], cal: Calibration, limits: Settings,
                  prefix: str = "", factors: Mapping[str, int] | None = None,
                  parallel: bool = False) -> dict[str, np.ndarray]:
    """Decode RGB parts strictly (:func:`dchm.imageio.decode_image`), each checked against
    its camera's calibrated size from the header before decoding.

    ``factors``: camera -> decode at ``1 / factor`` of the calibrated size (default 1).
    """
    def one(cam: str) -> np.ndarray:
        c = cal.camera(cam)
        f = int((factors or {}).get(cam, 1))
        try:
            return decode_image(files[cam], f"part {prefix + cam!r}", size=(c.width, c.height),
                                max_pixels=limits.max_image_pixels, factor=f, strict=True)
        except ImageDecodeError as exc:
            raise ServiceInputError(str(exc)) from None

    names = list(files)
    if parallel and len(names) > 1:
        return dict(zip(names, _pool().map(one, names), strict=True))
    return {cam: one(cam) for cam in names}


def decode_views(groups: Mapping[str, Mapping[str, bytes]], cal: Calibration,
                 limits: Settings, *, factors: Mapping[str, int] | None = None
                 ) -> DecodedViews:
    """Decode a frame set that :func:`check_parts` accepted.

    ``factors``: camera -> the RGB views are returned at ``1 / factor`` of the calibrated
    size (see :func:`service.runtime.decode_factors`); masks and depth maps stay full size.
    A mask with more than ``max_mask_labels`` distinct labels is refused.
    """
    t0 = time.perf_counter()
    images = groups.get("images", {})
    imgs = decode_images({c: images[c] for c in cal.names}, cal, limits, factors=factors,
                         parallel=True)
    masks = depths = None
    mask_parts, depth_parts = groups.get("mask_", {}), groups.get("depth_", {})
    if mask_parts:
        masks = {}
        for cam, data in mask_parts.items():
            m = _decode_labels(data, f"mask_{cam}", cal, cam, limits)
            n = int(np.count_nonzero(np.bincount(m.ravel())[1:]))
            if n > limits.max_mask_labels:
                raise ServiceInputError(
                    f"part 'mask_{cam}': {n} distinct labels, more than the limit of "
                    f"{limits.max_mask_labels} (setting max_mask_labels)")
            masks[cam] = m.astype(np.int32)
    if depth_parts:
        depths = {}
        for cam, data in depth_parts.items():
            d = _decode_labels(data, f"depth_{cam}", cal, cam, limits)
            depths[cam] = d.astype(np.float32) / np.float32(DEPTH_PNG_SCALE)
    bgs = groups.get("background_", {})
    backgrounds = decode_images(bgs, cal, limits, "background_") if bgs else None
    return DecodedViews(imgs, masks, depths, backgrounds, (time.perf_counter() - t0) * 1000.0)
