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
                      iterations: int = 2) -> tuple[np.ndarray, np.ndarray]:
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
    # per view: polar coordinates of its points around the camera
    polar = []
    for v in range(cams.shape[0]):
        sel = np.nonzero(pv == v)[0]
        rel = pts[sel] - cams[v]
        polar.append((np.hypot(rel[:, 0], rel[:, 1]), np.arctan2(rel[:, 1], rel[:, 0])))
    for _ in range(max(1, int(iterations))):
        used[:] = 0
        new = x.copy()
        for k in range(x.shape[0]):
            A = np.zeros((2, 2))
            b = np.zeros(2)
            n_views = 0
            for v, (r, th) in enumerate(polar):
                if r.size < min_points:
                    continue
                rel0 = x[k] - cams[v]
                r0 = float(np.hypot(*rel0))
                if r0 < 1e-6:
                    continue
                th0 = float(np.arctan2(rel0[1], rel0[0]))
                dth = np.angle(np.exp(1j * (th - th0)))
                near = (np.abs(dth) * r0 < lateral) & (np.abs(r - r0) < depth_window)
                if int(near.sum()) < min_points:
                    continue
                bearing = th0 + float(np.median(dth[near]))
                dist = float(np.median(r[near]))
                d = np.array([np.cos(bearing), np.sin(bearing)])
                n = np.array([-d[1], d[0]])
                A += np.outer(n, n) + depth_weight * np.outer(d, d)
                b += n * float(n @ cams[v]) + depth_weight * d * (float(d @ cams[v]) + dist)
                n_views += 1
            if n_views:
                new[k] = np.linalg.solve(A, b)
                used[k] = n_views
        x = new
    return x, used
