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

People who share one blob (a group, one behind the other) are one board at the nearest
one's feet. :func:`split_by_boxes` cuts a blob that holds two or more boxes standing apart
into one part per box (each pixel to the box whose centre column is nearest, in box widths)
and stands each part on its own box's feet: the person behind gets their own distance
instead of the front person's (terrace-dev all frames, scratch run: merged people 50 -> 24).

Pure numpy; pixels at the labels' resolution, boxes ``x1, y1, x2, y2`` in pixel edges (the
:mod:`dchm.person_boxes` convention).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

__all__ = ["ViewFeet", "box_feet", "box_foot_rows", "boxed_labels", "foot_args",
           "split_by_boxes"]


@dataclass
class ViewFeet:
    """What person boxes say about one view's feet, for :func:`dchm.depth.cardboard_boards`.

    floor: label -> (W,) int64 rows a label's foot lies at least as low as (-1 = no word).
    rows: label -> (W,) int64 rows a label's foot lies at exactly (-1 = no word): the parts
        of blobs :func:`split_by_boxes` cut, each standing on its own box.
    boxed: the labels a person box holds (:func:`boxed_labels`): a person detector saw a
        person there, whatever the feet.
    """

    floor: dict[int, np.ndarray] = field(default_factory=dict)
    rows: dict[int, np.ndarray] = field(default_factory=dict)
    boxed: frozenset[int] = frozenset()

    def resized(self, shape_from: tuple[int, int], shape_to: tuple[int, int]) -> ViewFeet:
        """The same feet for labels resized from ``shape_from`` (H, W) to ``shape_to`` the
        way ``cv2.resize(labels, ..., interpolation=cv2.INTER_NEAREST)`` moves them: each
        target column takes its source column's row, and a row becomes the lowest target row
        that samples a source row at or above it (where a blob reaching down to that row
        ends after the resize); -1 stays -1."""
        (h0, w0), (h1, w1) = shape_from, shape_to
        if (h0, w0) == (h1, w1):
            return self
        # the column of the source that INTER_NEAREST samples for each target column
        src = np.minimum((np.arange(w1) * (w0 / w1)).astype(np.int64), w0 - 1)

        def one(fr: np.ndarray) -> np.ndarray:
            r = np.asarray(fr, np.int64).reshape(w0)[src]
            # target row y samples source row floor(y * h0 / h1): the last one <= r
            scaled = np.ceil((r + 1) * (h1 / h0)).astype(np.int64) - 1
            return np.where(r >= 0, np.clip(scaled, 0, h1 - 1), -1)

        return ViewFeet({k: one(v) for k, v in self.floor.items()},
                        {k: one(v) for k, v in self.rows.items()}, self.boxed)


def foot_args(feet: ViewFeet | None) -> dict[str, dict[int, np.ndarray] | None]:
    """The ``foot_floor`` / ``foot_rows`` arguments of :func:`dchm.depth.cardboard_boards`
    (and :func:`~dchm.depth.view_cardboard`) for one view's feet (``None``: no feet)."""
    if feet is None:
        return {"foot_floor": None, "foot_rows": None}
    return {"foot_floor": feet.floor, "foot_rows": feet.rows}


def _holds(rows: np.ndarray, cols: np.ndarray, box: np.ndarray, core: float, contain: float,
           top_margin: float, bottom_margin: float, min_pixels: int = 1) -> bool:
    """Whether a blob's pixels (rows, cols) in the box's core columns lie within its rows."""
    x1, y1, x2, y2 = box
    h, w = y2 - y1, x2 - x1
    c0, c1 = x1 + 0.5 * (1.0 - core) * w, x2 - 0.5 * (1.0 - core) * w
    inc = (cols + 0.5 >= c0) & (cols + 0.5 <= c1)
    if inc.sum() < min_pixels:
        return False
    r = rows[inc] + 0.5
    return bool(((r >= y1 - top_margin * h) & (r <= y2 + bottom_margin * h)).mean() >= contain)


def _blobs(lab: np.ndarray) -> Iterator[tuple[int, np.ndarray, np.ndarray]]:
    """Yield ``(label, rows, cols)`` of each label > 0 of ``lab``, ascending (one sort)."""
    rr, cc = np.nonzero(lab > 0)
    vv = lab[rr, cc]
    order = np.argsort(vv, kind="stable")
    rr, cc, vv = rr[order], cc[order], vv[order]
    starts = np.flatnonzero(np.r_[True, vv[1:] != vv[:-1]])
    ends = np.r_[starts[1:], vv.size]
    for s, e in zip(starts, ends, strict=True):
        yield int(vv[s]), rr[s:e], cc[s:e]


def _foot_row(box: np.ndarray, foot_shift: float, height: int) -> int:
    x1, y1, x2, y2 = box
    return int(np.clip(np.ceil(y2 - foot_shift * (y2 - y1)) - 1, 0, height - 1))


def _valid_boxes(boxes: np.ndarray) -> np.ndarray:
    b = np.asarray(boxes, np.float64).reshape(-1, 4)
    ok = np.isfinite(b).all(axis=1) & (b[:, 2] > b[:, 0]) & (b[:, 3] > b[:, 1])
    return b[ok]


def split_by_boxes(labels: np.ndarray, boxes: np.ndarray, *, core: float = 0.6,
                   contain: float = 0.9, top_margin: float = 0.1, bottom_margin: float = 0.05,
                   separation: float = 0.5, foot_shift: float = 0.0, min_pixels: int = 10
                   ) -> tuple[np.ndarray, dict[int, np.ndarray]]:
    """Cut blobs that hold several person boxes into one part per box.

    A blob holds a box when at least ``min_pixels`` of its pixels lie in the box's core
    columns and ``contain`` of those within the box's rows (as :func:`box_foot_rows`). A blob
    holding two or more boxes whose centre columns lie at least ``separation`` times the
    narrower box's width apart is cut: each pixel goes to the box whose centre column is
    nearest, measured in that box's widths. The leftmost part keeps the blob's label, the
    others get new labels above the image's largest.

    Returns the new (H, W) labels (a copy; the input is not changed) and, per part, its foot
    rows (label -> (W,) int64: the box's foot row, ``foot_shift`` above its bottom edge, in
    the part's columns, -1 elsewhere).
    """
    lab = np.asarray(labels)
    if lab.ndim != 2:
        raise ValueError(f"labels: expected (H, W), got shape {lab.shape}")
    b = _valid_boxes(boxes)
    H, W = lab.shape
    out = lab.copy()
    rows_of: dict[int, np.ndarray] = {}
    if len(b) < 2 or not (lab > 0).any():
        return out, rows_of
    nxt = int(lab.max()) + 1
    for label, ys, xs in _blobs(lab):
        held = [i for i in range(len(b))
                if _holds(ys, xs, b[i], core, contain, top_margin, bottom_margin, min_pixels)]
        if len(held) < 2:
            continue
        hb = b[held]
        cx = 0.5 * (hb[:, 0] + hb[:, 2])
        bw = hb[:, 2] - hb[:, 0]
        k = np.argsort(cx, kind="stable")
        hb, cx, bw = hb[k], cx[k], bw[k]
        if (np.diff(cx) / np.minimum(bw[:-1], bw[1:])).min() < separation:
            continue
        part = np.argmin(np.abs(xs[:, None] + 0.5 - cx[None, :]) / bw[None, :], axis=1)
        for j in range(len(hb)):
            sel = part == j
            if not sel.any():
                continue
            if j == 0:
                new = label
            else:
                new, nxt = nxt, nxt + 1
            out[ys[sel], xs[sel]] = new
            fr = np.full(W, -1, np.int64)
            fr[np.unique(xs[sel])] = _foot_row(hb[j], foot_shift, H)
            rows_of[new] = fr
    return out, rows_of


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
    b = _valid_boxes(boxes)
    if not 0.0 < core <= 1.0:
        raise ValueError(f"core must be in (0, 1], got {core!r}")
    if not 0.0 <= contain <= 1.0:
        raise ValueError(f"contain must be in [0, 1], got {contain!r}")
    H, W = lab.shape
    out: dict[int, np.ndarray] = {}
    for box in b:
        x1, y1, x2, y2 = box
        h, w = y2 - y1, x2 - x1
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
        foot = _foot_row(box, foot_shift, H)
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


def boxed_labels(labels: np.ndarray, boxes: np.ndarray, *, core: float = 0.6,
                 contain: float = 0.9, top_margin: float = 0.1, bottom_margin: float = 0.05,
                 min_pixels: int = 10) -> frozenset[int]:
    """The labels that hold a person box: at least ``min_pixels`` of the label's pixels lie in
    the box's core columns and ``contain`` of those within its rows (the test
    :func:`split_by_boxes` cuts by). labels: (H, W) int, 0 = background; boxes: (B, 4)
    ``x1, y1, x2, y2`` pixel edges."""
    lab = np.asarray(labels)
    if lab.ndim != 2:
        raise ValueError(f"labels: expected (H, W), got shape {lab.shape}")
    b = _valid_boxes(boxes)
    if len(b) == 0 or not (lab > 0).any():
        return frozenset()
    return frozenset(label for label, ys, xs in _blobs(lab)
                     if any(_holds(ys, xs, box, core, contain, top_margin, bottom_margin,
                                   min_pixels) for box in b))


def box_feet(labels: np.ndarray, boxes: np.ndarray, *, core: float = 0.6, contain: float = 0.9,
             top_margin: float = 0.1, bottom_margin: float = 0.05, min_gap: float = 0.1,
             foot_shift: float = 0.0, separation: float = 0.5, min_pixels: int = 10
             ) -> tuple[np.ndarray, ViewFeet]:
    """One view: blobs cut by :func:`split_by_boxes` (``separation`` 0 = no cutting), then
    :func:`box_foot_rows` for the blobs that were not cut (``min_pixels``: see
    :func:`split_by_boxes`), and the labels a box holds (:func:`boxed_labels`). Returns the
    (H, W) labels (a copy) and their :class:`ViewFeet`."""
    kw = {"core": core, "contain": contain, "top_margin": top_margin,
          "bottom_margin": bottom_margin}
    if separation > 0:
        lab, rows = split_by_boxes(labels, boxes, separation=separation, foot_shift=foot_shift,
                                   min_pixels=min_pixels, **kw)
    else:
        lab, rows = np.asarray(labels).copy(), {}
    floor = box_foot_rows(lab, boxes, min_gap=min_gap, foot_shift=foot_shift, **kw)
    for k in rows:
        floor.pop(k, None)
    boxed = boxed_labels(lab, boxes, min_pixels=min_pixels, **kw)
    return lab, ViewFeet(floor, rows, boxed)
