"""Feet that a mask lost, from person boxes (our addition, not in the paper; DESIGN.md step 3,
before depth).

Cardboard depth stands a blob on its lowest pixels. On real footage the legs are often not
segmented (grey trousers on a grey floor, a person who stood still long enough to fade into
the background model): the blob ends at the hips, its "feet" are the hips, and the ray
through them meets the ground metres behind the person. Measured on terrace-dev at 74.5
MODA: of the 168 people missed outright, the views whose mask held the person alone put
them too far in 172 of 218 cases, and there the blob's bottom lay a median 34 px (of 288)
above the feet.

A person detector sees the whole body, legs included. :func:`box_foot_rows` gives, per
label and column, the row where a box that holds the blob says the feet are, for
:func:`dchm.depth.cardboard_boards` (``foot_floor``) to stand the board on. A box only speaks
for the blob's columns inside its central part (``core``: arms and neighbours stick out at
the sides), and only when the blob lies within the box's rows there (``contain``: a taller
blob, or one that only touches the box, is someone else). Where several boxes speak for one
column the lowest bottom wins, as the lowest pixel does for the cardboard itself.

Pure numpy; pixels at the labels' resolution, boxes ``x1, y1, x2, y2`` in pixel edges (the
:mod:`dchm.person_boxes` convention).
"""

from __future__ import annotations

import numpy as np

__all__ = ["box_foot_rows"]


def box_foot_rows(labels: np.ndarray, boxes: np.ndarray, *, core: float = 0.6,
                  contain: float = 0.9, top_margin: float = 0.1, bottom_margin: float = 0.05,
                  min_gap: float = 0.1, foot_shift: float = 0.0) -> dict[int, np.ndarray]:
    """Per label, the foot row each column should stand on, from person boxes.

    Parameters
    ----------
    labels: (H, W) int labels, 0 = background.
    boxes: (B, 4) float ``x1, y1, x2, y2`` person boxes, pixel edges, in ``labels``' pixels.
    core: the central fraction of a box's width that speaks for the columns (0-1].
    contain: a label takes a box when at least this fraction of its pixels in the box's core
        columns lie within the box's rows (widened by the margins), [0, 1].
    top_margin, bottom_margin: the box's rows widened upwards / downwards by these fractions
        of its height (boxes are loose by a few pixels).
    min_gap: a box lowers a column's foot only when its bottom row lies more than this
        fraction of the box's height below the label's lowest pixel there (else the mask
        has the feet, and the box is just loose).
    foot_shift: the feet stand this fraction of the box's height above its bottom edge
        (boxes are loose below the feet too).

    Returns
    -------
    label -> (W,) int64 foot rows (-1 where no box speaks); only labels with at least one
    column lowered. Rows are the last pixel row above the shifted bottom,
    ``ceil(y2 - foot_shift * (y2 - y1)) - 1``, clipped to the image.
    """
    lab = np.asarray(labels)
    if lab.ndim != 2:
        raise ValueError(f"labels: expected (H, W), got shape {lab.shape}")
    b = np.asarray(boxes, np.float64).reshape(-1, 4)
    if not 0.0 < core <= 1.0:
        raise ValueError(f"core must be in (0, 1], got {core!r}")
    if not 0.0 <= contain <= 1.0:
        raise ValueError(f"contain must be in [0, 1], got {contain!r}")
    H, W = lab.shape
    out: dict[int, np.ndarray] = {}
    for x1, y1, x2, y2 in b:
        h, w = y2 - y1, x2 - x1
        if not (h > 0 and w > 0 and np.isfinite([x1, y1, x2, y2]).all()):
            continue
        c0 = int(np.clip(np.floor(x1 + 0.5 * (1.0 - core) * w), 0, W))
        c1 = int(np.clip(np.ceil(x2 - 0.5 * (1.0 - core) * w), 0, W))
        if c1 <= c0:
            continue
        strip = lab[:, c0:c1]
        rows, cols = np.nonzero(strip > 0)
        if rows.size == 0:
            continue
        vals = strip[rows, cols]
        r_top = y1 - top_margin * h
        r_bot = y2 + bottom_margin * h
        foot = int(np.clip(np.ceil(y2 - foot_shift * h) - 1, 0, H - 1))
        inside = (rows + 0.5 >= r_top) & (rows + 0.5 <= r_bot)
        for v in np.unique(vals):
            sel = vals == v
            if inside[sel].mean() < contain:
                continue
            low = np.full(c1 - c0, -1, np.int64)
            np.maximum.at(low, cols[sel], rows[sel])
            lower = (low >= 0) & (foot > low + min_gap * h)
            if not lower.any():
                continue
            fl = out.setdefault(int(v), np.full(W, -1, np.int64))
            seg = fl[c0:c1]
            seg[lower] = np.maximum(seg[lower], foot)
    return out
