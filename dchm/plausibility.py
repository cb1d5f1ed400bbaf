"""What can be a person, judged with the calibration (our addition to DESIGN.md steps 2 and 8).

Real footage gives foreground that no person makes: lit or shaded floor patches, walls and
railings whose look changed since the background was learned, reflections. Two tests use the
calibrated ground to throw such things out without any labels:

* :func:`plausible_blobs` (per view, after segmentation): every blob is stood upright where
  its lowest row meets the ground. A blob whose foot ray misses the ground (wall, sky), whose
  foot lies far outside the ground area, or whose metric height or width at that distance
  cannot be a person (a floor patch is flat: upright it is a few decimetres tall) is dropped.
  Blobs cut by the image border are only judged on what the border leaves measurable.
  Merged people are wide, not short, so a wide blob is kept.
* :func:`view_support` (per detection, after clustering): a person standing at a ground spot
  covers foreground in every view that sees the spot, unless something hides them. A
  detection confirmed by fewer views than see its spot (two by default) is a ghost of one
  view's false foreground and is dropped. A spot seen by one view only is kept, so people at
  the edge of coverage are not punished.

Both are pure functions over numpy arrays; cameras at processing resolution.

Convention: world metres, z up, ground z = 0; pixel centres at integer coordinates;
labels (H, W) int, 0 = background.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from .calibration import Camera, GroundArea
from .geometry import ground_points, pixel_rays, project

__all__ = ["BlobGeometry", "blob_geometry", "plausible_blobs", "view_support"]


@dataclass
class BlobGeometry:
    """Each blob of one label image, stood upright on the ground.

    labels: (K,) the blob labels. foot: (K, 3) world foot points, metres (NaN where the foot
    ray misses the ground). height, width: (K,) metres at the foot's distance (NaN where
    unknown). cut_top, cut_bottom, cut_side: (K,) bool, the blob touches that image border.
    """

    labels: np.ndarray
    foot: np.ndarray
    height: np.ndarray
    width: np.ndarray
    cut_top: np.ndarray
    cut_bottom: np.ndarray
    cut_side: np.ndarray


def blob_geometry(labels: np.ndarray, cam: Camera, *, foot_rows: float = 0.05
                  ) -> BlobGeometry:
    """Measure every blob of ``labels`` (H, W) int at the ground where its lowest rows are.

    The foot pixel is the median column of the blob's lowest ``foot_rows`` fraction of rows
    on its lowest row; height is where the ray through the blob's top row (same column)
    reaches the vertical line above the foot point; width is the blob's column span at the
    foot's z-depth (``span * z / fx``).
    """
    lab = np.asarray(labels)
    H, W = lab.shape
    ids = np.unique(lab[lab > 0])
    K = ids.size
    foot = np.full((K, 3), np.nan)
    height = np.full(K, np.nan)
    width = np.full(K, np.nan)
    cut_top = np.zeros(K, bool)
    cut_bottom = np.zeros(K, bool)
    cut_side = np.zeros(K, bool)
    if K == 0:
        return BlobGeometry(ids, foot, height, width, cut_top, cut_bottom, cut_side)
    rr, cc = np.nonzero(lab > 0)
    ll = lab[rr, cc]
    order = np.argsort(ll, kind="stable")
    rr, cc, ll = rr[order], cc[order], ll[order]
    starts = np.searchsorted(ll, ids)
    ends = np.append(starts[1:], ll.size)
    foot_uv = np.zeros((K, 2))
    top_v = np.zeros(K)
    span = np.zeros(K)
    for k, (s, e) in enumerate(zip(starts, ends, strict=True)):
        r, c = rr[s:e], cc[s:e]
        v0, v1 = int(r.min()), int(r.max())
        band = r >= v1 - max(1, int(round(foot_rows * (v1 - v0 + 1))))
        foot_uv[k] = (float(np.median(c[band])), float(v1))
        top_v[k] = v0
        span[k] = float(c.max() - c.min() + 1)
        cut_top[k] = v0 <= 0
        cut_bottom[k] = v1 >= H - 1
        cut_side[k] = c.min() <= 0 or c.max() >= W - 1
    pts, z = ground_points(foot_uv, cam)
    hit = np.isfinite(z)
    foot[hit] = pts[hit]
    width[hit] = span[hit] * z[hit] / cam.K[0, 0]
    # top: the ray through (foot column, top row) at the foot's horizontal distance
    o, dirs = pixel_rays(np.stack([foot_uv[:, 0], top_v], axis=1), cam)
    r_foot = np.hypot(*(pts[:, :2] - o[:2]).T)
    r_dir = np.hypot(dirs[:, 0], dirs[:, 1])
    with np.errstate(divide="ignore", invalid="ignore"):
        s = r_foot / r_dir
    ok = hit & (r_dir > 1e-9)
    height[ok] = o[2] + s[ok] * dirs[ok, 2]
    return BlobGeometry(ids, foot, height, width, cut_top, cut_bottom, cut_side)


def plausible_blobs(labels: np.ndarray, cam: Camera, ground: GroundArea, *,
                    min_height: float = 0.8, max_height: float = 3.5,
                    min_width: float = 0.1, foot_margin: float = 1.0,
                    foot_rows: float = 0.05) -> tuple[np.ndarray, int]:
    """Drop the blobs of ``labels`` that cannot be people (see the module notes).

    labels: (H, W) int labels; cam: the camera at that size; ground: the site's area.
    min_height, max_height: metric height range of an upright blob, metres (a blob cut at
    the top is only held to ``min_height``, one cut at the bottom is not judged on height or
    foot, since its foot is not in the image). min_width: narrowest blob, metres.
    foot_margin: a foot point may lie this far outside the ground area, metres.

    Returns the cleaned (H, W) int32 labels (dropped blobs set to 0) and how many blobs
    were dropped.
    """
    lab = np.asarray(labels).astype(np.int32, copy=False)
    geo = blob_geometry(lab, cam, foot_rows=foot_rows)
    if geo.labels.size == 0:
        return lab, 0
    known = ~geo.cut_bottom
    bad = known & ~np.isfinite(geo.foot[:, 0])                     # foot ray misses ground
    fin = known & np.isfinite(geo.foot[:, 0])
    off = np.zeros_like(bad)
    off[fin] = ~ground.contains(geo.foot[fin], foot_margin)
    bad |= off
    with np.errstate(invalid="ignore"):
        short = fin & ~geo.cut_top & (geo.height < min_height)
        tall = fin & ~geo.cut_top & (geo.height > max_height)
        thin = fin & ~geo.cut_side & (geo.width < min_width)
    bad |= short | tall | thin
    if not bad.any():
        return lab, 0
    lut = np.zeros(int(lab.max()) + 1, np.int32)
    keep_ids = geo.labels[~bad]
    lut[keep_ids] = keep_ids
    return lut[lab], int(bad.sum())


def view_support(xy: np.ndarray, cams: Sequence[Camera], foregrounds: Sequence[np.ndarray], *,
                 heights: Sequence[float] = (0.3, 0.9, 1.5), dilation: int = 2,
                 min_hits: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """How many views see each ground spot, and how many show a person there.

    A vertical person axis stands at each spot (points at ``heights`` metres). A view *sees*
    the spot when the axis's foot and top project inside its image in front of it; it
    *confirms* it when at least ``min_hits`` of the axis points land on its foreground
    (dilated by ``dilation`` pixels, for imperfect positions).

    xy: (M, 2) ground spots, metres; cams: cameras at the foregrounds' sizes; foregrounds:
    per view (H, W) bool or labels (> 0 = foreground).
    Returns (seen (M,) int, confirmed (M,) int).
    """
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    M = xy.shape[0]
    seen = np.zeros(M, np.int64)
    confirmed = np.zeros(M, np.int64)
    if M == 0:
        return seen, confirmed
    hs = np.asarray(list(heights), np.float64)
    pts = np.concatenate([np.repeat(xy, hs.size, axis=0),
                          np.tile(hs, M)[:, None]], axis=1)
    ends = np.concatenate([xy, np.zeros((M, 1))], axis=1)
    tops = np.concatenate([xy, np.full((M, 1), hs.max())], axis=1)
    kernel = (cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * dilation + 1,) * 2)
              if dilation > 0 else None)
    for cam, fg in zip(cams, foregrounds, strict=True):
        m = (np.asarray(fg) > 0).astype(np.uint8)
        if kernel is not None:
            m = cv2.dilate(m, kernel)
        vis = np.ones(M, bool)
        for q in (ends, tops):
            uv, z = project(q, cam)
            vis &= (z > 0) & np.isfinite(uv).all(axis=1)
            vis &= (uv[:, 0] >= 0) & (uv[:, 0] <= cam.width - 1)
            vis &= (uv[:, 1] >= 0) & (uv[:, 1] <= cam.height - 1)
        uv, z = project(pts, cam)
        u = np.clip(np.rint(np.nan_to_num(uv[:, 0], nan=-1.0)), -1, cam.width).astype(np.int64)
        v = np.clip(np.rint(np.nan_to_num(uv[:, 1], nan=-1.0)), -1, cam.height).astype(np.int64)
        inside = (z > 0) & (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
        hit = np.zeros(pts.shape[0], bool)
        hit[inside] = m[v[inside], u[inside]] > 0
        hits = hit.reshape(M, hs.size).sum(axis=1)
        seen += vis
        confirmed += vis & (hits >= min_hits)
    return seen, confirmed
