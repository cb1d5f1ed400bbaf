"""Input checks that run before anything is built or decoded (issue 11, findings 2-5, 7).

* :func:`parse_json`: JSON text -> object, refusing deep nesting, huge integer literals,
  NaN / Infinity and non-finite floats, with the field named (never a 500);
* :func:`check_calibration_dict` and :func:`check_calibration`: counts, sizes and values a
  real camera can have (the raw dict is checked before a :class:`Calibration` is built);
* :func:`check_config`: DetectorConfig overrides: no field may name a file (models come from
  the model folder by name), bounded ``bg_history``;
* :func:`scene_memory_bytes`: what a scene will keep, from its calibration alone.

Every refusal is a :class:`~service.runtime.ServiceInputError` (422) naming the field.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping
from typing import Any

import numpy as np

from dchm.calibration import Calibration

from .errors import ServiceInputError
from .state import MAX_NAME_CHARS, valid_name

__all__ = [
    "MAX_INT_DIGITS",
    "parse_json",
    "check_calibration_dict",
    "check_calibration",
    "check_config",
    "scene_memory_bytes",
]

#: Longest integer literal accepted in JSON (an int64 has 19 digits).
MAX_INT_DIGITS = 18
#: Config keys that would name a file: refused in a request (models are chosen by name).
_PATH_KEY = re.compile(r"(path|model|file|dir|folder)s?$", re.IGNORECASE)

#: Plausibility bounds a real camera and site stay within.
MAX_FOCAL_FACTOR = 100.0      # fx, fy <= 100 x the larger image side (a 0.6 degree view)
MAX_TRANSLATION_M = 100_000.0  # |t| <= 100 km
MAX_GROUND_EXTENT_M = 10_000.0  # each ground range <= 10 km wide, within 100 km of 0
MAX_DIST = 1_000.0              # |k1..k3|, |p1|, |p2|


def _parse_int(text: str) -> int:
    if len(text.lstrip("-")) > MAX_INT_DIGITS:
        raise ValueError(f"integer literal of {len(text)} digits (at most {MAX_INT_DIGITS})")
    return int(text)


def _parse_float(text: str) -> float:
    v = float(text)
    if not math.isfinite(v):
        raise ValueError(f"number {text[:40]} is out of range")
    return v


def _parse_constant(text: str) -> float:
    raise ValueError(f"{text} is not a number")


def _depth(obj: Any, limit: int) -> int:
    """Nesting depth of ``obj`` (iterative; stops once past ``limit``)."""
    deepest, stack = 0, [(obj, 1)]
    while stack:
        o, d = stack.pop()
        if isinstance(o, (dict, list)):
            deepest = max(deepest, d)
            if deepest > limit:
                return deepest
            children = o.values() if isinstance(o, dict) else o
            stack.extend((c, d + 1) for c in children if isinstance(c, (dict, list)))
    return deepest


def parse_json(text: str | bytes, field: str, *, max_depth: int = 16) -> Any:
    """JSON -> Python, or :class:`ServiceInputError` naming ``field`` and what is wrong.

    Refused: invalid JSON, nesting deeper than ``max_depth``, integer literals longer than
    :data:`MAX_INT_DIGITS` digits, NaN / Infinity and floats beyond the double range.
    """
    try:
        if isinstance(text, bytes):
            text = text.decode("utf-8")
        obj = json.loads(text, parse_int=_parse_int, parse_float=_parse_float,
                         parse_constant=_parse_constant)
    except RecursionError:
        raise ServiceInputError(f"{field}: JSON nested deeper than {max_depth} levels") from None
    except UnicodeDecodeError:
        raise ServiceInputError(f"{field}: not UTF-8 text") from None
    except json.JSONDecodeError as exc:
        raise ServiceInputError(f"{field}: not valid JSON ({exc})") from None
    except ValueError as exc:  # from the hooks
        raise ServiceInputError(f"{field}: {exc}") from None
    if _depth(obj, max_depth) > max_depth:
        raise ServiceInputError(f"{field}: JSON nested deeper than {max_depth} levels")
    return obj


def _finite_number(v: Any, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ServiceInputError(f"{where}: expected a number, got {type(v).__name__}")
    try:
        f = float(v)
    except OverflowError:
        raise ServiceInputError(f"{where}: number out of range") from None
    if not math.isfinite(f):
        raise ServiceInputError(f"{where}: number out of range")
    return f


def _numbers(v: Any, where: str, count: int | None = None) -> list[float]:
    """A flat or nested list of numbers (K, R, t, dist), each finite."""
    out: list[float] = []
    stack = [v]
    while stack:
        x = stack.pop()
        if isinstance(x, list):
            stack.extend(reversed(x))
        else:
            out.append(_finite_number(x, where))
    if count is not None and len(out) > count:
        raise ServiceInputError(f"{where}: expected at most {count} numbers, got {len(out)}")
    return out


def check_calibration_dict(d: Any, *, max_cameras: int, max_image_pixels: int) -> None:
    """Check a calibration's raw JSON before building it: types, camera count, sizes, and
    that every number is finite (so nothing overflows while it is built)."""
    if not isinstance(d, dict):
        raise ServiceInputError(f"bad calibration: expected a JSON object, got "
                                f"{type(d).__name__}")
    cams = d.get("cameras")
    if not isinstance(cams, list):
        raise ServiceInputError("bad calibration: field 'cameras' must be a list")
    if len(cams) > max_cameras:
        raise ServiceInputError(f"bad calibration: {len(cams)} cameras, more than the limit "
                                f"of {max_cameras} (setting max_cameras)")
    ground = d.get("ground")
    if isinstance(ground, dict):
        for key in ("x_range", "y_range"):
            if key in ground:
                _numbers(ground[key], f"bad calibration: ground.{key}", 2)
    for i, cam in enumerate(cams):
        if not isinstance(cam, dict):
            raise ServiceInputError(f"bad calibration: camera #{i}: expected an object, got "
                                    f"{type(cam).__name__}")
        name = cam.get("name")
        if name is not None and not valid_name(name):
            raise ServiceInputError(f"bad calibration: camera #{i}: name "
                                    f"{str(name)[:40]!r}{'...' if len(str(name)) > 40 else ''}"
                                    f" must be 1 to {MAX_NAME_CHARS} of A-Z a-z 0-9 _ - (camera "
                                    "names become part names, URL segments and labels)")
        where = f"bad calibration: camera {str(cam.get('name', f'#{i}'))[:64]!r}"
        for key, count in (("K", 9), ("R", 9), ("t", 3), ("dist", 5)):
            if key in cam and cam[key] is not None:
                _numbers(cam[key], f"{where}: field '{key}'", count)
        w, h = cam.get("width"), cam.get("height")
        for key, v in (("width", w), ("height", h)):
            if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
                raise ServiceInputError(f"{where}: field '{key}' must be a positive integer, "
                                        f"got {str(v)[:40]}")
        if w * h > max_image_pixels:
            raise ServiceInputError(f"{where}: {w}x{h} = {w * h} pixels, more than the limit "
                                    f"of {max_image_pixels} (setting max_image_pixels)")


def check_calibration(cal: Calibration) -> None:
    """Values no real camera or site has (fx = 1e308, a ground range of 1e308 m, ...)."""
    for cam in cal.cameras:
        where = f"bad calibration: camera {cam.name!r}"
        side = max(cam.width, cam.height)
        fx, fy, cx, cy = cam.K[0, 0], cam.K[1, 1], cam.K[0, 2], cam.K[1, 2]
        if max(fx, fy) > MAX_FOCAL_FACTOR * side:
            raise ServiceInputError(f"{where}: field 'K': focal length {max(fx, fy):.4g} px "
                                    f"is more than {MAX_FOCAL_FACTOR:g} x the image side {side}")
        if abs(cx) > 10 * side or abs(cy) > 10 * side or abs(cam.K[0, 1]) > MAX_FOCAL_FACTOR * side:
            raise ServiceInputError(f"{where}: field 'K': principal point ({cx:.4g}, {cy:.4g}) "
                                    f"or skew is far outside the image")
        if float(np.abs(cam.t).max()) > MAX_TRANSLATION_M:
            raise ServiceInputError(f"{where}: field 't': more than {MAX_TRANSLATION_M:g} m "
                                    "from the origin")
        if float(np.abs(cam.dist).max()) > MAX_DIST:
            raise ServiceInputError(f"{where}: field 'dist': coefficients beyond "
                                    f"+-{MAX_DIST:g}")
    for key, (lo, hi) in (("x_range", cal.ground.x_range), ("y_range", cal.ground.y_range)):
        if hi - lo > MAX_GROUND_EXTENT_M or max(abs(lo), abs(hi)) > 10 * MAX_GROUND_EXTENT_M:
            raise ServiceInputError(f"bad calibration: ground.{key} [{lo:g}, {hi:g}] is wider "
                                    f"than {MAX_GROUND_EXTENT_M:g} m or far from the origin")


def _walk_keys(d: Mapping[str, Any], prefix: str = ""):  # type: ignore[no-untyped-def]
    for k, v in d.items():
        name = f"{prefix}{k}"
        yield name, str(k), v
        if isinstance(v, Mapping):
            yield from _walk_keys(v, name + ".")


def check_config(config: Any, *, max_bg_history: int) -> dict[str, Any]:
    """DetectorConfig overrides from a request: a JSON object whose fields name no file.

    Models (depth and segmentation) are chosen by name from the service's model folder
    (``depth_model`` / ``segmentation_model``), so any field that would hold a path is
    refused, whatever its value; ``segmentation.bg_history`` is bounded.
    """
    if config is None:
        return {}
    if not isinstance(config, dict):
        raise ServiceInputError(f"field 'config': expected a JSON object, got "
                                f"{type(config).__name__}")
    for name, key, _ in _walk_keys(config):
        if _PATH_KEY.search(key):
            raise ServiceInputError(
                f"field 'config': {name!r} would name a file; a request never names a path: "
                "choose models by name with the 'depth_model' / 'segmentation_model' fields "
                "(models of the service's model folder)")
    seg = config.get("segmentation")
    if isinstance(seg, dict) and "bg_history" in seg:
        v = seg["bg_history"]
        if isinstance(v, int) and not isinstance(v, bool) and v > max_bg_history:
            raise ServiceInputError(f"field 'config': segmentation.bg_history {v} is more "
                                    f"than the limit of {max_bg_history} (setting "
                                    "max_bg_history)")
    return config


def scene_memory_bytes(cal: Calibration, *, backgrounds: bool, bg_history: int,
                       max_side: int) -> int:
    """What a scene's detector keeps, estimated from its calibration: background frames
    (RGB, full size) and, per camera at processing size, the online background history
    (RGB frames) plus the detector's per-camera maps (about 8 float32 planes)."""
    total = 0
    for cam in cal.cameras:
        s = min(1.0, max_side / max(cam.width, cam.height))
        pw, ph = max(1, round(cam.width * s)), max(1, round(cam.height * s))
        if backgrounds:
            total += cam.width * cam.height * 3 * 2  # the frames, and the fitted model
        else:
            total += bg_history * pw * ph * 3
        total += pw * ph * 4 * 8
    return int(total)
