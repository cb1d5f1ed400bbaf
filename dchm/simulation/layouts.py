"""Site layouts: the ground area, the surveillance cameras and the static objects.

Cameras stand just outside the edges of the area, 2 to 3.5 m high (1.8 to 2.2 m with
``low_cameras``), spread evenly around its perimeter, each looking at a ground point inside
the area with a downward tilt. Each sees a part of the area, so most people are in a few
views, not all. Static objects (benches, pillars, planters, bins, kiosks) stand in the ring
between the area and the surrounding facades, clear of the cameras.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..calibration import Camera, GroundArea
from .config import SceneConfig

__all__ = ["site_area", "look_at", "make_cameras", "StaticBox", "make_objects", "OBJECT_KINDS"]

#: Ground areas (metres) of the layouts.
_AREAS = {
    "wildtrack": ((-3.0, 9.0), (-9.0, 27.0)),
    "multiviewx": ((0.0, 25.0), (0.0, 16.0)),
    "courtyard": ((0.0, 8.0), (0.0, 10.0)),
}

#: Object kinds: name -> (size x, size y, size z) metres (x, y swapped at random).
OBJECT_KINDS: dict[str, tuple[float, float, float]] = {
    "bench": (1.7, 0.5, 0.45),
    "pillar": (0.45, 0.45, 3.6),
    "planter": (1.0, 1.0, 0.7),
    "bin": (0.5, 0.5, 1.0),
    "kiosk": (2.4, 1.6, 2.6),
}
_OBJECT_CAMERA_CLEARANCE = 3.0  # metres between an object and a camera's foot point
_PERIMETER_SAMPLES = 96  # candidate camera spots around the area
_CAMERA_SPACING = 4.0  # metres between cameras when possible


def site_area(config: SceneConfig) -> GroundArea:
    """The ground area of the configured layout, metres."""
    xr, yr = _AREAS[config.layout]
    return GroundArea(xr, yr)


def look_at(center: np.ndarray, target: np.ndarray) -> np.ndarray:
    """World-to-camera rotation (3, 3) of a level camera at ``center`` looking at ``target``.

    Camera axes: x right, y down, z forward (OpenCV); no roll. Raises
    :class:`ValueError` when the view direction is vertical.
    """
    f = np.asarray(target, float) - np.asarray(center, float)
    f /= np.linalg.norm(f)
    r = np.cross(f, [0.0, 0.0, 1.0])
    n = np.linalg.norm(r)
    if n < 1e-6:
        raise ValueError("look_at: a camera cannot look straight up or down")
    r /= n
    d = np.cross(f, r)
    return np.stack([r, d, f])


def _perimeter_point(area: GroundArea, s: float) -> tuple[np.ndarray, np.ndarray]:
    """Point on the area boundary at arc length ``s`` (counter-clockwise from the min
    corner) and the outward unit normal there."""
    (x0, x1), (y0, y1) = area.x_range, area.y_range
    w, h = x1 - x0, y1 - y0
    s = s % (2 * (w + h))
    if s < w:
        return np.array([x0 + s, y0]), np.array([0.0, -1.0])
    s -= w
    if s < h:
        return np.array([x1, y0 + s]), np.array([1.0, 0.0])
    s -= h
    if s < w:
        return np.array([x1 - s, y1]), np.array([0.0, 1.0])
    s -= w
    return np.array([x0, y1 - s]), np.array([-1.0, 0.0])


def make_cameras(config: SceneConfig, area: GroundArea, rng: np.random.Generator,
                 ) -> list[Camera]:
    """Cameras ``C1..CN`` around ``area``, pinhole, no distortion.

    Each camera gets its own ground target: targets are stratified along the long axis of
    the area (one per camera, jittered) and drawn across the middle half of the short axis.
    The camera stands on the perimeter, ``camera_offset`` metres outside it, at a point
    ``look_distance`` metres from its target (and >= 4 m from the other cameras), mounted
    ``camera_height`` (or ``low_camera_height``) high. It faces its target with the target
    ``look_below`` half-heights below the image centre (a downward tilt). So each camera
    sees a part of the area and most people are in a few views, not all. ``K`` has
    ``fx = (W / 2) / tan(hfov / 2)``, ``fy = fx * pixel_aspect`` and the principal point at
    the exact image centre ``((W - 1) / 2, (H - 1) / 2)``.
    """
    (x0, x1), (y0, y1) = area.x_range, area.y_range
    w, h = x1 - x0, y1 - y0
    perim = 2 * (w + h)
    n = config.cameras
    heights = config.low_camera_height if config.low_cameras else config.camera_height
    cams: list[Camera] = []
    placed: list[np.ndarray] = []
    order = rng.permutation(n)
    for i in range(n):
        a = (order[i] + rng.uniform(0.2, 0.8)) / n
        b = rng.uniform(0.25, 0.75)
        target = np.array([x0 + a * w, y0 + b * h]) if w >= h else np.array(
            [x0 + b * w, y0 + a * h])
        s_all = np.linspace(0.0, perim, _PERIMETER_SAMPLES, endpoint=False) \
            + rng.uniform(0, perim / _PERIMETER_SAMPLES)
        offsets = rng.uniform(*config.camera_offset, _PERIMETER_SAMPLES)
        cand = []
        for s, off in zip(s_all, offsets, strict=True):
            p, normal = _perimeter_point(area, float(s))
            cand.append(p + normal * off)
        cand_a = np.array(cand)
        dist = np.linalg.norm(cand_a - target, axis=1)
        ok = (dist >= config.look_distance[0]) & (dist <= config.look_distance[1])
        if placed:
            sep = np.min(np.linalg.norm(cand_a[:, None] - np.array(placed)[None], axis=2), 1)
            ok &= sep >= _CAMERA_SPACING
        if np.any(ok):
            pick = int(rng.choice(np.flatnonzero(ok)))
        else:  # nothing at the right distance: the closest to it
            pick = int(np.argmin(np.abs(dist - np.mean(config.look_distance))))
        pos2 = cand_a[pick]
        placed.append(pos2)
        z = rng.uniform(*heights)
        hfov = math.radians(rng.uniform(*config.hfov_deg))
        fx = (config.width / 2) / math.tan(hfov / 2)
        fy = fx * config.pixel_aspect
        vfov = 2 * math.atan((config.height / 2) / fy)
        d = target - pos2
        az = math.atan2(d[1], d[0])
        tilt = math.atan(z / float(np.linalg.norm(d))) + config.look_below * vfov / 2
        fwd = np.array([math.cos(tilt) * math.cos(az), math.cos(tilt) * math.sin(az),
                        -math.sin(tilt)])
        C = np.array([pos2[0], pos2[1], z])
        R = look_at(C, C + fwd)
        K = np.array([[fx, 0.0, (config.width - 1) / 2],
                      [0.0, fy, (config.height - 1) / 2],
                      [0.0, 0.0, 1.0]])
        cams.append(Camera(f"C{i + 1}", config.width, config.height, K, np.zeros(5), R,
                           -R @ C))
    return cams


@dataclass(frozen=True)
class StaticBox:
    """An axis-aligned static object: ``lo``/``hi`` (3,) corners in metres, RGB albedo in
    [0, 1] and its kind name."""

    kind: str
    lo: tuple[float, float, float]
    hi: tuple[float, float, float]
    albedo: tuple[float, float, float]


def make_objects(config: SceneConfig, area: GroundArea, cameras: list[Camera],
                 rng: np.random.Generator) -> list[StaticBox]:
    """``config.objects`` boxes in the ring between the area (+ 1 m) and the facades
    (- 0.5 m), not overlapping each other and at least 3 m from any camera's foot point."""
    (x0, x1), (y0, y1) = area.x_range, area.y_range
    m = config.wall_margin
    kinds = list(OBJECT_KINDS)
    cam_xy = np.array([c.center[:2] for c in cameras])
    boxes: list[StaticBox] = []
    tries = 0
    while len(boxes) < config.objects and tries < 200 * max(1, config.objects):
        tries += 1
        kind = kinds[int(rng.integers(len(kinds)))]
        sx, sy, sz = OBJECT_KINDS[kind]
        if rng.random() < 0.5:
            sx, sy = sy, sx
        cx = rng.uniform(x0 - m + 0.5 + sx / 2, x1 + m - 0.5 - sx / 2)
        cy = rng.uniform(y0 - m + 0.5 + sy / 2, y1 + m - 0.5 - sy / 2)
        lo = np.array([cx - sx / 2, cy - sy / 2, 0.0])
        hi = np.array([cx + sx / 2, cy + sy / 2, sz])
        # Outside the walking area grown by 1 m.
        if lo[0] < x1 + 1.0 and hi[0] > x0 - 1.0 and lo[1] < y1 + 1.0 and hi[1] > y0 - 1.0:
            continue
        near = np.clip(cam_xy, lo[:2], hi[:2])
        if np.min(np.linalg.norm(near - cam_xy, axis=1)) < _OBJECT_CAMERA_CLEARANCE:
            continue
        if any(lo[0] < b.hi[0] + 0.3 and hi[0] > b.lo[0] - 0.3 and lo[1] < b.hi[1] + 0.3
               and hi[1] > b.lo[1] - 0.3 for b in boxes):
            continue
        albedo = tuple(float(v) for v in rng.uniform(0.2, 0.75, 3))
        boxes.append(StaticBox(kind, tuple(lo.tolist()), tuple(hi.tolist()), albedo))  # type: ignore[arg-type]
    return boxes
