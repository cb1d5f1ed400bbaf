"""A synthetic scene: site, cameras, people and their walk; frames rendered on demand."""

from __future__ import annotations

import logging
import math
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

from ..calibration import Calibration, Camera, GroundArea
from ..grid import PositionGrid
from .config import SceneConfig
from .layouts import StaticBox, make_cameras, make_objects, site_area
from .people import (
    Bodies,
    BodyParts,
    Pauses,
    Trajectories,
    body_parts,
    draw_pauses,
    make_bodies,
    simulate_walk,
)
from .render import (
    Background,
    Lighting,
    camera_rays,
    cast_shadows,
    finish_image,
    render_background,
    render_people,
)

__all__ = ["GRID_CELL", "SceneFrame", "Scene", "drift_gain", "generate_scene", "grid_shape"]

log = logging.getLogger(__name__)

#: Default position grid cell, metres (``SceneConfig.grid_cell``; Wildtrack / MultiviewX).
GRID_CELL = 0.025

# Independent random streams (``default_rng([seed, stream])``), so changing one part of
# the generator does not reshuffle the others and frames can be rendered in any order.
_STREAM_CAMERAS, _STREAM_OBJECTS, _STREAM_LIGHT, _STREAM_BODIES, _STREAM_WALK = 1, 2, 3, 4, 5
_STREAM_FRAME, _STREAM_PAUSES, _STREAM_DRIFT = 6, 7, 8


def grid_shape(area: GroundArea, cell: float = GRID_CELL) -> tuple[int, int]:
    """(nx, ny) cells of the positions grid covering ``area`` (origin = its min corner)."""
    w, h = area.size
    return int(math.ceil(w / cell - 1e-9)), int(math.ceil(h / cell - 1e-9))


@dataclass
class SceneFrame:
    """One rendered frame set.

    frame: frame number (from 0). images: camera name -> (H, W, 3) uint8 RGB.
    depths: name -> (H, W) float32 z-depth metres (0 = sky). masks: name -> (H, W) int32,
    person id + 1 (0 = not a person). boxes: name -> (P, 4) int (xmin, ymin, xmax, ymax),
    -1 where the view does not see that person. visible_pixels: name -> (P,) int.
    positions: (P, 2) float64 metres; grid_positions: (P, 2) metres rounded to the grid;
    position_ids: (P,) int positionIDs; radii: (P,) bounding radius of each body this frame
    (metres); tops: (P,) highest body point (metres).
    """

    frame: int
    images: dict[str, np.ndarray]
    depths: dict[str, np.ndarray]
    masks: dict[str, np.ndarray]
    boxes: dict[str, np.ndarray]
    visible_pixels: dict[str, np.ndarray]
    positions: np.ndarray
    grid_positions: np.ndarray
    position_ids: np.ndarray
    radii: np.ndarray
    tops: np.ndarray

    def views_per_person(self) -> np.ndarray:
        """(P,) how many views see each person (boxes not -1)."""
        if not self.boxes:
            return np.zeros(self.positions.shape[0], np.int64)
        return np.sum([b[:, 0] >= 0 for b in self.boxes.values()], axis=0).astype(np.int64)


@dataclass
class Scene:
    """Everything static about a scene, plus per-frame rendering.

    Built by :func:`generate_scene`. ``backgrounds[name]`` holds the empty site's render,
    z-depth (``inf`` on sky) and surface kinds per camera. ``pauses``: who stands still
    when (per walker); ``drift_scale[name]``: camera ``name``'s factor on ``light_drift``.
    """

    config: SceneConfig
    calibration: Calibration
    objects: list[StaticBox]
    lighting: Lighting
    bodies: Bodies
    trajectories: Trajectories
    backgrounds: dict[str, Background]
    pauses: Pauses
    drift_scale: dict[str, float]
    _rays: dict[str, tuple[np.ndarray, np.ndarray]] = field(repr=False)
    _planes: dict[str, np.ndarray] = field(repr=False)

    @property
    def cameras(self) -> tuple[Camera, ...]:
        return self.calibration.cameras

    @property
    def grid(self) -> PositionGrid:
        """The positions grid (``positions.json``): cells of ``config.grid_cell`` metres
        covering the ground area, origin at its min corner."""
        cell = self.config.grid_cell
        nx, ny = grid_shape(self.calibration.ground, cell)
        g = self.calibration.ground
        return PositionGrid(nx, ny, (g.x_range[0], g.y_range[0]), cell)

    def rays(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """Camera ``name``'s ray origin (3,) and (H, W, 3) float32 directions (camera-z
        component 1, so a hit parameter is a z-depth)."""
        return self._rays[name]

    def background_image(self, name: str) -> np.ndarray:
        """(H, W, 3) uint8 RGB of the empty site for camera ``name`` (no gain, no noise)."""
        return finish_image(self.backgrounds[name].rgb, 1.0, 0.0, None)

    def background_depth(self, name: str) -> np.ndarray:
        """(H, W) float32 z-depth of the empty site, metres (0 = sky)."""
        d = self.backgrounds[name].depth
        return np.where(np.isfinite(d), d, 0.0).astype(np.float32)

    def light_gain(self, frame: int, name: str) -> np.ndarray:
        """(3,) RGB gain of the lighting drift at ``frame`` in camera ``name`` (all 1 when
        ``light_drift`` is 0); exposure jitter comes on top of it."""
        return drift_gain(self.config, frame, self.drift_scale[name])

    def parts(self, frame: int) -> list[BodyParts]:
        """Ellipsoids of every person at ``frame``."""
        tr = self.trajectories
        return [body_parts(self.bodies, p, tr.positions[frame, p], float(tr.headings[frame, p]),
                           float(tr.phases[frame, p])) for p in range(len(self.bodies))]

    def render(self, frame: int) -> SceneFrame:
        """Render frame set ``frame`` (0 <= frame < config.frames) in every camera."""
        cfg = self.config
        if not 0 <= frame < cfg.frames:
            raise IndexError(f"frame {frame} outside 0..{cfg.frames - 1}")
        pos = self.trajectories.positions[frame]
        parts = self.parts(frame)
        radii = np.array([pt.horizontal_radius(pos[i]) for i, pt in enumerate(parts)])
        tops = np.array([pt.top() for pt in parts])
        people = [(i, parts[i], pos[i], float(radii[i]), float(tops[i]))
                  for i in range(len(parts))]
        rng = np.random.default_rng([cfg.seed, _STREAM_FRAME, frame])
        n = len(parts)
        images, depths, masks, boxes, visible = {}, {}, {}, {}, {}
        for cam in self.cameras:
            rays = self._rays[cam.name]
            bg = self.backgrounds[cam.name]
            layer = render_people(cam, rays, bg, people, self.lighting,
                                  self._planes[cam.name])
            if cfg.shadows:
                cast_shadows(cam, rays, bg, layer, people, self.lighting, cfg.shadow_strength)
            gain = 1.0 + rng.uniform(-cfg.exposure_jitter, cfg.exposure_jitter) \
                if cfg.exposure_jitter > 0 else 1.0
            if cfg.light_drift != 0:
                gain = gain * self.light_gain(frame, cam.name)
            images[cam.name] = finish_image(layer.rgb, gain, cfg.noise_sigma, rng)
            depths[cam.name] = np.where(np.isfinite(layer.depth), layer.depth, 0.0).astype(
                np.float32)
            masks[cam.name] = layer.labels
            bx = np.full((n, 4), -1, np.int64)
            cnt = np.zeros(n, np.int64)
            for pid, (v0, v1, u0, u1) in layer.windows.items():
                rr, cc = np.nonzero(layer.labels[v0:v1, u0:u1] == pid + 1)
                cnt[pid] = rr.size
                if rr.size >= cfg.visible_threshold:
                    bx[pid] = (u0 + cc.min(), v0 + rr.min(), u0 + cc.max(), v0 + rr.max())
            boxes[cam.name] = bx
            visible[cam.name] = cnt
        grid = self.grid
        # Positions stay >= edge_margin inside the area, so the nearest cell is in the grid.
        ij = np.clip(np.rint(grid.to_cells(pos)).astype(np.int64), 0,
                     [grid.nx - 1, grid.ny - 1]) if n else np.zeros((0, 2), np.int64)
        pids = ij[:, 0] + grid.nx * ij[:, 1]
        grid_xy = grid.to_xy(pids) if n else np.zeros((0, 2))
        return SceneFrame(frame, images, depths, masks, boxes, visible, pos.copy(), grid_xy,
                          pids, radii, tops)

    def frames(self) -> Iterator[SceneFrame]:
        """Render every frame set in order."""
        for f in range(self.config.frames):
            yield self.render(f)


def drift_gain(config: SceneConfig, frame: int, scale: float = 1.0) -> np.ndarray:
    """(3,) RGB light gain of ``frame`` under ``config.light_drift`` times ``scale``.

    The brightness runs along a half cosine, 1 at frame 0 to ``1 + drift`` at the last
    frame (flat at both ends, monotonic); red and blue part by ``light_tint * drift``
    relative (warmer light when brightening, cooler when darkening).
    """
    drift = config.light_drift * scale
    if config.frames < 2 or drift == 0:
        return np.ones(3)
    s = 0.5 - 0.5 * math.cos(math.pi * frame / (config.frames - 1))
    tint = config.light_tint * drift * s
    return (1.0 + drift * s) * np.array([1.0 + tint, 1.0, 1.0 - tint])


def generate_scene(config: SceneConfig) -> Scene:
    """Build a scene: cameras, objects, lighting, people and their walk, and each camera's
    empty-site render. Frames are rendered lazily by :meth:`Scene.render` /
    :meth:`Scene.frames`. Deterministic in ``config.seed``."""
    seed = config.seed

    def rng(stream: int) -> np.random.Generator:
        return np.random.default_rng([seed, stream])

    area = site_area(config)
    cams = make_cameras(config, area, rng(_STREAM_CAMERAS))
    calib = Calibration(tuple(cams), area)
    objects = make_objects(config, area, cams, rng(_STREAM_OBJECTS))
    lighting = Lighting.random(rng(_STREAM_LIGHT))
    bodies = make_bodies(config, rng(_STREAM_BODIES))
    walkers = int(bodies.group.max()) + 1 if len(bodies) else 0
    pauses = draw_pauses(config, walkers, rng(_STREAM_PAUSES))
    walk = simulate_walk(config, bodies, area, rng(_STREAM_WALK), pauses)
    spread = config.light_spread
    drift_scale = dict(zip([c.name for c in cams], (1.0 + rng(_STREAM_DRIFT).uniform(
        -spread, spread, len(cams))).tolist(), strict=True))
    rays = {c.name: camera_rays(c) for c in cams}
    bgs = {c.name: render_background(c, area, objects, lighting, config.wall_margin,
                                     config.wall_height, rays[c.name]) for c in cams}
    log.debug("scene: %d cameras, %d people, %d frames", len(cams), len(bodies), config.frames)
    planes = {k: np.ascontiguousarray(np.moveaxis(d, 2, 0)) for k, (_, d) in rays.items()}
    return Scene(config, calib, objects, lighting, bodies, walk, bgs, pauses, drift_scale,
                 rays, planes)
