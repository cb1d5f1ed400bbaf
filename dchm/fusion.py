"""Back-projection to world Gaussians and the cross-view foreground filter (DESIGN.md
steps 4 and 5). Pure numpy over arrays; cameras at processing resolution.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from .calibration import Camera
from .geometry import backproject, project

__all__ = ["Gaussians", "backproject_foreground", "foreground_filter", "foreground_votes",
           "ground_coverage", "height_filter"]


@dataclass
class Gaussians:
    """Isotropic world Gaussians from foreground pixels.

    means: (N, 3) float64 world centres, metres.
    colours: (N, 3) float32 RGB in [0, 1].
    scales: (N,) float32 radius, metres (the pixel footprint ``depth / f * stride``).
    view: (N,) int32 index of the source view.
    label: (N,) int32 source mask label in that view (> 0).
    """

    means: np.ndarray
    colours: np.ndarray
    scales: np.ndarray
    view: np.ndarray
    label: np.ndarray

    def __len__(self) -> int:
        return int(self.means.shape[0])

    def subset(self, keep: np.ndarray) -> Gaussians:
        """The Gaussians where ``keep`` (bool (N,) or indices)."""
        return Gaussians(self.means[keep], self.colours[keep], self.scales[keep],
                         self.view[keep], self.label[keep])

    @staticmethod
    def empty() -> Gaussians:
        return Gaussians(np.zeros((0, 3)), np.zeros((0, 3), np.float32), np.zeros(0, np.float32),
                         np.zeros(0, np.int32), np.zeros(0, np.int32))

    @staticmethod
    def concat(parts: Sequence[Gaussians]) -> Gaussians:
        if not parts:
            return Gaussians.empty()
        return Gaussians(
            np.concatenate([p.means for p in parts]),
            np.concatenate([p.colours for p in parts]),
            np.concatenate([p.scales for p in parts]),
            np.concatenate([p.view for p in parts]),
            np.concatenate([p.label for p in parts]),
        )


def backproject_foreground(labels: np.ndarray, depth: np.ndarray, cam: Camera, stride: int = 1,
                           *, image: np.ndarray | None = None, view: int = 0,
                           max_depth: float = np.inf) -> Gaussians:
    """Lift the labelled pixels with known depth to world Gaussians.

    Parameters
    ----------
    labels: (H, W) int labels, 0 = background. depth: (H, W) float z-depth, metres, 0 =
        unknown. cam: the camera at this (H, W). stride: sample every ``stride`` pixels in
        both directions (grid offset ``stride // 2``). image: optional (H, W, 3) uint8 RGB
        for the colours. view: source view index stored with each Gaussian.
    max_depth: pixels farther than this (metres) are skipped.
    """
    H, W = labels.shape
    if depth.shape != (H, W) or (cam.height, cam.width) != (H, W):
        raise ValueError(f"backproject_foreground: labels {labels.shape}, depth {depth.shape} "
                         f"and camera {cam.name!r} ({cam.height}, {cam.width}) must agree")
    o = stride // 2
    lab = labels[o::stride, o::stride]
    dep = depth[o::stride, o::stride]
    ok = (lab > 0) & (dep > 0) & np.isfinite(dep) & (dep <= max_depth)
    r, c = np.nonzero(ok)
    if r.size == 0:
        return Gaussians.empty()
    v = r * stride + o
    u = c * stride + o
    d = dep[r, c].astype(np.float64)
    uv = np.stack([u, v], axis=1).astype(np.float64)
    means = backproject(uv, d, cam)
    f = 0.5 * (cam.K[0, 0] + cam.K[1, 1])
    scales = (d / f * stride).astype(np.float32)
    if image is not None:
        colours = image[v, u].astype(np.float32) / 255.0
    else:
        colours = np.full((r.size, 3), 0.5, np.float32)
    return Gaussians(means, colours, scales, np.full(r.size, view, np.int32),
                     lab[r, c].astype(np.int32))


def height_filter(g: Gaussians, min_height: float, max_height: float) -> np.ndarray:
    """(N,) bool: world z of each Gaussian within [min_height, max_height] metres."""
    z = g.means[:, 2]
    return (z >= min_height) & (z <= max_height)


def foreground_votes(g: Gaussians, cams: Sequence[Camera], foregrounds: Sequence[np.ndarray],
                     *, dilation: int = 0, depths: Sequence[np.ndarray] | None = None,
                     occlusion_ratio: float = 0.0, return_occluded: bool = False
                     ) -> tuple[np.ndarray, ...]:
    """Per Gaussian, how many other views reject and confirm it (DESIGN.md step 5).

    Each Gaussian is projected into every view other than its source. A view *rejects* it
    when the point lies in front of that camera, inside its image, and on a background pixel
    of that view's foreground (dilated by ``dilation`` px), and *confirms* it when that pixel
    is foreground. Views that do not see the point (outside the image, behind) do neither.

    With ``depths`` (per view (H, W) z-depth, metres, 0 = unknown) and ``occlusion_ratio``
    > 0, a foreground pixel whose depth is below ``occlusion_ratio`` times the point's
    z-depth in that view is an occluder in front of the point, not the point's person: that
    view neither confirms nor rejects it (a person close to one camera covers much of its
    image and would otherwise confirm every ghost behind them).

    cams: the cameras, index = view index of ``g.view``; foregrounds: per view (H, W) bool
    or labels (> 0 = foreground), at that camera's size.
    Returns (rejections (N,) int32, confirmations (N,) int32), and with ``return_occluded``
    also occluded (N,) int32: the views that see the point behind such an occluder.
    """
    n = len(g)
    rejections = np.zeros(n, np.int32)
    confirmations = np.zeros(n, np.int32)
    occluded = np.zeros(n, np.int32)
    if n == 0:
        return (rejections, confirmations, occluded) if return_occluded else (
            rejections, confirmations)
    kernel = (cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * dilation + 1, 2 * dilation + 1))
              if dilation > 0 else None)
    for j, (cam, fg) in enumerate(zip(cams, foregrounds, strict=True)):
        other = g.view != j
        if not other.any():
            continue
        m = (np.asarray(fg) > 0).astype(np.uint8)
        if kernel is not None:
            m = cv2.dilate(m, kernel)
        idx = np.nonzero(other)[0]
        uv, z = project(g.means[idx], cam)
        u = np.rint(uv[:, 0])
        v = np.rint(uv[:, 1])
        seen = (z > 0) & np.isfinite(u) & np.isfinite(v)
        seen &= (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
        si = idx[seen]
        vi, ui = v[seen].astype(np.int64), u[seen].astype(np.int64)
        bg = m[vi, ui] == 0
        rejections[si[bg]] += 1
        fg = ~bg
        if depths is not None and occlusion_ratio > 0:
            d = np.asarray(depths[j])[vi, ui]
            behind = fg & (d > 0) & (d < occlusion_ratio * z[seen])
            occluded[si[behind]] += 1
            fg &= ~behind
        confirmations[si[fg]] += 1
    return (rejections, confirmations, occluded) if return_occluded else (
        rejections, confirmations)


def ground_coverage(g: Gaussians, cams: Sequence[Camera]) -> np.ndarray:
    """(N,) int: how many views other than its source see the ground spot under each
    Gaussian (its (x, y, 0) projects inside that image, in front of the camera).

    A point whose spot some other camera covers could have been confirmed there; one no
    other camera covers never can (the edge of coverage).
    """
    n = len(g)
    out = np.zeros(n, np.int32)
    if n == 0:
        return out
    foot = np.concatenate([g.means[:, :2], np.zeros((n, 1))], axis=1)
    for j, cam in enumerate(cams):
        other = g.view != j
        uv, z = project(foot[other], cam)
        ok = (z > 0) & np.isfinite(uv).all(axis=1)
        ok &= (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (
            uv[:, 1] < cam.height)
        out[np.nonzero(other)[0][ok]] += 1
    return out


def foreground_filter(g: Gaussians, cams: Sequence[Camera], foregrounds: Sequence[np.ndarray],
                      *, dilation: int = 0, max_rejections: int = 0,
                      confirm_weight: float = 0.0, min_confirmations: int = 0,
                      unseen_ok: np.ndarray | None = None,
                      depths: Sequence[np.ndarray] | None = None,
                      occlusion_ratio: float = 0.0,
                      occluded_ok: np.ndarray | None = None) -> np.ndarray:
    """Cross-view foreground filter (DESIGN.md step 5).

    Views reject or confirm each Gaussian as :func:`foreground_votes` counts them. A point
    survives when ``rejections <= max_rejections + confirm_weight * confirmations``.
    Occlusion is not modelled otherwise (a point hidden behind a person lands on foreground
    anyway).

    Parameters
    ----------
    cams: the cameras, index = view index of ``g.view``.
    foregrounds: per view (H, W) bool or labels (> 0 = foreground), at that camera's size.
    dilation: the other view's foreground is dilated by this many pixels (depth is
        imperfect).
    max_rejections: keep a point rejected by at most this many views (paper: 0).
    confirm_weight: each view that sees the point on its foreground excuses this many
        rejections (static occluders, lamp posts or awnings, hide people from some views,
        which then "see" background there); 0 is the paper's rule.
    min_confirmations: a point that other views see must also land on foreground in at
        least this many of them (or in all that see it, when fewer do): ghosts from false
        foreground in one view find no support (0 = off). A point no other view sees is kept,
        unless ``unseen_ok`` ((N,) bool) says otherwise for it.
    depths, occlusion_ratio: views whose foreground there lies well in front of the point
        neither confirm nor reject it (:func:`foreground_votes`).
    occluded_ok: optional (N,) bool, for ``min_confirmations``: where true, a point that
        every other view that sees it sees only behind an occluder (no view confirms or
        rejects it) is kept, like a point no other view sees: it could not have been
        confirmed (a person whom the others see only behind someone nearer).

    Returns
    -------
    (N,) bool keep mask.
    """
    if len(g) == 0:
        return np.zeros(0, bool)
    rejections, confirmations, occluded = foreground_votes(
        g, cams, foregrounds, dilation=dilation, depths=depths,
        occlusion_ratio=occlusion_ratio, return_occluded=True)
    keep = rejections <= max_rejections + confirm_weight * confirmations
    if min_confirmations > 0:
        seen = rejections + confirmations
        need = np.minimum(min_confirmations, seen)
        if unseen_ok is not None or occluded_ok is not None:
            free = np.zeros(len(g), bool) if unseen_ok is None else np.asarray(unseen_ok, bool)
            if occluded_ok is not None:
                free = free | (np.asarray(occluded_ok, bool) & (occluded > 0))
            need = np.where(seen == 0, np.where(free, 0, min_confirmations), need)
        keep &= confirmations >= need
    return keep
