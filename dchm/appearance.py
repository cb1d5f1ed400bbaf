"""Appearance descriptors of detected people, from the detector's own masks (no re-ID weights).

A person's descriptor is, per height band of their mask (``bands`` equal slices of the mask's
rows, top first: head/torso/legs for 3), a joint hue x saturation histogram of the mask's
pixels (``bins`` x ``bins`` cells, HSV from OpenCV: hue over 0..180, saturation 0..255),
each band normalised to sum 1 (a band with no pixels stays all zero). Shape
``(bands * bins * bins,)`` float32, bands in order. Hue and saturation are used (not the
brightness) so that the same clothes seen by cameras with different exposure look alike.

:func:`descriptors_for` gives a detection's descriptor from the views that see it, using
``Detection.masks`` (camera -> label in ``DetectionResult.masks``): one block per camera
and band (``cameras=`` the site's camera names; what the tracker uses), or the views
combined (the mean of their band histograms). :func:`distance` is the
Bhattacharyya (Hellinger) distance in ``[0, 1]``, averaged over the bands both descriptors
have; :data:`MISSING` when they share none (an uninformative, middle value).

Quick use::

    res = detector.detect(images)
    desc = descriptors_for(res.detections, res.masks, images)   # (N, D) float32
    d = distance(desc[0], desc[1])                                # 0 = same colours
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import cv2
import numpy as np

__all__ = ["MISSING", "descriptor", "descriptors_for", "distance", "distance_matrix",
           "label_histograms"]

#: the distance between descriptors with no band in common (or an empty one)
MISSING = 0.5


def _size(bands: int, bins: int) -> int:
    if not (isinstance(bands, int) and bands >= 1 and isinstance(bins, int) and bins >= 1):
        raise ValueError(f"appearance: bands and bins must be integers >= 1, got {bands}, "
                         f"{bins}")
    return bands * bins * bins


def descriptor(image: np.ndarray, mask: np.ndarray, bands: int = 3, bins: int = 8
               ) -> np.ndarray:
    """The descriptor of the pixels where ``mask`` is true.

    image: (H, W, 3) uint8 RGB; mask: (h, w) bool (any size: the image is sampled at the
    mask's resolution, nearest pixel). Returns ``(bands * bins * bins,)`` float32; each
    band's ``bins * bins`` block sums to 1, or is all zero when the band has no pixels (an
    empty mask gives all zeros).
    """
    n = _size(bands, bins)
    labels = np.asarray(mask, bool).astype(np.int32)
    got = label_histograms(image, labels, bands, bins).get(1)
    return np.zeros(n, np.float32) if got is None else got.reshape(n)


def label_histograms(image: np.ndarray, labels: np.ndarray, bands: int = 3, bins: int = 8,
                     stride: int = 1) -> dict[int, np.ndarray]:
    """Every mask of one view at once: label -> ``(bands, bins * bins)`` float32 histograms
    (see :func:`descriptor`) for each label > 0 of ``labels`` ((h, w) int; ``image`` (H, W,
    3) uint8 RGB at any resolution, sampled at the labels' resolution, nearest pixel). One
    colour conversion and one histogram pass per view. stride: sample every ``stride``-th
    row and column of the labels (2 = a quarter of the pixels, 4x faster, nearly the same
    histograms)."""
    from scipy.ndimage import find_objects

    _size(bands, bins)
    labels = np.asarray(labels)
    h, w = labels.shape
    out: dict[int, np.ndarray] = {}
    if not (isinstance(stride, int) and stride >= 1):
        raise ValueError(f"appearance: stride must be an integer >= 1, got {stride!r}")
    rr, cc = np.nonzero(labels[::stride, ::stride] > 0)
    if rr.size == 0:
        return out
    rr, cc = rr * stride, cc * stride
    lab = labels[rr, cc].astype(np.int64)
    image = np.asarray(image)
    H, W = image.shape[:2]
    if (H, W) != (h, w):
        px = image[np.minimum((rr * H) // h, H - 1), np.minimum((cc * W) // w, W - 1), :3]
    else:
        px = image[rr, cc, :3]
    hsv = cv2.cvtColor(np.ascontiguousarray(px, np.uint8).reshape(-1, 1, 3),
                       cv2.COLOR_RGB2HSV).reshape(-1, 3)
    hue = np.minimum(hsv[:, 0].astype(np.int64) * bins // 180, bins - 1)
    sat = np.minimum(hsv[:, 1].astype(np.int64) * bins // 256, bins - 1)
    # each mask's rows, from the sampled grid (find_objects on it costs 1 / stride**2)
    objs = find_objects(np.ascontiguousarray(labels[::stride, ::stride], np.int32))
    top = np.zeros(len(objs) + 1, np.int64)
    tall = np.ones(len(objs) + 1, np.int64)
    for k, sl in enumerate(objs, start=1):
        if sl is not None:
            top[k] = sl[0].start * stride
            tall[k] = max((sl[0].stop - sl[0].start) * stride, 1)
    band = np.minimum(((rr - top[lab]) * bands) // tall[lab], bands - 1)
    cells = bins * bins
    key = (lab * bands + band) * cells + hue * bins + sat
    hist = np.bincount(key, minlength=(len(objs) + 1) * bands * cells).astype(np.float64)
    hist = hist.reshape(len(objs) + 1, bands, cells)
    tot = hist.sum(axis=2, keepdims=True)
    hist = np.divide(hist, tot, out=np.zeros_like(hist), where=tot > 0).astype(np.float32)
    for k in np.flatnonzero(tot.reshape(len(objs) + 1, bands).sum(axis=1) > 0):
        out[int(k)] = hist[k]
    return out


def descriptors_for(detections: Sequence[Any], masks: Mapping[str, np.ndarray],
                    images: Mapping[str, np.ndarray], bands: int = 3, bins: int = 8,
                    cameras: Sequence[str] | None = None, stride: int = 1) -> np.ndarray:
    """(N, D) float32: per detection, the descriptors of the views that see it.

    detections: objects with a ``masks`` mapping camera -> label
    (:class:`dchm.pipeline.Detection`); masks: camera -> (h, w) int label image
    (``DetectionResult.masks``); images: camera -> (H, W, 3) uint8 RGB (any resolution).

    cameras: ``None`` = the views combined, ``D = bands * bins * bins``: per band the mean
    of the views' histograms over the views with pixels in that band (each band still sums
    to 1 or is zero). A list of camera names (the site's, in a fixed order) = one block per
    camera and band, ``D = len(cameras) * bands * bins * bins``, camera-major, zero where
    that camera does not see the detection. Per camera is what a tracker should compare: a
    static camera sees a person's clothes in the same colours frame after frame, while two
    cameras' white balance and exposure differ (on EPFL Terrace, the chance that a person
    looks closer to themselves 1 s later than to someone within 2 m rises from 0.85 to
    0.93). :func:`distance_matrix` takes either layout with ``bands = D // (bins * bins)``.
    stride: mask pixels sampled (:func:`label_histograms`). A detection with no known mask
    gets zeros.
    """
    _size(bands, bins)
    cells = bins * bins
    order = {c: i for i, c in enumerate(cameras)} if cameras is not None else None
    blocks = len(order) * bands if order is not None else bands
    out = np.zeros((len(detections), blocks, cells), np.float32)
    per_view: dict[str, dict[int, np.ndarray]] = {}
    for i, det in enumerate(detections):
        acc = np.zeros((bands, cells), np.float64)
        seen = np.zeros(bands, np.int64)
        for cam, lab in (getattr(det, "masks", None) or {}).items():
            if cam not in masks or cam not in images:
                continue
            if order is not None and cam not in order:
                continue
            if cam not in per_view:
                per_view[cam] = label_histograms(images[cam], masks[cam], bands, bins,
                                                 stride)
            d = per_view[cam].get(int(lab))
            if d is None:
                continue
            if order is not None:
                k = order[cam] * bands
                out[i, k:k + bands] = d
                continue
            has = d.sum(axis=1) > 0
            acc[has] += d[has]
            seen += has
        if order is None:
            ok = seen > 0
            out[i, ok] = (acc[ok] / seen[ok, None]).astype(np.float32)
    return out.reshape(len(detections), blocks * cells)


def distance_matrix(a: np.ndarray, b: np.ndarray, bands: int = 3) -> np.ndarray:
    """(A, B) Bhattacharyya distances between the rows of ``a`` (A, D) and ``b`` (B, D),
    each a descriptor of ``bands`` bands: per band ``sqrt(1 - sum(sqrt(p * q)))``, averaged
    over the bands both have; :data:`MISSING` where they share no band."""
    a = np.asarray(a, np.float64).reshape(len(a), bands, -1)
    b = np.asarray(b, np.float64).reshape(len(b), bands, -1)
    bc = np.einsum("ikn,jkn->ijk", np.sqrt(a), np.sqrt(b))  # (A, B, bands)
    both = (a.sum(axis=2) > 0)[:, None, :] & (b.sum(axis=2) > 0)[None, :, :]
    d = np.sqrt(np.clip(1.0 - bc, 0.0, 1.0))
    k = both.sum(axis=2)
    mean = np.where(both, d, 0.0).sum(axis=2) / np.maximum(k, 1)
    return np.where(k > 0, mean, MISSING)


def distance(a: np.ndarray, b: np.ndarray, bands: int = 3) -> float:
    """Bhattacharyya distance of two descriptors, in ``[0, 1]`` (0 = the same colours;
    :data:`MISSING` when they share no band); see :func:`distance_matrix`."""
    return float(distance_matrix(np.asarray(a)[None], np.asarray(b)[None], bands)[0, 0])
