"""Ground position of each detection from the views' bearings (our addition, not in the
paper; DESIGN.md step 8, after clustering).

A view knows the direction of a person far better than their distance: the bearing comes
from the blob's columns, the distance from where the cardboard meets the ground, and that
is wrong when the feet are hidden (by another person, by the image's bottom edge) or when
two people share one blob. So instead of the median of a cluster's points, a detection is
placed where the views' bearing lines cross:

* for a detection at ``x`` and a view at ground position ``C`` (its centre dropped onto the
  ground), the view's evidence is its points within ``lateral`` metres of the ray through
  ``x`` (measured across the ray at ``x``'s distance) and within ``depth_window`` metres of
  ``x``'s distance along it;
* a view with at least ``min_points`` such points gives a bearing (the median angle of its
  points) and a distance (their median distance);
* the position minimises ``sum_v (n_v . (x - C_v))^2 + depth_weight (d_v . (x - C_v) - r_v)^2``
  over those views (``d_v`` the bearing's unit vector, ``n_v`` its normal, ``r_v`` the
  distance): the bearings decide, the distances only steer where the bearings are nearly
  parallel, and one view alone gives its own point back;
* repeated ``iterations`` times from the cluster's median.
"""

from __future__ import annotations

import numpy as np

__all__ = ["bearing_positions"]


def bearing_positions(centres: np.ndarray, points_xy: np.ndarray, point_view: np.ndarray,
                      cam_xy: np.ndarray, *, lateral: float = 0.3, depth_window: float = 1.0,
                      min_points: int = 8, depth_weight: float = 0.05,
                      iterations: int = 2, max_points: int = 800
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Refine detection positions by intersecting the views' bearing lines.

    Parameters
    ----------
    centres: (K, 2) float starting positions (the clusters' medians), metres.
    points_xy: (N, 2) float ground coordinates of the fused points, metres.
    point_view: (N,) int source view of each point (index into ``cam_xy``).
    cam_xy: (V, 2) float camera centres dropped onto the ground, metres.
    lateral: half width of a view's evidence across its ray, metres.
    depth_window: half length of a view's evidence along its ray, metres.
    min_points: fewest evidence points for a view to take part.
    depth_weight: weight of the views' distances against their bearings (unitless, > 0).
    iterations: refinement rounds.
    max_points: each view's points are thinned evenly to at most this many (speed).

    Returns
    -------
    (K, 2) float64 positions, metres, and (K,) int64 the number of views that took part in
    the last round (0: the start position is kept).
    """
    x = np.array(centres, np.float64).reshape(-1, 2)
    pts = np.asarray(points_xy, np.float64).reshape(-1, 2)
    pv = np.asarray(point_view, np.int64).reshape(-1)
    cams = np.asarray(cam_xy, np.float64).reshape(-1, 2)
    used = np.zeros(x.shape[0], np.int64)
    if x.shape[0] == 0 or pts.shape[0] == 0:
        return x, used
    # per view: its points relative to the camera (evenly thinned to ``max_points``: the
    # medians need hundreds, not tens of thousands)
    views = []
    for v in range(cams.shape[0]):
        sel = np.nonzero(pv == v)[0]
        if sel.size > max_points:
            sel = sel[np.linspace(0, sel.size - 1, max_points).astype(np.int64)]
        rel = pts[sel] - cams[v]
        views.append((np.hypot(rel[:, 0], rel[:, 1]), rel))
    K = x.shape[0]
    for _ in range(max(1, int(iterations))):
        A = np.zeros((K, 2, 2))
        b = np.zeros((K, 2))
        used = np.zeros(K, np.int64)
        for v, (r, rel) in enumerate(views):
            if r.size < min_points:
                continue
            rel0 = x - cams[v]
            r0 = np.hypot(rel0[:, 0], rel0[:, 1])
            d0 = rel0 / np.maximum(r0, 1e-9)[:, None]                       # (K, 2)
            ang = np.arctan2(d0[:, :1] * rel[None, :, 1] - d0[:, 1:] * rel[None, :, 0],
                             d0 @ rel.T)                                    # (K, N) rad
            near = (np.abs(ang) * r0[:, None] < lateral) & (
                np.abs(r[None, :] - r0[:, None]) < depth_window)
            ok = (near.sum(axis=1) >= min_points) & (r0 > 1e-6)
            if not ok.any():
                continue
            k = np.nonzero(ok)[0]
            bearing = np.arctan2(d0[k, 1], d0[k, 0]) + _masked_median(ang[k], near[k])
            dist = _masked_median(np.broadcast_to(r, (k.size, r.size)), near[k])
            d = np.stack([np.cos(bearing), np.sin(bearing)], axis=1)          # (k, 2)
            n = np.stack([-d[:, 1], d[:, 0]], axis=1)
            A[k] += n[:, :, None] * n[:, None, :] + depth_weight * d[:, :, None] * d[:, None, :]
            b[k] += n * (n @ cams[v])[:, None] + depth_weight * d * (d @ cams[v] + dist)[:, None]
            used[k] += 1
        have = used > 0
        if have.any():
            x = x.copy()
            x[have] = np.linalg.solve(A[have], b[have][:, :, None])[:, :, 0]
    return x, used


def _masked_median(values: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Row medians of ``values`` (K, N) over the entries where ``mask`` (K, N) holds (each
    row has at least one)."""
    v = np.sort(np.where(mask, values, np.inf), axis=1)
    c = mask.sum(axis=1)
    rows = np.arange(v.shape[0])
    return 0.5 * (v[rows, (c - 1) // 2] + v[rows, c // 2])
