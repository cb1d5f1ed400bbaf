"""Appearance descriptors of detected people, from the detector's own masks (no re-ID weights).

A person's descriptor is, per height band of their mask (``bands`` equal slices of the mask's
rows, top first: head/torso/legs for 3), a joint hue x saturation histogram of the mask's
pixels (``bins`` x ``bins`` cells, HSV from OpenCV: hue over 0..180, saturation 0..255),
each band normalised to sum 1 (a band with no pixels stays all zero). Shape
``(bands * bins * bins,)`` float32, bands in order. Hue and saturation are used (not the
brightness) so that the same clothes seen by cameras with different exposure look alike.

:func:`descriptors_for` combines the views that see a detection (the mean of their band
histograms, band by band, over the views with pixels in that band) using
``Detection.masks`` (camera -> label in ``DetectionResult.masks``). :func:`distance` is the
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

__all__ = ["MISSING", "descriptor", "descriptors_for", "distance", "distance_matrix"]

#: the distance between descriptors with no band in common (or an empty one)
MISSING = 0.5
#: at most this many pixels per band are histogrammed (evenly subsampled), for speed
MAX_PIXELS = 4000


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
    mask = np.asarray(mask, bool)
    out = np.zeros((bands, bins * bins), np.float32)
    rr, cc = np.nonzero(mask)
    if rr.size == 0:
        return out.reshape(n)
    image = np.asarray(image)
    h, w = mask.shape
    H, W = image.shape[:2]
    if (H, W) != (h, w):
        rr_i = np.minimum((rr * H) // h, H - 1)
        cc_i = np.minimum((cc * W) // w, W - 1)
    else:
        rr_i, cc_i = rr, cc
    top, bottom = int(rr.min()), int(rr.max()) + 1
    band = np.minimum(((rr - top) * bands) // max(bottom - top, 1), bands - 1)
    px = image[rr_i, cc_i, :3].astype(np.uint8).reshape(-1, 1, 3)
    hsv = cv2.cvtColor(px, cv2.COLOR_RGB2HSV).reshape(-1, 3)
    hue = np.minimum(hsv[:, 0].astype(np.int64) * bins // 180, bins - 1)
    sat = np.minimum(hsv[:, 1].astype(np.int64) * bins // 256, bins - 1)
    cell = hue * bins + sat
    for b in range(bands):
        sel = np.flatnonzero(band == b)
        if sel.size == 0:
            continue
        if sel.size > MAX_PIXELS:
            sel = sel[np.linspace(0, sel.size - 1, MAX_PIXELS).astype(np.int64)]
        hist = np.bincount(cell[sel], minlength=bins * bins).astype(np.float32)
        out[b] = hist / hist.sum()
    return out.reshape(n)


def descriptors_for(detections: Sequence[Any], masks: Mapping[str, np.ndarray],
                    images: Mapping[str, np.ndarray], bands: int = 3, bins: int = 8
                    ) -> np.ndarray:
    """(N, D) float32: per detection, its views' descriptors combined.

    detections: objects with a ``masks`` mapping camera -> label
    (:class:`dchm.pipeline.Detection`); masks: camera -> (h, w) int label image
    (``DetectionResult.masks``); images: camera -> (H, W, 3) uint8 RGB (any resolution).
    Per band, the mean of the views' histograms over the views with pixels in that band
    (so each band still sums to 1 or is zero). A detection with no known mask gets zeros.
    """
    n = _size(bands, bins)
    out = np.zeros((len(detections), bands, bins * bins), np.float32)
    for i, det in enumerate(detections):
        acc = np.zeros((bands, bins * bins), np.float64)
        seen = np.zeros(bands, np.int64)
        for cam, lab in (getattr(det, "masks", None) or {}).items():
            if cam not in masks or cam not in images:
                continue
            d = descriptor(images[cam], np.asarray(masks[cam]) == lab, bands, bins)
            d = d.reshape(bands, -1)
            has = d.sum(axis=1) > 0
            acc[has] += d[has]
            seen += has
        ok = seen > 0
        out[i, ok] = (acc[ok] / seen[ok, None]).astype(np.float32)
    return out.reshape(len(detections), n)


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
