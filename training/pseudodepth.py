"""Pseudo-depth of one frame: superpixel GS, then the two cross-view filters.

The pure per-frame function DESIGN.md asks for: ``(frame set, calibration, config) ->
(pseudo-depth, validity)``, so frames can be fanned out by any job engine unchanged.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from dchm.calibration import Calibration

from .config import FilterConfig, GSConfig

__all__ = ["PseudoDepth", "FramePseudoDepth", "pseudo_depth_for_frame", "frame_pseudo_depth"]


@dataclass(frozen=True)
class PseudoDepth:
    """One view's pseudo-depth label.

    depth: (H, W) float32 z-depth, metres, at the input image's resolution; 0 where no
        surface was rendered.
    valid: (H, W) bool, pixels that passed both cross-view filters (use only these as
        training targets).
    """

    depth: np.ndarray
    valid: np.ndarray


def pseudo_depth_for_frame(
    images: Mapping[str, np.ndarray],
    masks: Mapping[str, np.ndarray],
    calibration: Calibration,
    gs_config: GSConfig | None = None,
    filter_config: FilterConfig | None = None,
    *,
    init_depth: Mapping[str, np.ndarray] | None = None,
    device: str = "cpu",
    seed: int = 0,
) -> dict[str, PseudoDepth]:
    """Pseudo-depth and validity for every view of one frame.

    Parameters
    ----------
    images: camera name -> (H, W, 3) uint8 RGB, the calibration's full resolution.
    masks: camera name -> (H, W) int32 instance labels (0 = background), same size.
    calibration: the site; its cameras must include every key of ``images``.
    gs_config: GS settings (default ``GSConfig()``); the work runs at
        ``gs_config.processing_width``.
    filter_config: filter settings (default ``FilterConfig()``).
    init_depth: optional camera name -> (H, W) float32 metres (the fine-tuned network's
        depth, loops 2 and 3); Gaussians are then seeded around it.
    device: torch device string ("cpu", "cuda", "cuda:0").
    seed: random seed; the result is deterministic given the inputs and the seed.

    Returns
    -------
    camera name -> :class:`PseudoDepth` with (H, W) arrays at the input resolution.
    """
    from .filtering import filter_pseudo_depth
    from .gs import optimize_frame

    gs_config = gs_config or GSConfig()
    filter_config = filter_config or FilterConfig()
    res = optimize_frame(images, masks, calibration, gs_config, init_depth=init_depth,
                         device=device, seed=seed)
    return filter_pseudo_depth(res, masks, calibration, filter_config)


@dataclass(frozen=True)
class FramePseudoDepth:
    """:func:`frame_pseudo_depth`'s answer for one frame.

    views: camera name -> :class:`PseudoDepth`; empty when the frame was skipped.
    skipped: None, or why no pseudo-depth was made: ``"no_foreground"`` (no view has a
        person mask pixel) or ``"no_gaussians"`` (no superpixel ray kept a sample that the
        other views' masks allow: on real footage, a person segmented in one view only).
    n_initial, n_final: Gaussians seeded and left after pruning (0 when skipped).
    seconds: wall time of the GS optimisation (0 when skipped before it).
    """

    views: Mapping[str, PseudoDepth]
    skipped: str | None
    n_initial: int
    n_final: int
    seconds: float


def frame_pseudo_depth(
    images: Mapping[str, np.ndarray],
    masks: Mapping[str, np.ndarray],
    calibration: Calibration,
    gs_config: GSConfig | None = None,
    filter_config: FilterConfig | None = None,
    *,
    init_depth: Mapping[str, np.ndarray] | None = None,
    device: str = "cpu",
    seed: int = 0,
) -> FramePseudoDepth:
    """:func:`pseudo_depth_for_frame` that skips, instead of failing or training on
    nothing, a frame that gives GS nothing to fit; the same arguments.

    A frame is skipped when no view has a mask pixel, or when GS starts with 0 Gaussians
    (imperfect masks: the sample rule keeps a sample only where every other view sees
    foreground or nothing). The caller counts the skips; the frame adds no training target.
    """
    from .filtering import filter_pseudo_depth
    from .gs import optimize_frame

    if not any(np.any(np.asarray(m) > 0) for m in masks.values()):
        return FramePseudoDepth({}, "no_foreground", 0, 0, 0.0)
    gs_config = gs_config or GSConfig()
    filter_config = filter_config or FilterConfig()
    res = optimize_frame(images, masks, calibration, gs_config, init_depth=init_depth,
                         device=device, seed=seed)
    if res.n_initial == 0:
        return FramePseudoDepth({}, "no_gaussians", 0, 0, res.seconds)
    return FramePseudoDepth(filter_pseudo_depth(res, masks, calibration, filter_config), None,
                            res.n_initial, len(res.gaussians), res.seconds)
