"""Detection compensation: add people a view's segmenter missed, from the other views.

Method (numpy + OpenCV + scikit-learn; no torch):

1. For each target view ``v`` and each other (source) view ``s``, every person instance of
   ``s`` (its label id) is a *group*. Its pixels, subsampled every ``point_step`` pixels, are
   lifted to world points with ``s``'s predicted depth (the fine-tuned network's).
2. The points are projected into ``v``. Points behind ``v``, outside its image, or farther
   than ``v``'s calibrated ground surface at that pixel (by more than ``depth_tolerance``,
   relative) are dropped: they would be hidden by the ground.
3. Outliers: DBSCAN on the projected pixel positions (``eps = dbscan_eps`` x image
   diagonal, ``dbscan_min_samples``); only the group's largest cluster is kept.
4. A group with at least ``tau_pcs`` inlier points is a candidate. Its footprint in ``v`` is
   the convex hull of the inliers, dilated by ``hull_dilation`` pixels. If existing masks of
   ``v`` cover more than ``tau_m`` of the footprint the person is already detected; if an
   earlier candidate of this pass covers more than ``tau_m`` the two are merged (union).
5. Refinement (SAM is not available): the new mask is the footprint restricted to ``v``'s
   weak foreground (background-subtraction score >= ``foreground_weak``) and to pixels no
   existing mask holds; when that keeps less than ``min_fill`` of the footprint the candidate
   is dropped (the person is most likely hidden behind a static object, which the ground
   test of step 2 cannot see), or, with ``fallback_to_hull``, the footprint itself is used.
   Masks under ``min_area`` pixels are dropped.

New masks get fresh label ids above the view's existing ones. The thresholds are the
fields of :class:`~training.config.CompensationConfig` (the paper's tau_pcs and tau_m).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass, field

import cv2
import numpy as np
from sklearn.cluster import DBSCAN

from dchm.calibration import Calibration, Camera
from dchm.geometry import backproject, ground_depth_map, project

from .config import CompensationConfig

__all__ = ["CompensationStats", "project_group", "compensate_view", "compensate"]

log = logging.getLogger(__name__)


@dataclass
class CompensationStats:
    """What one compensation pass did: per view, the number of new masks and their pixels."""

    added: dict[str, int] = field(default_factory=dict)
    added_pixels: dict[str, int] = field(default_factory=dict)
    candidates: int = 0
    covered: int = 0

    @property
    def total_added(self) -> int:
        return int(sum(self.added.values()))


def project_group(uv_src: np.ndarray, depth_src: np.ndarray, src: Camera, dst: Camera,
                  dst_ground: np.ndarray | None, depth_tolerance: float) -> np.ndarray:
    """Move one group's pixels from view ``src`` into view ``dst``.

    uv_src: (N, 2) pixels of ``src``; depth_src: (N,) z-depth in ``src``, metres (> 0);
    dst_ground: (H, W) ground z-depth of ``dst`` (0 = none) or None.
    Returns (M, 2) float64 pixel positions in ``dst`` that are in front of ``dst`` and inside
    its image, and not behind its ground surface.
    """
    if uv_src.shape[0] == 0:
        return np.zeros((0, 2))
    X = backproject(uv_src, depth_src, src)
    uv, z = project(X, dst)
    ok = np.isfinite(uv).all(axis=1) & (z > 0)
    ok &= (uv[:, 0] >= -0.5) & (uv[:, 0] < dst.width - 0.5)
    ok &= (uv[:, 1] >= -0.5) & (uv[:, 1] < dst.height - 0.5)
    uv, z = uv[ok], z[ok]
    if dst_ground is not None and uv.shape[0]:
        iu = np.clip(np.rint(uv[:, 0]).astype(int), 0, dst.width - 1)
        iv = np.clip(np.rint(uv[:, 1]).astype(int), 0, dst.height - 1)
        g = dst_ground[iv, iu]
        keep = (g <= 0) | (z <= g * (1.0 + depth_tolerance))
        uv = uv[keep]
    return uv


def _largest_cluster(uv: np.ndarray, eps: float, min_samples: int) -> np.ndarray:
    if uv.shape[0] < min_samples:
        return uv[:0]
    labels = DBSCAN(eps=eps, min_samples=min_samples).fit(uv).labels_
    good = labels[labels >= 0]
    if good.size == 0:
        return uv[:0]
    best = np.bincount(good).argmax()
    return uv[labels == best]


def _footprint(uv: np.ndarray, shape: tuple[int, int], dilation: int) -> np.ndarray:
    m = np.zeros(shape, np.uint8)
    hull = cv2.convexHull(np.rint(uv).astype(np.int32).reshape(-1, 1, 2))
    cv2.fillConvexPoly(m, hull, 1)
    if dilation > 0:
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * dilation + 1, 2 * dilation + 1))
        m = cv2.dilate(m, k)
    return m > 0


def compensate_view(
    target: Camera,
    target_labels: np.ndarray,
    sources: list[tuple[Camera, np.ndarray, np.ndarray]],
    config: CompensationConfig,
    *,
    foreground: np.ndarray | None = None,
    ground_depth: np.ndarray | None = None,
    stats: CompensationStats | None = None,
) -> np.ndarray:
    """New masks for one view.

    Parameters
    ----------
    target: the view to complete; target_labels: (H, W) int32 its current masks.
    sources: ``(camera, labels (h, w) int32, depth (h, w) float32 metres)`` of other views.
    foreground: (H, W) bool or float in [0, 1], the view's background-subtraction foreground
        (None = no refinement: the footprint is the mask).
    ground_depth: (H, W) float32 ground z-depth of ``target`` (for the occlusion test).

    Returns
    -------
    (H, W) int32 labels: ``target_labels`` plus the new masks (fresh ids).
    """
    H, W = target.height, target.width
    if target_labels.shape != (H, W):
        raise ValueError(f"view {target.name!r}: labels {target_labels.shape} != camera "
                         f"{(H, W)}")
    out = np.asarray(target_labels, np.int32).copy()
    existing = out > 0
    eps = config.dbscan_eps * float(np.hypot(H, W))
    step = config.point_step
    new_masks: list[np.ndarray] = []
    fg = None if foreground is None else (np.asarray(foreground, np.float32)
                                          >= config.foreground_weak)
    for cam, labels, depth in sources:
        if labels.shape != (cam.height, cam.width) or depth.shape != labels.shape:
            raise ValueError(f"view {cam.name!r}: labels {labels.shape} / depth {depth.shape} "
                             f"!= camera {(cam.height, cam.width)}")
        sub_l = labels[::step, ::step]
        sub_d = depth[::step, ::step]
        vv, uu = np.nonzero((sub_l > 0) & (sub_d > 0))
        if vv.size == 0:
            continue
        ids = sub_l[vv, uu]
        for pid in np.unique(ids):
            sel = ids == pid
            if sel.sum() < config.tau_pcs:
                continue
            uv_src = np.stack([uu[sel] * step, vv[sel] * step], axis=1).astype(np.float64)
            uv = project_group(uv_src, sub_d[vv[sel], uu[sel]].astype(np.float64), cam, target,
                               ground_depth, config.depth_tolerance)
            uv = _largest_cluster(uv, eps, config.dbscan_min_samples)
            if uv.shape[0] < config.tau_pcs:
                continue
            if stats is not None:
                stats.candidates += 1
            foot = _footprint(uv, (H, W), config.hull_dilation)
            area = int(foot.sum())
            if area == 0:
                continue
            if (foot & existing).sum() / area > config.tau_m:
                if stats is not None:
                    stats.covered += 1
                continue
            for i, m in enumerate(new_masks):
                if (foot & m).sum() / area > config.tau_m:
                    new_masks[i] = m | foot
                    break
            else:
                new_masks.append(foot)
    next_id = int(out.max()) + 1
    added = 0
    for foot in new_masks:
        free = foot & (out == 0)
        m = free if fg is None else (free & fg)
        if fg is not None and m.sum() < config.min_fill * foot.sum():
            if not config.fallback_to_hull:
                continue  # no foreground evidence: most likely hidden behind a static object
            m = free
        if m.sum() < config.min_area:
            continue
        out[m] = next_id
        next_id += 1
        added += 1
    if stats is not None:
        stats.added[target.name] = stats.added.get(target.name, 0) + added
        stats.added_pixels[target.name] = (stats.added_pixels.get(target.name, 0)
                                           + int(((out > 0) & ~existing).sum()))
    return out


def compensate(
    masks: Mapping[str, np.ndarray],
    depths: Mapping[str, np.ndarray],
    calibration: Calibration,
    config: CompensationConfig | None = None,
    *,
    foregrounds: Mapping[str, np.ndarray] | None = None,
) -> tuple[dict[str, np.ndarray], CompensationStats]:
    """Compensate every view of one frame from all the others.

    masks: name -> (H, W) int32 labels; depths: name -> (H, W) float32 predicted z-depth, m;
    foregrounds: name -> (H, W) bool / [0, 1] foreground score (optional).
    Returns (name -> completed (H, W) int32 labels, stats). Sources always use the masks as
    given (new masks of one view do not feed the others in the same pass).
    """
    config = config or CompensationConfig()
    stats = CompensationStats()
    out: dict[str, np.ndarray] = {}
    for name, labels in masks.items():
        cam = calibration.camera(name)
        sources = [(calibration.camera(n), masks[n], depths[n]) for n in masks
                   if n != name and n in depths]
        gd = ground_depth_map(cam)  # the whole plane z = 0 hides what is behind it
        fg = None if foregrounds is None else foregrounds.get(name)
        out[name] = compensate_view(cam, labels, sources, config, foreground=fg,
                                    ground_depth=gd, stats=stats)
    log.info("compensation: %d candidates, %d already covered, %d new masks",
             stats.candidates, stats.covered, stats.total_added)
    return out, stats
