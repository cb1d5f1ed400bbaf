"""Background frames from a recording with people in it (no empty frames needed).

:func:`backgrounds_from_footage` takes up to ``max_frames`` evenly spaced frames per camera
and keeps, per pixel, the colour most of them agree on
(:func:`dchm.segmentation.consensus_background`): the floor only has to be the most common
colour at each pixel, not the majority. :func:`write_backgrounds` saves them as
``<camera>.png``, the form a dataset's ``background/`` folder holds
(:meth:`dchm.datasets.Dataset.backgrounds`) and ``PUT /scenes/{id}`` takes as
``background_<camera>`` parts. ``dchm background`` is both.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .config import ConfigError, DetectorConfig
from .datasets import Dataset
from .imageio import encode_image, read_image
from .segmentation import consensus_background

__all__ = ["BackgroundError", "backgrounds_from_footage", "pick_frames", "write_backgrounds"]

#: Frames per camera a background is built from by default (a second or two per camera).
DEFAULT_FRAMES = 25


class BackgroundError(ValueError):
    """Footage that cannot give a background (no frames, a bad stack); the message says
    which."""


def pick_frames(frames: Sequence[int], max_frames: int = DEFAULT_FRAMES) -> list[int]:
    """At most ``max_frames`` of ``frames``, evenly spaced, first and last included."""
    if max_frames < 1:
        raise BackgroundError(f"max_frames: expected at least 1, got {max_frames}")
    if not frames:
        return []
    idx = np.unique(np.linspace(0, len(frames) - 1, min(max_frames, len(frames))).astype(int))
    return [frames[i] for i in idx]


def _config(config: DetectorConfig | Mapping[str, Any] | None) -> DetectorConfig:
    if isinstance(config, DetectorConfig):
        return config
    try:
        return DetectorConfig.from_dict(dict(config or {}))
    except (ConfigError, TypeError, ValueError):
        return DetectorConfig()  # a scene's overrides that do not parse: registration says so


def backgrounds_from_footage(
    source: Dataset | Mapping[str, Sequence[np.ndarray] | np.ndarray], *,
    frames: Sequence[int] | None = None, max_frames: int = DEFAULT_FRAMES,
    config: DetectorConfig | Mapping[str, Any] | None = None,
    progress: Callable[[str], None] | None = None,
) -> dict[str, np.ndarray]:
    """Per camera, the empty site from footage with people in it.

    source: a :class:`~dchm.datasets.Dataset` (its frames ``frames``, default all of them,
        of which up to ``max_frames`` evenly spaced are read) or camera name -> frames
        ((T, H, W, 3) uint8 RGB or a sequence of such images; also thinned to
        ``max_frames``).
    config: the scene's :class:`~dchm.config.DetectorConfig` (or its JSON overrides):
        ``segmentation.bg_seed_tolerance`` (RGB distance within which two frames agree),
        ``segmentation.bg_seed_candidates`` and ``fusion.max_side`` (the processing size,
        at which the work is done); overrides that do not parse leave the defaults.
    progress: called with each camera's name once its background is done (a progress bar).

    Returns camera name -> (H, W, 3) uint8 RGB. People who move between the frames vanish.
    Raises :class:`BackgroundError` when there are no frames.
    """
    cfg = _config(config)
    seg = cfg.segmentation
    stacks: dict[str, Callable[[], np.ndarray]] = {}
    if isinstance(source, Dataset):
        pick = pick_frames(list(source.frames if frames is None else frames), max_frames)
        if not pick:
            raise BackgroundError(f"{source.root}: no frames to take a background from")
        for name in source.calibration.names:
            stacks[name] = (lambda n=name: np.stack(
                [read_image(source.image_path(n, f)) for f in pick]))
    else:
        for name, imgs in source.items():
            seq = list(imgs) if not isinstance(imgs, np.ndarray) or imgs.ndim == 4 else [imgs]
            keep = pick_frames(list(range(len(seq))), max_frames)
            if not keep:
                raise BackgroundError(f"camera {name!r}: no frames to take a background from")
            stacks[name] = (lambda s=seq, k=keep: np.stack([np.asarray(s[i]) for i in k]))
        if not stacks:
            raise BackgroundError("no cameras to take a background from")
    out: dict[str, np.ndarray] = {}
    for name, load in stacks.items():
        stack = load()
        if stack.ndim != 4 or stack.shape[-1] != 3 or stack.dtype != np.uint8:
            raise BackgroundError(f"camera {name!r}: expected (H, W, 3) uint8 RGB frames, got "
                                  f"a stack of shape {stack.shape} {stack.dtype}")
        out[name] = consensus_background(stack, seg.bg_seed_tolerance,
                                         max_candidates=seg.bg_seed_candidates,
                                         work_side=cfg.fusion.max_side)
        if progress is not None:
            progress(name)
    return out


def write_backgrounds(backgrounds: Mapping[str, np.ndarray], out: str | Path) -> dict[str, Path]:
    """Write each camera's background as ``out/<camera>.png`` (lossless); camera -> path.

    ``out`` is created if needed; pointing it at a dataset's ``background/`` folder makes
    them that dataset's backgrounds."""
    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    paths: dict[str, Path] = {}
    for name, img in backgrounds.items():
        p = folder / f"{name}.png"
        p.write_bytes(encode_image(np.asarray(img, np.uint8), ".png"))
        paths[name] = p
    return paths
