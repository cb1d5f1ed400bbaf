"""Write a synthetic scene as a Wildtrack / MultiviewX-style folder (docs/ARCHITECTURE.md).

```
DIR/calibration.json  DIR/positions.json  DIR/scene.json  DIR/gt.txt
DIR/Image_subsets/C<k>/<frame:04d>.png (.jpg with jpeg_quality)
DIR/annotations_positions/<frame:05d>.json
DIR/depth/C<k>/<frame:04d>.png   DIR/masks/C<k>/<frame:04d>.png   DIR/background/C<k>.png
```
"""

from __future__ import annotations

import json
import logging
import shutil
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from ..geometry import in_image, project
from ..imageio import write_depth, write_image, write_label
from .config import SceneConfig, SimulationError
from .scene import Scene, SceneFrame, generate_scene

__all__ = ["SceneSummary", "annotations", "write_scene", "coverage", "OUTPUT_ENTRIES"]

log = logging.getLogger(__name__)

#: Everything ``write_scene`` creates at the top of its folder (and, with ``overwrite``,
#: the only entries it removes first).
OUTPUT_ENTRIES = ("calibration.json", "positions.json", "scene.json", "gt.txt",
                  "Image_subsets", "annotations_positions", "depth", "masks", "background",
                  "videos")
_COVERAGE_STEP = 0.25  # metres between the ground samples of the coverage figure


@dataclass(frozen=True)
class SceneSummary:
    """What :func:`write_scene` wrote.

    root: the folder. frames: frame sets written. people: people in the scene.
    annotated: (person, frame) pairs seen by at least one view (rows of ``gt.txt``).
    views_histogram: ``hist[k]`` = (person, frame) pairs seen by exactly k views.
    coverage: camera name -> fraction of the ground area inside its image.
    """

    root: Path
    frames: int
    people: int
    annotated: int
    views_histogram: list[int]
    coverage: dict[str, float]

    def text(self) -> str:
        """A one-paragraph human summary."""
        total = max(1, sum(self.views_histogram))
        parts = ", ".join(f"{k} views: {n} ({100 * n / total:.0f}%)"
                          for k, n in enumerate(self.views_histogram) if n)
        cov = ", ".join(f"{k} {100 * v:.0f}%" for k, v in self.coverage.items())
        return (f"Wrote {self.frames} frame sets of {self.people} people to {self.root}; "
                f"{self.annotated} person-frames annotated (seen by >= 1 view). "
                f"Views per person-frame: {parts or 'none'}. Ground area seen per camera: "
                f"{cov}.")


def coverage(scene: Scene) -> dict[str, float]:
    """Camera name -> fraction of the ground area (sampled every 0.25 m) in its image."""
    g = scene.calibration.ground
    xs = np.arange(g.x_range[0] + _COVERAGE_STEP / 2, g.x_range[1], _COVERAGE_STEP)
    ys = np.arange(g.y_range[0] + _COVERAGE_STEP / 2, g.y_range[1], _COVERAGE_STEP)
    gx, gy = np.meshgrid(xs, ys)
    pts = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], 1)
    out = {}
    for cam in scene.cameras:
        uv, z = project(pts, cam)
        out[cam.name] = float(np.mean(in_image(uv, cam) & (z > 0)))
    return out


def annotations(fr: SceneFrame, names: list[str]) -> list[dict[str, Any]]:
    """The Wildtrack/MultiviewX annotation list of a frame: people seen by >= 1 view, each
    ``{personID, positionID, views: [{viewNum, xmin, ymin, xmax, ymax}]}`` (-1 = unseen)."""
    out = []
    seen = fr.views_per_person()
    for p in np.flatnonzero(seen > 0):
        views = []
        for k, name in enumerate(names):
            b = fr.boxes[name][p]
            views.append({"viewNum": k, "xmin": int(b[0]), "ymin": int(b[1]),
                          "xmax": int(b[2]), "ymax": int(b[3])})
        out.append({"personID": int(p), "positionID": int(fr.position_ids[p]),
                    "views": views})
    return out


def _prepare(root: Path, overwrite: bool) -> None:
    if root.exists() and not root.is_dir():
        raise SimulationError(f"output {root} exists and is not a folder")
    if root.is_dir() and any(root.iterdir()):
        if not overwrite:
            raise SimulationError(
                f"output folder {root} is not empty (pass --overwrite)")
        for name in OUTPUT_ENTRIES:
            p = root / name
            if p.is_dir():
                shutil.rmtree(p)
            elif p.exists():
                p.unlink()
    root.mkdir(parents=True, exist_ok=True)


def _frames(scene: Scene, progress: bool) -> Iterator[SceneFrame]:
    it = scene.frames()
    if progress:
        return iter(tqdm(it, total=scene.config.frames, desc="simulate", unit="frame set"))
    return it


def _standing_span(scene: Scene, person: int) -> list[int] | None:
    """[first, last] frame (inclusive) of ``person``'s pause, or None if it never stands."""
    frames = np.flatnonzero(scene.trajectories.standing[:, person])
    return [int(frames[0]), int(frames[-1])] if frames.size else None


def write_scene(out_dir: str | Path, config: SceneConfig | None = None, *,
                overwrite: bool = False, progress: bool = False) -> SceneSummary:
    """Generate the scene of ``config`` (default :class:`SceneConfig()`) and write it.

    Raises :class:`SimulationError` when ``out_dir`` is a non-empty folder and
    ``overwrite`` is false. Same config -> byte-identical files.
    """
    config = config or SceneConfig()
    root = Path(out_dir)
    _prepare(root, overwrite)
    scene = generate_scene(config)
    names = scene.calibration.names
    scene.calibration.save(root / "calibration.json")
    scene.grid.save(root / "positions.json")
    for name in names:
        write_image(root / "background" / f"{name}.png", scene.background_image(name))
    ann_dir = root / "annotations_positions"
    ann_dir.mkdir(parents=True, exist_ok=True)
    ext = config.image_ext
    quality = config.jpeg_quality or 95
    n = config.people
    views = np.zeros((config.frames, n), np.int64)
    gt_rows: list[str] = []
    for fr in _frames(scene, progress):
        f = fr.frame
        for name in names:
            write_image(root / "Image_subsets" / name / f"{f:04d}{ext}", fr.images[name],
                        quality=quality)
            write_depth(root / "depth" / name / f"{f:04d}.png", fr.depths[name])
            write_label(root / "masks" / name / f"{f:04d}.png", fr.masks[name])
        ann = annotations(fr, names)
        (ann_dir / f"{f:05d}.json").write_text(json.dumps(ann, indent=1))
        views[f] = fr.views_per_person()
        for a in ann:
            x, y = fr.grid_positions[a["personID"]]
            gt_rows.append(f"{f:d} {x:.3f} {y:.3f}")
    (root / "gt.txt").write_text("".join(r + "\n" for r in gt_rows))
    hist = np.bincount(views.ravel(), minlength=len(names) + 1).tolist()
    cov = coverage(scene)
    summary = SceneSummary(root, config.frames, n, int(np.sum(views > 0)), hist, cov)
    meta = {
        "generator": "dchm.simulation",
        "config": config.to_dict(),
        "seed": config.seed,
        "cameras": names,
        "image_ext": ext,
        "objects": [{"kind": b.kind, "lo": list(b.lo), "hi": list(b.hi)} for b in scene.objects],
        "people": [{"personID": p, "height": round(float(scene.bodies.height[p]), 4),
                    "group": int(scene.bodies.group[p]),
                    "standing": _standing_span(scene, p),
                    "views_per_frame": views[:, p].tolist(),
                    "max_views": int(views[:, p].max(initial=0))} for p in range(n)],
        "summary": {"annotated_person_frames": summary.annotated,
                    "views_histogram": hist,
                    "coverage": {k: round(v, 4) for k, v in cov.items()},
                    "min_visible_pixels": config.visible_threshold},
    }
    (root / "scene.json").write_text(json.dumps(meta, indent=1))
    log.debug("%s", summary.text())
    return summary
