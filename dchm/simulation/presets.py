"""Named scenes for benches and tests (``dchm simulate --preset NAME``).

``cold-start``: the scene a background model learned online from frame 0 is benched on.
People are in view from the first frame, a third of them stand still for most of the
sequence (some since before it began, some stopping a few frames in), the light brightens
smoothly by a quarter with a slight warm shift, with mild sensor noise and exposure jitter.
A model that takes frame 0 as the empty site keeps the standing people in its background
and sees "ghosts" where they leave; one that adapts fast absorbs them. Everyone is visible
(4 cameras around the Wildtrack area, 12 people in 12 x 36 m). ``cold-start-tiny`` is the
same recipe small enough for unit tests (a few seconds to write).

``crossing``: the scene the tracker is benched on. A terrace-sized courtyard (8 x 10 m)
seen by 4 cameras from 3-5 m up, 8 people in clothes of different colours who cross each
other's paths, and a third of whom stop for 2-6 s. Frame sets are 0.4 s apart (frames in
steps of 10 of a 25 fps video). Their walk is as smooth as the people of real terrace
footage: a constant-velocity guess 1 s ahead misses by 0.4 m (median) against 0.35 m on
EPFL Terrace and 1.2 m with the generator's general-purpose walk, which turns harder.
``crossing-tiny`` is its unit-test variant.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from typing import Any

from .config import SceneConfig, SimulationError

__all__ = ["COLD_START", "COLD_START_TINY", "CROSSING", "CROSSING_TINY", "PRESETS",
           "cold_start_scene_config", "cold_start_tiny_config", "crossing_scene_config",
           "crossing_tiny_config", "preset_config"]

#: The cold-start bench scene: 4 cameras, 12 people (4 standing), 40 frame sets (20 s),
#: 480 x 270.
COLD_START = SceneConfig(
    layout="wildtrack",
    cameras=4,
    people=12,
    frames=40,
    width=480,
    height=270,
    seed=6,  # all 12 seen at frames 0, 20, 39; two of the four standing from frame 0
    pause_fraction=1 / 3,
    pause_frames=(30, 40),  # frame sets: stand for three quarters of the sequence or more
    pause_start=(-10, 8),  # about half already standing at frame 0
    light_drift=0.25,
    noise_sigma=2.0,
    exposure_jitter=0.03,
)

#: Its unit-test variant: 4 cameras, 6 people (2 standing), 12 frame sets, 240 x 136.
COLD_START_TINY = replace(
    COLD_START,
    people=6,
    frames=12,
    width=240,
    height=136,
    seed=2,  # every person seen in frames 0, 6 and 11; one standing from frame 0
    pause_frames=(9, 12),
    pause_start=(-3, 2),
)


#: The tracking bench scene: 4 cameras, 8 people (a third pause), 60 frame sets (24 s),
#: 480 x 270, courtyard layout.
CROSSING = SceneConfig(
    layout="courtyard",
    cameras=4,
    people=8,
    frames=60,
    frame_interval=0.4,
    width=480,
    height=270,
    seed=1,
    camera_height=(3.0, 5.0),
    look_distance=(5.0, 9.0),
    speed=(0.6, 1.3),
    turn_noise=0.2,
    max_turn_rate=0.6,
    steer_gain=1.0,
    edge_zone=0.8,
    pause_fraction=1 / 3,
    pause_frames=(5, 15),
    pause_start=(0, 45),
)

#: Its unit-test variant: 5 people, 16 frame sets, 240 x 136.
CROSSING_TINY = replace(CROSSING, people=5, frames=16, width=240, height=136,
                        pause_frames=(3, 6), pause_start=(0, 8))


def cold_start_scene_config(**overrides: Any) -> SceneConfig:
    """The cold-start bench scene (:data:`COLD_START`) with ``overrides`` (any
    :class:`SceneConfig` field) applied; bad fields raise :class:`SimulationError`."""
    return _with(COLD_START, overrides)


def cold_start_tiny_config(**overrides: Any) -> SceneConfig:
    """The small cold-start scene for unit tests (:data:`COLD_START_TINY`) with
    ``overrides`` applied."""
    return _with(COLD_START_TINY, overrides)


def crossing_scene_config(**overrides: Any) -> SceneConfig:
    """The tracking bench scene (:data:`CROSSING`) with ``overrides`` applied."""
    return _with(CROSSING, overrides)


def crossing_tiny_config(**overrides: Any) -> SceneConfig:
    """The small crossing scene for unit tests (:data:`CROSSING_TINY`)."""
    return _with(CROSSING_TINY, overrides)


#: Preset name (``--preset``) -> its config function.
PRESETS: dict[str, Callable[..., SceneConfig]] = {
    "cold-start": cold_start_scene_config,
    "cold-start-tiny": cold_start_tiny_config,
    "crossing": crossing_scene_config,
    "crossing-tiny": crossing_tiny_config,
}


def preset_config(name: str, **overrides: Any) -> SceneConfig:
    """The preset ``name`` (a key of :data:`PRESETS`) with ``overrides`` applied."""
    if name not in PRESETS:
        raise SimulationError(f"unknown scene preset {name!r}; known: {', '.join(PRESETS)}")
    return PRESETS[name](**overrides)


def _with(base: SceneConfig, overrides: dict[str, Any]) -> SceneConfig:
    try:
        return replace(base, **overrides)
    except TypeError as exc:  # a name that is no SceneConfig field
        raise SimulationError(f"scene preset: {exc}") from None
