"""Per-ID DBSCAN, confidence normalisation, ground-plane NMS and the area crop (DESIGN.md
steps 7 and 8). Pure numpy + scikit-learn's DBSCAN.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from sklearn.cluster import DBSCAN

from .calibration import Camera, GroundArea
from .config import ClusteringConfig
from .geometry import project
from .rows import unique_int_rows

__all__ = [
    "Cluster",
    "dbscan_ground",
    "cluster_by_id",
    "split_by_masks",
    "cluster_view_counts",
    "cluster_view_masks",
    "mask_counts",
    "dominant_masks",
    "cluster_masks",
    "mask_owners",
    "expected_points",
    "cluster_confidence",
    "ground_nms",
    "crop_to_area",
]


@dataclass
class Cluster:
    """One person candidate.

    centre: (2,) float64 ground position (median x, y), metres.
    members: (K,) int64 indices of its points.
    id: the matching ID it came from.
    confidence: filled in by :func:`cluster_confidence`.
    """

    centre: np.ndarray
    members: np.ndarray
    id: int
    confidence: float = 0.0


def dbscan_ground(xy: np.ndarray, eps: float, min_samples: int, cell: float | None = None,
                  groups: np.ndarray | None = None) -> np.ndarray:
    """DBSCAN on ground points, accelerated by binning, optionally within groups.

    Points are binned into square cells of ``cell`` metres (default ``eps / 4``) and DBSCAN
    runs on the occupied cell centres weighted by their point counts (``min_samples``
    counts points), so dense clouds cost what their footprint costs. With ``groups``
    ((N,) int), points of different groups are never neighbours (one DBSCAN call for all).

    xy: (N, 2) metres. Returns (N,) int64 cluster labels, -1 = noise.
    """
    xy = np.asarray(xy, np.float64)
    if xy.shape[0] == 0:
        return np.zeros(0, np.int64)
    cell = cell or eps / 4.0
    g = np.zeros(xy.shape[0], np.int64) if groups is None else np.asarray(groups, np.int64)
    q = np.concatenate([g[:, None], np.floor(xy / cell).astype(np.int64)], axis=1)
    keys, inv, counts = unique_int_rows(q, return_inverse=True, return_counts=True)
    # groups far apart in a third coordinate: never within eps of each other
    sep = 10.0 * eps + 1.0
    gid = np.unique(keys[:, 0], return_inverse=True)[1].reshape(-1)
    feats = np.concatenate([(keys[:, 1:] + 0.5) * cell, (gid * sep)[:, None]], axis=1)
    lab = DBSCAN(eps=eps, min_samples=min_samples).fit(feats, sample_weight=counts).labels_
    return lab[inv].astype(np.int64)


def cluster_by_id(xy: np.ndarray, ids: np.ndarray, config: ClusteringConfig | None = None
                  ) -> list[Cluster]:
    """Per ID with more than ``tau_cluster`` points: DBSCAN on (x, y); each cluster's
    centre is the median x, y of its points (clusters of ``tau_cluster`` points or fewer
    are dropped too).

    xy: (N, 2) ground coordinates of the Gaussians, metres; ids: (N,) matching IDs.
    """
    cfg = config or ClusteringConfig()
    out: list[Cluster] = []
    ids = np.asarray(ids, np.int64)
    if ids.size == 0:
        return out
    uniq, inv, counts = np.unique(ids, return_inverse=True, return_counts=True)
    big = np.nonzero(counts[inv.reshape(-1)] > cfg.tau_cluster)[0]
    if big.size == 0:
        return out
    lab = dbscan_ground(xy[big], cfg.eps, cfg.min_samples, groups=ids[big])
    ok = lab >= 0
    big, lab = big[ok], lab[ok]
    order = np.argsort(lab, kind="stable")
    _, starts, sizes = np.unique(lab[order], return_index=True, return_counts=True)
    for st, n in zip(starts, sizes, strict=True):
        if n <= cfg.tau_cluster:
            continue
        mem = big[order[st:st + n]]
        out.append(Cluster(np.median(xy[mem], axis=0), mem, int(ids[mem[0]])))
    return out


def expected_points(xy: np.ndarray, cams: Sequence[Camera], stride: int,
                    person_width: float, person_height: float, *,
                    clip_to_image: bool = False) -> np.ndarray:
    """Points a fully visible person at each ground spot would give in each view.

    A person is a ``person_width x person_height`` metre board at the spot; in a view whose
    image contains the board's centre (in front of the camera), it covers
    ``(fx w / z) (fy h / z)`` pixels at its z-depth, i.e. that over ``stride^2`` sampled
    points; elsewhere 0. With ``clip_to_image`` only the part of that footprint inside the
    image counts (a person whose legs the image's bottom edge cuts off cannot give the
    points of the legs): the footprint is the board's rows from its foot to its top at the
    centre's column, ``fx w / z`` pixels wide, clipped to the image.

    xy: (M, 2) metres; cams at processing resolution. Returns (M, V) float64 points.
    """
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    pts = np.concatenate([xy, np.full((xy.shape[0], 1), person_height / 2)], axis=1)
    out = np.zeros((xy.shape[0], len(cams)))
    for j, cam in enumerate(cams):
        uv, z = project(pts, cam)
        inside = (z > 0) & np.isfinite(uv).all(axis=1)
        inside &= (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (
            uv[:, 1] < cam.height)
        with np.errstate(divide="ignore", invalid="ignore"):
            wpx = cam.K[0, 0] * person_width / z
            hpx = cam.K[1, 1] * person_height / z
            if clip_to_image:
                foot, _ = project(np.concatenate([xy, np.zeros((xy.shape[0], 1))], axis=1), cam)
                top, _ = project(np.concatenate([xy, np.full((xy.shape[0], 1), person_height)],
                                                axis=1), cam)
                v0 = np.minimum(foot[:, 1], top[:, 1])
                v1 = np.maximum(foot[:, 1], top[:, 1])
                # the board's own height in the image where foot and top project, else fy h / z
                span = np.where(np.isfinite(v1 - v0) & (v1 > v0), v1 - v0, hpx)
                mid = np.where(np.isfinite(v0 + v1), 0.5 * (v0 + v1), uv[:, 1])
                v0, v1 = mid - 0.5 * span, mid + 0.5 * span
                u0, u1 = uv[:, 0] - 0.5 * wpx, uv[:, 0] + 0.5 * wpx
                frac_v = (np.clip(v1, 0, cam.height) - np.clip(v0, 0, cam.height)) / span
                frac_u = (np.clip(u1, 0, cam.width) - np.clip(u0, 0, cam.width)) / wpx
                px = wpx * hpx * np.clip(frac_u, 0, 1) * np.clip(frac_v, 0, 1)
            else:
                px = wpx * hpx
        out[:, j] = np.where(inside, px / stride**2, 0.0)
    return out


def split_by_masks(clusters: Sequence[Cluster], xy: np.ndarray, views: np.ndarray,
                   labels: np.ndarray, *, separation: float, min_points: int,
                   tau_cluster: int) -> list[Cluster]:
    """Split clusters in which one view sees several people apart (our addition).

    Label matching gives every mask that overlaps an ID the same ID, so two people who form
    one blob in one view, and two blobs in another, end up as one cluster: one detection
    for two. Within a cluster, the view with the most masks whose ground centres (median
    x, y of a mask's points, at least ``min_points`` of them) lie at least ``separation``
    metres apart names the people; every point of the cluster goes to the nearest of those
    centres, and each part with more than ``tau_cluster`` points becomes a cluster of the
    same ID. Clusters no view splits are returned unchanged.

    clusters: from :func:`cluster_by_id`; xy: (N, 2) ground coordinates, metres; views,
    labels: (N,) each point's source view and mask label. separation <= 0: no split.
    """
    if separation <= 0:
        return list(clusters)
    xy = np.asarray(xy, np.float64)
    views = np.asarray(views, np.int64)
    labels = np.asarray(labels, np.int64)
    out: list[Cluster] = []
    for c in clusters:
        mem = c.members
        masks, inv, cnt = unique_int_rows(np.stack([views[mem], labels[mem]], axis=1),
                                          return_inverse=True, return_counts=True)
        best: np.ndarray | None = None
        for v in np.unique(masks[:, 0]):
            idx = [i for i in np.nonzero(masks[:, 0] == v)[0] if cnt[i] >= min_points]
            if len(idx) < 2:
                continue
            idx.sort(key=lambda i: -cnt[i])  # the mask with most points first
            cents: list[np.ndarray] = []
            for i in idx:
                ci = np.median(xy[mem[inv == i]], axis=0)
                if all(np.hypot(*(ci - o)) >= separation for o in cents):
                    cents.append(ci)
            if len(cents) >= 2 and (best is None or len(cents) > len(best)):
                best = np.stack(cents)
        if best is None:
            out.append(c)
            continue
        d = ((xy[mem][:, None, :] - best[None]) ** 2).sum(axis=2)
        part = np.argmin(d, axis=1)
        for k in range(len(best)):
            sub = mem[part == k]
            if sub.size > tau_cluster:
                out.append(Cluster(np.median(xy[sub], axis=0), sub, c.id, c.confidence))
    return out


def cluster_view_counts(clusters: Sequence[Cluster], point_views: np.ndarray,
                        n_views: int) -> np.ndarray:
    """(K, n_views) int64: how many of each cluster's points come from each view.

    point_views: (N,) source view of every point."""
    if not clusters:
        return np.zeros((0, n_views), np.int64)
    return np.stack([np.bincount(point_views[c.members], minlength=n_views)[:n_views]
                     for c in clusters])


def dominant_masks(clusters: Sequence[Cluster], point_views: np.ndarray,
                   point_labels: np.ndarray, n_views: int,
                   counts: np.ndarray | None = None) -> np.ndarray:
    """(K, 2) int64 ``(view, label)`` of the mask that gave each cluster most of its points,
    in the view that gave the most (-1, -1 for a cluster without points).

    point_views, point_labels: (N,) source view and mask label of every point; counts: the
    clusters' :func:`cluster_view_counts`, when already computed.
    """
    out = np.full((len(clusters), 2), -1, np.int64)
    if not clusters:
        return out
    if counts is None:
        counts = cluster_view_counts(clusters, point_views, n_views)
    for i, c in enumerate(clusters):
        v = int(np.argmax(counts[i]))
        if counts[i, v] == 0:
            continue
        lab = point_labels[c.members][point_views[c.members] == v]
        vals, n = np.unique(lab, return_counts=True)
        out[i] = (v, int(vals[np.argmax(n)]))
    return out


MaskCounts = tuple[np.ndarray, np.ndarray]


def mask_counts(clusters: Sequence[Cluster], point_views: np.ndarray,
                point_labels: np.ndarray) -> list[MaskCounts]:
    """Per cluster, its masks and their point counts: ``(keys, n)`` with keys (K, 2) int
    ``(view, label)`` (sorted) and n (K,) int, the points each mask gave it."""
    out = []
    labels = np.asarray(point_labels, np.int64)
    views = np.asarray(point_views, np.int64)
    # one int64 per (view, label): a 1-D unique is many times faster than a row unique
    span = int(labels.max()) + 1 if labels.size else 1
    for c in clusters:
        if len(c.members) == 0:
            out.append((np.zeros((0, 2), np.int64), np.zeros(0, np.int64)))
            continue
        flat, n = np.unique(views[c.members] * span + labels[c.members], return_counts=True)
        out.append((np.stack([flat // span, flat % span], axis=1), n))
    return out


def cluster_masks(clusters: Sequence[Cluster], point_views: np.ndarray,
                  point_labels: np.ndarray, min_points: int,
                  counts: list[MaskCounts] | None = None) -> list[set[tuple[int, int]]]:
    """Per cluster, the ``(view, label)`` masks that gave it at least ``min_points`` points
    (``counts``: the clusters' :func:`mask_counts`, when already computed)."""
    if counts is None:
        counts = mask_counts(clusters, point_views, point_labels)
    return [{(int(v), int(lab)) for (v, lab), k in zip(vals, n, strict=True)
             if k >= min_points} for vals, n in counts]


def mask_owners(clusters: Sequence[Cluster], point_views: np.ndarray,
                point_labels: np.ndarray, min_points: int,
                counts: list[MaskCounts] | None = None) -> dict[tuple[int, int], list[int]]:
    """``(view, label)`` mask -> the indices of the clusters it gave at least
    ``min_points`` points (:func:`cluster_masks`, inverted; ``counts`` as there)."""
    out: dict[tuple[int, int], list[int]] = {}
    for i, keys in enumerate(cluster_masks(clusters, point_views, point_labels, min_points,
                                           counts)):
        for key in keys:
            out.setdefault(key, []).append(i)
    return out


def cluster_view_masks(clusters: Sequence[Cluster], point_views: np.ndarray,
                       point_labels: np.ndarray, min_points: int,
                       counts: list[MaskCounts] | None = None) -> list[dict[int, int]]:
    """Per cluster, view -> the label of the mask that gave it the most points in that view
    (views where no mask gave ``min_points`` points are left out; ties: the lower label;
    ``counts``: the clusters' :func:`mask_counts`, when already computed)."""
    if counts is None:
        counts = mask_counts(clusters, point_views, point_labels)
    out = []
    for vals, n in counts:
        best: dict[int, tuple[int, int]] = {}
        for (v, lab), k in zip(vals, n, strict=True):
            if k >= min_points and k > best.get(int(v), (-1, 0))[1]:
                best[int(v)] = (int(lab), int(k))
        out.append({v: lab for v, (lab, _) in best.items()})
    return out


def cluster_confidence(clusters: Sequence[Cluster], point_views: np.ndarray,
                       cams: Sequence[Camera], stride: int,
                       config: ClusteringConfig | None = None,
                       counts: np.ndarray | None = None) -> np.ndarray:
    """Confidence per cluster, normalised for the pixels a person covers at that distance.

    ``"best_view"``: max over views of (cluster points from that view / expected points);
    ``"views"``: all points / the sum of expected points over the views that see the spot;
    ``"none"``: the raw point count. point_views: (N,) source view of every point.
    counts: the clusters' :func:`cluster_view_counts`, when already computed.
    Returns (K,) float64 and writes it into each cluster's ``confidence``.
    """
    cfg = config or ClusteringConfig()
    if not clusters:
        return np.zeros(0)
    V = len(cams)
    if counts is None:
        counts = cluster_view_counts(clusters, point_views, V)
    if cfg.normalise == "none":
        conf = counts.sum(axis=1).astype(np.float64)
    else:
        exp = expected_points(np.stack([c.centre for c in clusters]), cams, stride,
                              cfg.person_width, cfg.person_height,
                              clip_to_image=cfg.clip_expected)
        if cfg.normalise == "views":
            conf = counts.sum(axis=1) / np.maximum(exp.sum(axis=1), 1.0)
        else:
            with np.errstate(divide="ignore", invalid="ignore"):
                ratio = np.where(exp > 0, counts / np.maximum(exp, 1e-9), 0.0)
            conf = ratio.max(axis=1)
    for c, s in zip(clusters, conf, strict=True):
        c.confidence = float(s)
    return conf


def ground_nms(xy: np.ndarray, scores: np.ndarray, radius: float) -> np.ndarray:
    """Greedy NMS on the ground: keep the best; drop others within ``radius`` metres.

    xy: (K, 2) metres; scores: (K,). Returns kept indices, best first."""
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    order = np.argsort(-np.asarray(scores), kind="stable")
    keep: list[int] = []
    alive = np.ones(xy.shape[0], bool)
    for i in order:
        if not alive[i]:
            continue
        keep.append(int(i))
        d = np.hypot(*(xy - xy[i]).T)
        alive &= d >= radius
    return np.asarray(keep, np.int64)


def crop_to_area(xy: np.ndarray, ground: GroundArea, margin: float = 0.0) -> np.ndarray:
    """(K,) bool: detections inside the ground area grown by ``margin`` metres."""
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    return ground.contains(xy, margin)
