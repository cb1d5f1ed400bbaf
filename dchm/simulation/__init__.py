"""Synthetic MultiviewX-like scenes with exact ground truth (``dchm simulate``).

Quick use::

    from dchm.simulation import SceneConfig, generate_scene, write_scene
    write_scene(tmp_path, SceneConfig(cameras=3, people=4, frames=2, width=240, height=135))
    scene = generate_scene(SceneConfig(seed=1))
    fr = scene.render(0)          # images, depths, masks, boxes, positions of frame 0

See :mod:`dchm.simulation.config` for every setting, docs/ARCHITECTURE.md for the folder
layout and docs/simulation.md for the cold-start scene (``cold_start_scene_config()``:
people standing from frame 0, lighting drift).
"""

from .config import LAYOUTS, SceneConfig, SimulationError
from .presets import (
    PRESETS,
    cold_start_scene_config,
    cold_start_tiny_config,
    crossing_scene_config,
    crossing_tiny_config,
    preset_config,
)
from .scene import GRID_CELL, Scene, SceneFrame, drift_gain, generate_scene, grid_shape
from .video import VIDEO_DIR, write_videos
from .writer import SceneSummary, annotations, coverage, write_scene

__all__ = [
    "LAYOUTS",
    "GRID_CELL",
    "SceneConfig",
    "SimulationError",
    "PRESETS",
    "cold_start_scene_config",
    "cold_start_tiny_config",
    "crossing_scene_config",
    "crossing_tiny_config",
    "preset_config",
    "Scene",
    "SceneFrame",
    "SceneSummary",
    "drift_gain",
    "generate_scene",
    "grid_shape",
    "annotations",
    "coverage",
    "write_scene",
    "VIDEO_DIR",
    "write_videos",
]
