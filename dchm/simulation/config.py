"""Settings of the synthetic scene generator, validated in one place.

Every number the generator uses is a named field here, with its unit. Defaults give a
Wildtrack-like site: 7 cameras around a 12 x 36 m area, 30 people, 960 x 540 renders,
frames 0.5 s apart (the public datasets are annotated at 2 fps).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, fields
from typing import Any, Literal

__all__ = ["SimulationError", "SceneConfig", "LAYOUTS", "MIN_IMAGE_SIDE"]

#: Site layouts the generator knows (see :mod:`dchm.simulation.layouts`).
LAYOUTS = ("wildtrack", "multiviewx", "courtyard")
#: Smallest accepted image side, pixels (smaller renders carry no usable geometry).
MIN_IMAGE_SIDE = 48
_REFERENCE_PIXELS = 960 * 540  # image area at which min_visible_pixels is counted


class SimulationError(ValueError):
    """Bad generator settings or an impossible scene; the message names the field."""


@dataclass(frozen=True)
class SceneConfig:
    """All settings of one synthetic scene.

    Site and cameras
    ----------------
    layout: ``"wildtrack"`` (12 x 36 m area, x in [-3, 9], y in [-9, 27]),
        ``"multiviewx"`` (25 x 16 m area, x in [0, 25], y in [0, 16]) or ``"courtyard"``
        (8 x 10 m, x in [0, 8], y in [0, 10]: a terrace-sized site that every camera of
        a few sees most of, where people pass close to each other).
    cameras: number of cameras (>= 2), placed around the edges of the area.
    width, height: image size, pixels.
    hfov_deg: horizontal field of view range, degrees (drawn per camera).
    pixel_aspect: fy / fx (1.0 = square pixels).
    camera_height: mounting height range, metres (2 to 3.5 m, surveillance-like).
    low_camera_height: height range used instead when ``low_cameras`` is on, metres.
    camera_offset: how far outside the area edge cameras stand, metres (range).
    look_distance: ground distance from a camera to the point it faces, metres (range).
    look_below: that point sits this many image half-heights below the image centre.
    objects: number of static background objects (benches, pillars, planters, kiosks).
    wall_margin: distance from the area edge to the surrounding facades, metres.
    wall_height: facade height, metres (above it: sky, depth 0).

    People and motion
    -----------------
    people: number of people (>= 0).
    frames: number of frame sets (>= 1), numbered from 0.
    frame_interval: time between frame sets, seconds.
    substeps: motion integration steps per frame interval.
    person_height: body height range, metres.
    width_scale: body width factor range (1 = average build).
    speed: walking speed range, metres / second.
    turn_noise: angular noise of the heading, rad / sqrt(s) (gentle turning).
    turn_time: relaxation time of the turning rate, seconds.
    max_turn_rate: the fastest a walker turns while steering, rad / s.
    edge_zone: walkers start turning inward this far from the area edge, metres.
    steer_gain: weight of the avoidance push against the current heading.
    min_separation: smallest distance between two people's centres, metres.
    avoid_radius: people steer away from others closer than this, metres.
    edge_margin: people keep their centre this far inside the area, metres.
    min_visible_pixels: a view "sees" a person (annotation box, view count) when at least
        this many of the person's pixels are visible in it, counted at 960 x 540 and scaled
        with the image area (at least 1; see :attr:`visible_threshold`); masks hold every
        visible pixel.

    Realism switches (all off by default)
    -------------------------------------
    shadows: cast sun shadows of people on the ground (darker, same chromaticity).
    shadow_strength: shadowed ground keeps this fraction of its brightness.
    exposure_jitter: per-camera per-frame gain drawn in ``[1 - j, 1 + j]`` (0 = off).
    noise_sigma: Gaussian sensor noise, 8-bit grey levels (0 = off).
    jpeg_quality: write frames as JPEG at this quality (None = lossless PNG).
    low_cameras: mount cameras low (``low_camera_height``), looking across the crowd.
    groups: people walk in dense clusters of ``group_size`` people.
    group_size: inclusive range of cluster sizes.
    group_spacing: distance between neighbours in a cluster, metres.

    Cold-start switches (all off by default; see docs/simulation.md)
    -----------------------------------------------------------------
    pause_fraction: fraction of the walkers (people, or clusters with ``groups``) that
        stand still once, in [0, 1]; ``round(pause_fraction * walkers)`` of them pause.
    pause_frames: inclusive range of a pause's length, frame sets (integers >= 1): the
        person stands at one spot in that many consecutive frame sets.
    pause_start: inclusive range of the frame index a pause starts at (integers). 0 =
        standing from the first frame; a negative start means the person has stood since
        before the recording began (standing at frame 0 for ``length + start`` frames).
    pause_sway_deg: a standing person's body slowly turns to and fro by up to this much,
        degrees (the ground position stays exactly fixed; 0 = frozen statue).
    light_drift: relative change of the scene brightness over the sequence: frame ``f``'s
        light gain runs smoothly (half cosine) from 1 at frame 0 to ``1 + light_drift`` at
        the last frame, the same curve in every camera, applied to the whole image before
        ``exposure_jitter`` and noise (0 = off; in (-1, 1]).
    light_tint: colour temperature shift that goes with the drift: red gains an extra
        ``light_tint * light_drift`` (relative) at the last frame and blue loses as much.
    light_spread: each camera's drift amplitude is ``light_drift`` times a factor drawn
        in ``[1 - s, 1 + s]`` (different white balance / exposure per camera), in [0, 1).

    grid_cell: positions grid cell, metres (positionIDs and ``gt.txt`` round to it).
    seed: the only source of randomness; the same seed gives identical output bytes.
    """

    layout: Literal["wildtrack", "multiviewx", "courtyard"] = "wildtrack"
    cameras: int = 7
    people: int = 30
    frames: int = 10
    width: int = 960
    height: int = 540
    seed: int = 0
    hfov_deg: tuple[float, float] = (50.0, 62.0)
    pixel_aspect: float = 1.0
    camera_height: tuple[float, float] = (2.0, 3.5)
    low_camera_height: tuple[float, float] = (1.8, 2.2)
    camera_offset: tuple[float, float] = (1.0, 2.5)
    look_distance: tuple[float, float] = (6.0, 11.0)
    look_below: float = 0.1
    objects: int = 8
    wall_margin: float = 7.0
    wall_height: float = 7.0
    frame_interval: float = 0.5
    substeps: int = 10
    person_height: tuple[float, float] = (1.5, 1.95)
    width_scale: tuple[float, float] = (0.85, 1.2)
    speed: tuple[float, float] = (1.0, 1.5)
    turn_noise: float = 0.5
    turn_time: float = 2.0
    max_turn_rate: float = 1.5
    edge_zone: float = 2.0
    steer_gain: float = 2.0
    min_separation: float = 0.5
    avoid_radius: float = 1.2
    edge_margin: float = 0.4
    min_visible_pixels: int = 20
    shadows: bool = False
    shadow_strength: float = 0.55
    exposure_jitter: float = 0.0
    noise_sigma: float = 0.0
    jpeg_quality: int | None = None
    low_cameras: bool = False
    groups: bool = False
    group_size: tuple[int, int] = (2, 5)
    group_spacing: float = 0.6
    pause_fraction: float = 0.0
    pause_frames: tuple[int, int] = (6, 20)
    pause_start: tuple[int, int] = (0, 4)
    pause_sway_deg: float = 2.0
    light_drift: float = 0.0
    light_tint: float = 0.2
    light_spread: float = 0.1
    grid_cell: float = 0.025

    def __post_init__(self) -> None:
        def bad(name: str, why: str) -> SimulationError:
            return SimulationError(f"scene config: {name} {why}, got {getattr(self, name)!r}")

        def is_int(v: Any) -> bool:
            return isinstance(v, int) and not isinstance(v, bool)

        if self.layout not in LAYOUTS:
            raise bad("layout", f"must be one of {', '.join(LAYOUTS)}")
        for name, lo in (("cameras", 2), ("people", 0), ("frames", 1), ("substeps", 1),
                         ("objects", 0), ("min_visible_pixels", 1)):
            v = getattr(self, name)
            if not is_int(v) or v < lo:
                raise bad(name, f"must be an integer >= {lo}")
        for name in ("width", "height"):
            v = getattr(self, name)
            if not is_int(v) or v < MIN_IMAGE_SIDE:
                raise bad(name, f"must be an integer >= {MIN_IMAGE_SIDE} pixels")
        if not is_int(self.seed) or self.seed < 0:
            raise bad("seed", "must be a non-negative integer")
        for name in ("hfov_deg", "camera_height", "low_camera_height", "camera_offset",
                     "person_height", "width_scale", "speed", "group_size", "look_distance"):
            v = getattr(self, name)
            if (not isinstance(v, tuple) or len(v) != 2 or not all(map(_finite, v))
                    or v[0] > v[1]):
                raise bad(name, "must be a (min, max) pair with min <= max")
        if not (1.0 < self.hfov_deg[0] and self.hfov_deg[1] < 150.0):
            raise bad("hfov_deg", "must lie in (1, 150) degrees")
        if self.camera_height[0] <= 0 or self.low_camera_height[0] <= 0:
            raise bad("camera_height", "must be positive")
        if self.person_height[0] <= 0.5 or self.person_height[1] > 2.5:
            raise bad("person_height", "must lie in (0.5, 2.5] metres")
        if self.width_scale[0] <= 0 or self.speed[0] < 0:
            raise bad("width_scale", "and speed must be positive")
        if self.group_size[0] < 1 or not all(is_int(v) for v in self.group_size):
            raise bad("group_size", "must be integers >= 1")
        for name in ("pixel_aspect", "wall_margin", "wall_height", "frame_interval",
                     "min_separation", "avoid_radius", "group_spacing", "turn_time",
                     "max_turn_rate", "edge_zone", "grid_cell"):
            v = getattr(self, name)
            if not _finite(v) or v <= 0:
                raise bad(name, "must be a positive number")
        if not -1.0 <= self.look_below <= 1.0:
            raise bad("look_below", "must lie in [-1, 1]")
        for name in ("turn_noise", "edge_margin", "noise_sigma", "exposure_jitter",
                     "steer_gain"):
            v = getattr(self, name)
            if not _finite(v) or v < 0:
                raise bad(name, "must be a non-negative number")
        if self.exposure_jitter >= 1.0:
            raise bad("exposure_jitter", "must be below 1")
        if not (0.0 < self.shadow_strength <= 1.0):
            raise bad("shadow_strength", "must lie in (0, 1]")
        if self.jpeg_quality is not None and (
                not is_int(self.jpeg_quality) or not 1 <= self.jpeg_quality <= 100):
            raise bad("jpeg_quality", "must be None or an integer in [1, 100]")
        if self.wall_margin <= self.camera_offset[1] + 1.0:
            raise bad("wall_margin", "must exceed the camera offset by more than 1 m")
        self._check_cold_start(bad, is_int)

    def _check_cold_start(self, bad: Callable[[str, str], SimulationError],
                          is_int: Callable[[Any], bool]) -> None:
        """Validate the pause and lighting-drift fields (see the class docstring)."""
        for name in ("pause_frames", "pause_start"):
            v = getattr(self, name)
            if (not isinstance(v, tuple) or len(v) != 2 or not all(map(is_int, v))
                    or v[0] > v[1]):
                raise bad(name, "must be a (min, max) pair of integers with min <= max")
        if self.pause_frames[0] < 1:
            raise bad("pause_frames", "must be at least 1 frame set")
        ranges: tuple[tuple[str, Callable[[float], bool], str], ...] = (
            ("pause_fraction", lambda v: 0.0 <= v <= 1.0, "[0, 1]"),
            ("pause_sway_deg", lambda v: 0.0 <= v <= 30.0, "[0, 30] degrees"),
            ("light_drift", lambda v: -1.0 < v <= 1.0, "(-1, 1]"),
            ("light_tint", lambda v: 0.0 <= v <= 1.0, "[0, 1]"),
            ("light_spread", lambda v: 0.0 <= v < 1.0, "[0, 1)"),
        )
        for name, inside, where in ranges:
            v = getattr(self, name)
            if not _finite(v) or not inside(float(v)):
                raise bad(name, f"must lie in {where}")

    @property
    def visible_threshold(self) -> int:
        """``min_visible_pixels`` scaled from 960 x 540 to this image size (>= 1 pixel)."""
        return max(1, round(self.min_visible_pixels * self.width * self.height
                            / _REFERENCE_PIXELS))

    @property
    def image_ext(self) -> str:
        """File extension of the frame images: ``.jpg`` when ``jpeg_quality`` is set."""
        return ".png" if self.jpeg_quality is None else ".jpg"

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict (tuples as lists)."""
        d = asdict(self)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> SceneConfig:
        """Inverse of :meth:`to_dict`; unknown keys raise :class:`SimulationError`."""
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise SimulationError(f"scene config: unknown fields {unknown}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


def _finite(v: Any) -> bool:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return False
    return f == f and abs(f) != float("inf")
