"""Multi-view label matching with visibility (DESIGN.md step 6).

A vectorised numpy splat renderer gives, per view, which Gaussians are visible at which
pixel (front-to-back alpha compositing; blending weight ``alpha * transmittance`` above
``tau_vis``). Views are visited in order; each mask of the current view takes the most
frequent ID among the already-labelled Gaussians visible inside it, else a new ID, and
passes it to the Gaussians it produced. The render runs at a coarse resolution for speed.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .calibration import Camera
from .config import MatchingConfig
from .fusion import Gaussians
from .geometry import project
from .rows import unique_int_rows

__all__ = ["Fragments", "render_visibility", "render_ids", "match_labels"]


@dataclass
class Fragments:
    """Visible splat fragments of one render.

    pixel: (M,) int64 flat pixel index ``v * width + u``.
    gaussian: (M,) int64 index into the rendered Gaussians.
    weight: (M,) float32 blending weight ``alpha * transmittance``.
    """

    pixel: np.ndarray
    gaussian: np.ndarray
    weight: np.ndarray


def render_visibility(means: np.ndarray, scales: np.ndarray, cam: Camera, *,
                      opacity: float = 0.8, max_radius: int = 2, tau_vis: float = 0.05
                      ) -> Fragments:
    """Splat isotropic Gaussians into ``cam`` and keep the visible fragments.

    Each Gaussian projects to a 2D isotropic splat of standard deviation
    ``sigma = max(scale * f / z, 0.5)`` pixels covering the pixels within
    ``r = min(ceil(2 sigma), max_radius)``; at a pixel its opacity is
    ``opacity * exp(-d^2 / (2 sigma^2))``. Fragments are composited front to back per pixel
    (sorted by camera z); a fragment's blending weight is ``alpha * prod(1 - alpha_front)``.

    Parameters
    ----------
    means: (N, 3) world centres, metres. scales: (N,) radii, metres. cam: the render camera.

    Returns
    -------
    :class:`Fragments` with weight > ``tau_vis``.
    """
    means = np.asarray(means, np.float64)
    if means.shape[0] == 0:
        e = np.zeros(0, np.int64)
        return Fragments(e, e, np.zeros(0, np.float32))
    uv, z = project(means, cam)
    f = 0.5 * (cam.K[0, 0] + cam.K[1, 1])
    with np.errstate(divide="ignore", invalid="ignore"):
        sigma = np.maximum(np.asarray(scales, np.float64) * f / z, 0.5)
    ok = (z > 1e-6) & np.isfinite(uv).all(axis=1)
    ok &= (uv[:, 0] > -max_radius - 1) & (uv[:, 0] < cam.width + max_radius)
    ok &= (uv[:, 1] > -max_radius - 1) & (uv[:, 1] < cam.height + max_radius)
    gi_all = np.nonzero(ok)[0]
    if gi_all.size == 0:
        e = np.zeros(0, np.int64)
        return Fragments(e, e, np.zeros(0, np.float32))
    rad = np.minimum(np.ceil(2.0 * sigma[gi_all]), max_radius).astype(np.int64)
    pix_l, g_l, a_l, z_l = [], [], [], []
    for r in np.unique(rad):
        gi = gi_all[rad == r]
        oy, ox = np.mgrid[-r:r + 1, -r:r + 1]
        ox, oy = ox.ravel(), oy.ravel()
        cu = np.rint(uv[gi, 0])[:, None] + ox[None]
        cv = np.rint(uv[gi, 1])[:, None] + oy[None]
        d2 = (cu - uv[gi, 0][:, None]) ** 2 + (cv - uv[gi, 1][:, None]) ** 2
        a = opacity * np.exp(-0.5 * d2 / sigma[gi][:, None] ** 2)
        inside = (cu >= 0) & (cu < cam.width) & (cv >= 0) & (cv < cam.height) & (a > 1e-3)
        rows = np.broadcast_to(gi[:, None], cu.shape)
        pix_l.append((cv[inside] * cam.width + cu[inside]).astype(np.int64))
        g_l.append(rows[inside])
        a_l.append(a[inside])
        z_l.append(np.broadcast_to(z[gi][:, None], cu.shape)[inside])
    pix = np.concatenate(pix_l)
    gid = np.concatenate(g_l)
    alpha = np.minimum(np.concatenate(a_l), 0.999)
    zz = np.concatenate(z_l)
    order = np.lexsort((zz, pix))
    pix, gid, alpha = pix[order], gid[order], alpha[order]
    log_t = np.log1p(-alpha)
    csum = np.cumsum(log_t)
    excl = csum - log_t                      # sum over this and earlier fragments, minus own
    start = np.r_[True, pix[1:] != pix[:-1]]
    group_first = np.maximum.accumulate(np.where(start, np.arange(pix.size), 0))
    base = excl[group_first]                 # exclusive sum at the group's first fragment
    weight = alpha * np.exp(excl - base)
    vis = weight > tau_vis
    return Fragments(pix[vis], gid[vis], weight[vis].astype(np.float32))


def render_ids(means: np.ndarray, scales: np.ndarray, ids: np.ndarray, cam: Camera, *,
               opacity: float = 0.8, max_radius: int = 2, tau_vis: float = 0.05) -> np.ndarray:
    """The front-most visible ID per pixel: (H, W) int64, -1 where nothing is visible.

    A debugging / test view of :func:`render_visibility` (ids: (N,) per Gaussian)."""
    fr = render_visibility(means, scales, cam, opacity=opacity, max_radius=max_radius,
                           tau_vis=tau_vis)
    out = np.full(cam.height * cam.width, -1, np.int64)
    # fragments are sorted front to back within each pixel: write back-to-front
    out[fr.pixel[::-1]] = np.asarray(ids)[fr.gaussian[::-1]]
    return out.reshape(cam.height, cam.width)


def match_labels(g: Gaussians, cams: Sequence[Camera], labels: Sequence[np.ndarray],
                 config: MatchingConfig | None = None) -> np.ndarray:
    """Give every Gaussian a person ID consistent across views.

    Parameters
    ----------
    g: Gaussians with their source ``view`` and mask ``label``.
    cams: the render cameras (coarse resolution), index = view index.
    labels: per view the (H, W) int label image at that camera's size.

    Returns
    -------
    (N,) int64 IDs >= 0 (every Gaussian belongs to a mask, so every one gets an ID).
    """
    cfg = config or MatchingConfig()
    n = len(g)
    ids = np.full(n, -1, np.int64)
    next_id = 0
    for v, (cam, lab) in enumerate(zip(cams, labels, strict=True)):
        own = np.nonzero(g.view == v)[0]
        if own.size == 0:
            continue
        own_labels = g.label[own]
        masks = np.unique(own_labels)
        chosen: dict[int, int] = {}
        done = np.nonzero(ids >= 0)[0]
        if done.size:
            fr = render_visibility(g.means[done], g.scales[done], cam, opacity=cfg.opacity,
                                   max_radius=cfg.max_radius, tau_vis=cfg.tau_vis)
            mask_at = lab.reshape(-1)[fr.pixel]
            inm = mask_at > 0
            if inm.any():
                m_ids = mask_at[inm].astype(np.int64)
                g_ids = ids[done[fr.gaussian[inm]]]
                # count votes per (mask, id) pair
                pairs, counts = unique_int_rows(np.stack([m_ids, g_ids], axis=1),
                                                return_counts=True)
                for m in masks:
                    sel = pairs[:, 0] == m
                    if not sel.any():
                        continue
                    c = counts[sel]
                    best = int(c.max())
                    if best < cfg.min_votes or int((c == best).sum()) > 1:
                        continue
                    chosen[int(m)] = int(pairs[sel][np.argmax(c), 1])
        for m in masks:
            if int(m) not in chosen:
                chosen[int(m)] = next_id
                next_id += 1
        lut_keys = np.fromiter(chosen.keys(), np.int64)
        lut_vals = np.fromiter(chosen.values(), np.int64)
        pos = np.searchsorted(np.sort(lut_keys), own_labels)
        srt = np.argsort(lut_keys)
        ids[own] = lut_vals[srt][pos]
    return ids
