"""Synthetic MultiviewX-like scenes with exact ground truth (``dchm simulate``).

Quick use::

    from dchm.simulation import SceneConfig, generate_scene, write_scene
    write_scene(tmp_path, SceneConfig(cameras=3, people=4, frames=2, width=240, height=135))
    scene = generate_scene(SceneConfig(seed=1))
    fr = scene.render(0)          # images, depths, masks, boxes, positions of frame 0

See :mod:`dchm.simulation.config` for every setting and docs/ARCHITECTURE.md for the
folder layout.
"""

from .config import LAYOUTS, SceneConfig, SimulationError
from .scene import GRID_CELL, Scene, SceneFrame, generate_scene, grid_shape
from .video import VIDEO_DIR, write_videos
from .writer import SceneSummary, annotations, coverage, write_scene

__all__ = [
    "LAYOUTS",
    "GRID_CELL",
    "SceneConfig",
    "SimulationError",
    "Scene",
    "SceneFrame",
    "SceneSummary",
    "generate_scene",
    "grid_shape",
    "annotations",
    "coverage",
    "write_scene",
    "VIDEO_DIR",
    "write_videos",
]
