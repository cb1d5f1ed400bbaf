"""Per-person depth selection by cross-view agreement (DESIGN.md step 3, after depth).

A monocular depth network errs one person in one view at a time: measured on the training
bench's site, most people a trained network lost were placed within about 0.3 m by the
cardboard depth in every view, and the network moved them 0.3-1.0 m in one view. The other
views can tell: a person placed at the right depth back-projects onto foreground in the
views that see the spot; a misplaced one spills onto background.

:func:`instance_agreement` scores one depth hypothesis per mask: the fraction of
(point, other view) pairs, over the views that see a point, whose pixel is foreground.
:func:`select_consistent_depth` keeps, per mask, the network's depth unless the alternative
(the cardboard depth, which needs no learning) agrees with the other views by more than a
margin. :func:`nearer_cut_masks` tries the masks that the image's bottom edge cuts nearer
to the camera (their feet are below the picture, so a board standing on their lowest row
stands too far). Pure numpy over per-view arrays; cameras at the maps' resolution.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .calibration import Camera
from .fusion import backproject_foreground, foreground_votes

__all__ = ["GateStats", "instance_agreement", "select_consistent_depth", "bottom_cut_labels",
           "nearer_cut_masks"]


@dataclass(frozen=True)
class GateStats:
    """What :func:`select_consistent_depth` did: masks scored and masks switched to the
    alternative depth (totals over views)."""

    instances: int
    switched: int


def instance_agreement(labels: np.ndarray, depth: np.ndarray, view: int,
                       cams: Sequence[Camera], foregrounds: Sequence[np.ndarray], *,
                       stride: int = 2) -> dict[int, float]:
    """Cross-view agreement of each mask of one view under one depth map.

    Parameters
    ----------
    labels: (H, W) int labels of view ``view`` (0 = background).
    depth: (H, W) float z-depth of that view, metres (0 = unknown).
    view: index of the view in ``cams`` / ``foregrounds``.
    cams: all cameras, at their maps' resolution.
    foregrounds: per view (H_j, W_j) labels or bool (> 0 = foreground).
    stride: pixel subsampling step.

    Returns
    -------
    label -> agreement in [0, 1]: over the mask's points and the other views that see each
    point (in front, inside the image), the fraction whose pixel is foreground. A mask no
    other view sees scores NaN (no evidence either way).
    """
    g = backproject_foreground(np.asarray(labels), np.asarray(depth), cams[view], stride,
                               view=view)
    if len(g) == 0:
        return {}
    rejections, confirmations = foreground_votes(g, cams, foregrounds)
    lab = g.label.astype(np.int64)
    n_lab = int(lab.max()) + 1
    hits = np.bincount(lab, weights=confirmations, minlength=n_lab)
    seen_n = np.bincount(lab, weights=rejections + confirmations, minlength=n_lab)
    out = {}
    for i in np.unique(lab):
        out[int(i)] = float(hits[i] / seen_n[i]) if seen_n[i] > 0 else float("nan")
    return out


def select_consistent_depth(labels: Sequence[np.ndarray], depths: Sequence[np.ndarray],
                            alternatives: Sequence[np.ndarray], cams: Sequence[Camera], *,
                            margin: float, stride: int = 2
                            ) -> tuple[list[np.ndarray], GateStats]:
    """Per mask, the network's depth unless the alternative agrees better across views.

    Parameters
    ----------
    labels: per view (H, W) int labels; depths: per view (H, W) float metres (the network);
    alternatives: per view (H, W) float metres (e.g. cardboard depth); cams: the cameras.
    margin: a mask takes the alternative when its agreement exceeds the network's by more
        than this (fraction, [0, 1]); masks where either is NaN keep the network's depth.
    stride: pixel subsampling step of the scoring.

    Returns
    -------
    (per view (H, W) float32 depth maps, :class:`GateStats`). The other views' foregrounds
    are the labels themselves; a mask's pixels are replaced as a whole.
    """
    if not 0.0 <= margin <= 1.0:
        raise ValueError(f"margin must be in [0, 1], got {margin!r}")
    out: list[np.ndarray] = []
    n_inst = n_sw = 0
    for j, (lab, d, alt) in enumerate(zip(labels, depths, alternatives, strict=True)):
        a_net = instance_agreement(lab, d, j, cams, labels, stride=stride)
        a_alt = instance_agreement(lab, alt, j, cams, labels, stride=stride)
        res = np.asarray(d, np.float32).copy()
        switch = [i for i, s in a_net.items()
                  if i in a_alt and np.isfinite(s) and np.isfinite(a_alt[i])
                  and a_alt[i] > s + margin]
        n_inst += len(a_net)
        n_sw += len(switch)
        if switch:
            m = np.isin(lab, switch)
            res[m] = np.asarray(alt, np.float32)[m]
        out.append(res)
    return out, GateStats(n_inst, n_sw)


def bottom_cut_labels(labels: np.ndarray, min_pixels: int = 1) -> np.ndarray:
    """Labels (> 0, ascending int) with at least ``min_pixels`` pixels on the image's last
    row of ``labels`` (H, W): blobs whose feet are below the picture."""
    last = np.asarray(labels)[-1]
    ids, n = np.unique(last[last > 0], return_counts=True)
    return ids[n >= min_pixels]


def nearer_cut_masks(labels: Sequence[np.ndarray], depths: Sequence[np.ndarray],
                     cams: Sequence[Camera], *, scales: Sequence[float], margin: float,
                     min_pixels: int = 3, stride: int = 2) -> tuple[list[np.ndarray], int]:
    """Move the masks that the image's bottom edge cuts nearer, where the other views agree.

    A person whose feet are below the picture has their lowest visible row on the image's
    last row; a board standing there (the cardboard depth, and a network that leans on it)
    puts them too far from the camera. For each mask with at least ``min_pixels`` pixels on
    the last row, each of ``scales`` (fractions of its current depth, < 1 = nearer) is
    scored by :func:`instance_agreement`; the best one replaces the mask's depth when it
    agrees with the other views by more than ``margin`` over the current depth.

    labels: per view (H, W) int labels; depths: per view (H, W) float metres; cams: the
    cameras at the maps' resolution; margin: fraction in [0, 1]. Returns (per view (H, W)
    float32 depth maps, how many masks moved). Masks no other view sees keep their depth.
    """
    if not 0.0 <= margin <= 1.0:
        raise ValueError(f"margin must be in [0, 1], got {margin!r}")
    out = [np.asarray(d, np.float32).copy() for d in depths]
    moved = 0
    if not scales:
        return out, moved
    for j, lab in enumerate(labels):
        lab = np.asarray(lab)
        cut = [int(i) for i in bottom_cut_labels(lab, min_pixels)]
        if not cut:
            continue
        # only the cut masks are lifted and scored (a mask's agreement is its own points')
        own = np.where(np.isin(lab, cut), lab, 0)
        cur = instance_agreement(own, out[j], j, cams, labels, stride=stride)
        best = {i: (cur.get(i, float("nan")) + margin, 1.0) for i in cut}
        for sc in scales:
            a = instance_agreement(own, out[j] * np.float32(sc), j, cams, labels, stride=stride)
            for i in cut:
                s = a.get(i, float("nan"))
                if np.isfinite(s) and np.isfinite(best[i][0]) and s > best[i][0]:
                    best[i] = (s, float(sc))
        for i, (_, sc) in best.items():
            if sc != 1.0:
                m = lab == i
                out[j][m] *= np.float32(sc)
                moved += 1
    return out, moved
