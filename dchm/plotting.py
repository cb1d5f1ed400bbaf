"""Pictures: a bird's-eye view of ground truth against predictions, and a tiled camera overlay.

matplotlib is imported lazily inside :func:`plot_bev` and used through its object API
(``Figure`` + the Agg canvas), so no pyplot global state is created or leaked. The overlay
is drawn with OpenCV on RGB arrays.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from .calibration import Calibration, Camera, GroundArea
from .evaluation import DEFAULT_THRESHOLD, match_frame, points_xy
from .geometry import project

__all__ = [
    "MATCHED_COLOUR",
    "MISSED_COLOUR",
    "FALSE_COLOUR",
    "DETECTION_COLOUR",
    "GT_COLOUR",
    "MASK_COLOUR",
    "plot_diagnosis",
    "PERSON_HEIGHT",
    "bev_counts",
    "plot_bev",
    "plot_camera_overlay",
]

#: BEV colours (RGB 0-255): matched pairs, missed GT, false positives.
MATCHED_COLOUR = (0, 160, 0)
MISSED_COLOUR = (220, 0, 0)
FALSE_COLOUR = (255, 140, 0)
#: Overlay colours (RGB): projected detections and projected GT.
DETECTION_COLOUR = (0, 255, 0)
GT_COLOUR = (255, 0, 255)
#: Tint of segmented foreground in camera overlays (RGB).
MASK_COLOUR = (40, 120, 255)
#: Height of the drawn person line in the overlay, metres (foot to head).
PERSON_HEIGHT = 1.7


def _as_rows(a: np.ndarray | None, name: str) -> np.ndarray:
    """(N, 2) one frame or (N, 3) ``[frame, x, y]`` rows -> (N, 3) rows (frame 0 for (N, 2))."""
    if a is None:
        return np.zeros((0, 3))
    arr = np.asarray(a, dtype=np.float64)
    if arr.size == 0:
        return np.zeros((0, 3))
    if arr.ndim != 2 or arr.shape[1] not in (2, 3):
        raise ValueError(f"{name}: expected shape (N, 2) or (N, 3) [frame, x, y], got {arr.shape}")
    if arr.shape[1] == 2:
        arr = np.concatenate([np.zeros((len(arr), 1)), arr], axis=1)
    return arr


def bev_counts(
    gt_xy: np.ndarray, pred_xy: np.ndarray, threshold: float = DEFAULT_THRESHOLD
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Classify points for a BEV picture with the metric's matching, frame by frame.

    Parameters
    ----------
    gt_xy, pred_xy: (N, 2) one frame, or (N, 3) ``[frame, x, y]`` rows; metres.

    Returns
    -------
    gt_matched: (N,) bool; pred_matched: (M,) bool;
    seg_gt: (K, 2) and seg_pred: (K, 2) endpoints of the matched pairs, metres.
    """
    g, p = _as_rows(gt_xy, "gt_xy"), _as_rows(pred_xy, "pred_xy")
    gm, pm = np.zeros(len(g), bool), np.zeros(len(p), bool)
    sg, sp = [], []
    for t in np.union1d(g[:, 0], p[:, 0]):
        gi, pi = np.flatnonzero(g[:, 0] == t), np.flatnonzero(p[:, 0] == t)
        pairs, _ = match_frame(g[gi, 1:], p[pi, 1:], threshold)
        gm[gi[pairs[:, 0]]] = True
        pm[pi[pairs[:, 1]]] = True
        sg.append(g[gi[pairs[:, 0]], 1:])
        sp.append(p[pi[pairs[:, 1]], 1:])
    seg_g = np.concatenate(sg) if sg else np.zeros((0, 2))
    seg_p = np.concatenate(sp) if sp else np.zeros((0, 2))
    return gm, pm, seg_g, seg_p


def _extent(ground: GroundArea | None, pts: Iterable[np.ndarray]) -> tuple[float, ...]:
    if ground is not None:
        (x0, x1), (y0, y1) = ground.x_range, ground.y_range
    else:
        allp = np.concatenate([np.asarray(a).reshape(-1, 2) for a in pts] + [np.zeros((0, 2))])
        if len(allp) == 0:
            return (0.0, 1.0, 0.0, 1.0)
        x0, y0 = allp.min(axis=0)
        x1, y1 = allp.max(axis=0)
    pad = 0.05 * max(x1 - x0, y1 - y0, 1.0)
    return (float(x0 - pad), float(x1 + pad), float(y0 - pad), float(y1 + pad))


def plot_bev(
    gt_xy: np.ndarray,
    pred_xy: np.ndarray,
    ground: GroundArea | None,
    path: str | Path,
    *,
    threshold: float = DEFAULT_THRESHOLD,
    title: str | None = None,
    cameras: Calibration | Iterable[Camera] | None = None,
    width_px: int = 900,
) -> dict[str, Any]:
    """Bird's-eye-view PNG of ground truth against predictions.

    Matched GT/prediction pairs are green (joined by a line), missed GT red crosses, false
    positives orange; the ground area is a grey rectangle and camera centres black triangles.
    Matching is :func:`dchm.evaluation.match_frame`, per frame, at ``threshold`` metres.

    Parameters
    ----------
    gt_xy, pred_xy: (N, 2) points of one frame, or (N, 3) ``[frame, x, y]`` rows; metres.
    ground: the ground area (drawn, and the plot extent); ``None``: extent from the points.
    path: output PNG.
    cameras: optional cameras whose centres are drawn.
    width_px: picture width in pixels (height follows the ground's aspect ratio).

    Returns
    -------
    ``{"tp", "fp", "fn"}``: counts of what was drawn; ``"axes_px"``: the plot area in the
    PNG, ``(left, top, right, bottom)`` pixels; ``"xlim"``, ``"ylim"``: its data range,
    metres (x to the right, y upwards), to map metres to PNG pixels.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.patches import Rectangle

    g, p = _as_rows(gt_xy, "gt_xy"), _as_rows(pred_xy, "pred_xy")
    gm, pm, seg_g, seg_p = bev_counts(g, p, threshold)
    cams = list(cameras) if cameras is not None else []
    centres = np.array([c.center[:2] for c in cams]).reshape(-1, 2)
    x0, x1, y0, y1 = _extent(ground, [g[:, 1:], p[:, 1:], centres])
    if cams and ground is not None:  # keep cameras outside the area in view
        x0, x1 = min(x0, centres[:, 0].min() - 0.5), max(x1, centres[:, 0].max() + 0.5)
        y0, y1 = min(y0, centres[:, 1].min() - 0.5), max(y1, centres[:, 1].max() + 0.5)
    dpi = 100
    w_in = width_px / dpi
    h_in = float(np.clip(w_in * (y1 - y0) / max(x1 - x0, 1e-6), 2.0, 3.0 * w_in)) + 0.6
    fig = Figure(figsize=(w_in, h_in), dpi=dpi)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    rgb = {k: tuple(c / 255 for c in v) for k, v in
           (("m", MATCHED_COLOUR), ("x", MISSED_COLOUR), ("f", FALSE_COLOUR))}
    if ground is not None:
        ax.add_patch(Rectangle((ground.x_range[0], ground.y_range[0]), *ground.size,
                               facecolor=(0.93, 0.93, 0.93), edgecolor=(0.5, 0.5, 0.5), lw=1))
    for a, b in zip(seg_g, seg_p, strict=True):
        ax.plot([a[0], b[0]], [a[1], b[1]], color=rgb["m"], lw=1)
    ax.scatter(g[gm, 1], g[gm, 2], s=28, marker="o", facecolors="none", edgecolors=[rgb["m"]],
               linewidths=1.2, label=f"GT matched ({int(gm.sum())})")
    ax.scatter(p[pm, 1], p[pm, 2], s=14, marker="o", color=rgb["m"], label="prediction matched")
    ax.scatter(g[~gm, 1], g[~gm, 2], s=40, marker="x", color=rgb["x"], linewidths=1.5,
               label=f"GT missed ({int((~gm).sum())})")
    ax.scatter(p[~pm, 1], p[~pm, 2], s=24, marker="s", color=rgb["f"],
               label=f"false positive ({int((~pm).sum())})")
    for c, xy in zip(cams, centres, strict=True):
        ax.scatter([xy[0]], [xy[1]], s=60, marker="^", color="black")
        ax.annotate(c.name, (xy[0], xy[1]), textcoords="offset points", xytext=(4, 4), fontsize=9)
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    if title:
        ax.set_title(title, fontsize=10)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.09), ncol=2 if width_px >= 600 else 1,
              fontsize=9, frameon=False)
    fig.tight_layout()
    fig.canvas.draw()
    box = ax.get_window_extent()
    fig_h = fig.bbox.height
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(str(out), format="png", dpi=dpi)
    return {
        "tp": int(gm.sum()), "fp": int((~pm).sum()), "fn": int((~gm).sum()),
        "axes_px": (float(box.x0), float(fig_h - box.y1), float(box.x1), float(fig_h - box.y0)),
        "xlim": tuple(float(v) for v in ax.get_xlim()),
        "ylim": tuple(float(v) for v in ax.get_ylim()),
    }


def _draw_people(img: np.ndarray, cam: Camera, xy: np.ndarray, colour: tuple[int, int, int],
                 thickness: int, height: float) -> int:
    """Draw foot-to-head lines and foot dots of ground points (N, 2) m; returns how many."""
    if len(xy) == 0:
        return 0
    foot = np.concatenate([xy, np.zeros((len(xy), 1))], axis=1)
    head = foot + np.array([0.0, 0.0, height])
    uf, zf = project(foot, cam)
    uh, zh = project(head, cam)
    n = 0
    big = 4 * max(cam.width, cam.height)
    for a, b, da, db in zip(uf, uh, zf, zh, strict=True):
        if not (da > 0 and db > 0 and np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
            continue
        if np.any(np.abs(a) > big) or np.any(np.abs(b) > big):
            continue
        pa = (int(round(a[0])), int(round(a[1])))
        pb = (int(round(b[0])), int(round(b[1])))
        cv2.line(img, pa, pb, colour, thickness, cv2.LINE_8)
        cv2.circle(img, pa, thickness + 2, colour, -1, cv2.LINE_AA)
        n += 1
    return n


def _tint_mask(tile: np.ndarray, labels: np.ndarray) -> None:
    """Tint (in place) the foreground of ``labels`` (resized to the tile) and outline it."""
    lab = cv2.resize(labels.astype(np.int32), (tile.shape[1], tile.shape[0]),
                     interpolation=cv2.INTER_NEAREST)
    fg = lab > 0
    if not fg.any():
        return
    tile[fg] = (0.55 * tile[fg] + 0.45 * np.array(MASK_COLOUR)).astype(np.uint8)
    edges = cv2.morphologyEx(lab.astype(np.float32), cv2.MORPH_GRADIENT,
                             np.ones((3, 3), np.uint8)) > 0
    tile[edges & fg] = MASK_COLOUR


def _legend_items(errors: bool, masks: bool, note: str | None
                  ) -> list[tuple[tuple[int, int, int] | None, str]]:
    """(colour or ``None`` for plain text, label) lines of an overlay's legend."""
    items: list[tuple[tuple[int, int, int] | None, str]] = []
    if errors:
        items += [(DETECTION_COLOUR, "detection, matched"),
                  (FALSE_COLOUR, "false positive (detection, no GT within 0.5 m)"),
                  (GT_COLOUR, "ground truth, found"),
                  (MISSED_COLOUR, "ground truth, missed")]
    else:
        items += [(DETECTION_COLOUR, "detection"), (GT_COLOUR, "ground truth")]
    items.append((None, f"line: foot to {PERSON_HEIGHT:g} m up, dot at the foot"))
    if masks:
        items.append((MASK_COLOUR, "segmented foreground (the detector's masks)"))
    if note:
        items.append((None, note))
    return items


def _draw_legend(box: np.ndarray, items: list[tuple[tuple[int, int, int] | None, str]],
                 thick: int) -> None:
    """Legend lines into ``box`` (an image region, in place): two columns when they fit
    in height only so, a colour swatch then the label; text at least 0.5 scale."""
    box[:] = 34
    scale = max(0.5, 0.45 * thick)
    t = max(1, thick)
    line_h = int(22 * scale / 0.5)
    rows_fit = max(1, (box.shape[0] - 8) // line_h)
    ncol = 1 if len(items) <= rows_fit else 2
    col_w = box.shape[1] // ncol
    per_col = math.ceil(len(items) / ncol)
    for k, (colour, text) in enumerate(items):
        c, r = divmod(k, per_col)
        x, y = 8 + c * col_w, 6 + (r + 1) * line_h - line_h // 4
        if colour is not None:
            cv2.line(box, (x, y - line_h // 3), (x + 18, y - line_h // 3), colour, 3 * t)
            x += 26
        cv2.putText(box, text, (x, y), cv2.FONT_HERSHEY_SIMPLEX, scale, (235, 235, 235), t,
                    cv2.LINE_AA)


def plot_camera_overlay(
    images: Mapping[str, np.ndarray],
    calibration: Calibration,
    detections_xy: np.ndarray,
    path: str | Path | None,
    *,
    gt_xy: np.ndarray | None = None,
    max_width: int = 1920,
    columns: int | None = None,
    height: float = PERSON_HEIGHT,
    masks: Mapping[str, np.ndarray] | None = None,
    errors: bool = False,
    legend: bool = False,
    note: str | None = None,
) -> np.ndarray:
    """Tile the camera views with projected detections (and optionally GT) drawn in.

    Each ground point is drawn as a vertical line from its foot (z = 0) to ``height`` metres,
    with a dot at the foot: detections in :data:`DETECTION_COLOUR`, GT in :data:`GT_COLOUR`.

    Parameters
    ----------
    images: camera name -> (H, W, 3) uint8 RGB; views are tiled in calibration order and
        images of another size than the camera's are handled by rescaling the camera.
    calibration: the site.
    detections_xy: (N, 2) ground points, metres (extra columns ignored).
    path: output image (PNG or JPEG by suffix); ``None`` draws without writing.
    gt_xy: optional (M, 2) GT ground points, metres.
    max_width: width of the tiled picture, pixels (tiles are scaled down to fit).
    columns: tiles per row; default ``ceil(sqrt(n_views))``.
    masks: optional camera name -> (h, w) int label image (any size): foreground is tinted
        in :data:`MASK_COLOUR` and each blob outlined, so wrong masks show.
    errors: with ``gt_xy``, mark the metric's errors in the views as in the BEV
        (:func:`bev_counts`, 0.5 m): false positives in :data:`FALSE_COLOUR`, missed GT in
        :data:`MISSED_COLOUR`.
    legend: add a legend of what is drawn, in the empty cells of the last row when there
        are any, else in a strip under the tiles. note: one more legend line.

    Returns
    -------
    (H', W', 3) uint8 RGB, the tiled picture.
    """
    names = [n for n in calibration.names if n in images]
    if not names:
        raise ValueError(f"overlay: no image for any camera of {calibration.names}")
    det = points_xy(detections_xy, "detections_xy")
    gt = None if gt_xy is None else points_xy(gt_xy, "gt_xy")
    det_ok = np.ones(len(det), bool)
    gt_ok = None if gt is None else np.ones(len(gt), bool)
    if errors and gt is not None:
        gt_ok, det_ok, _, _ = bev_counts(gt, det)
    ncol = columns or math.ceil(math.sqrt(len(names)))
    nrow = math.ceil(len(names) / ncol)
    first = images[names[0]]
    tile_w = max(16, int(max_width // ncol))
    tile_h = max(9, int(round(tile_w * first.shape[0] / first.shape[1])))
    thick = max(1, round(tile_w / 320))
    empty = nrow * ncol - len(names)
    items = _legend_items(errors and gt is not None, masks is not None, note) if legend \
        else []
    strip = 0 if not legend or empty else int(22 * max(1.0, 0.9 * thick)) * \
        math.ceil(len(items) / 2) + 14
    canvas = np.zeros((nrow * tile_h + strip, ncol * tile_w, 3), np.uint8)
    for k, name in enumerate(names):
        img = np.asarray(images[name])
        if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
            raise ValueError(f"overlay: image {name!r} must be (H, W, 3) uint8 RGB, got "
                             f"{img.shape} {img.dtype}")
        tile = np.ascontiguousarray(cv2.resize(img, (tile_w, tile_h), interpolation=cv2.INTER_AREA))
        cam = calibration.camera(name).resized(tile_w, tile_h)
        if masks is not None and name in masks:
            _tint_mask(tile, np.asarray(masks[name]))
        if gt is not None:
            _draw_people(tile, cam, gt[gt_ok], GT_COLOUR, thick, height)
            _draw_people(tile, cam, gt[~gt_ok], MISSED_COLOUR, thick, height)
        _draw_people(tile, cam, det[det_ok], DETECTION_COLOUR, thick, height)
        _draw_people(tile, cam, det[~det_ok], FALSE_COLOUR, thick, height)
        cv2.putText(tile, name, (6, 6 + 14 * thick), cv2.FONT_HERSHEY_SIMPLEX, 0.5 * thick,
                    (255, 255, 255), thick, cv2.LINE_AA)
        r, c = divmod(k, ncol)
        canvas[r * tile_h:(r + 1) * tile_h, c * tile_w:(c + 1) * tile_w] = tile
    if legend:
        box = canvas[(nrow - 1) * tile_h:, (ncol - empty) * tile_w:] if empty else \
            canvas[nrow * tile_h:]
        _draw_legend(box, items, thick)
    if path is not None:
        from .imageio import write_image

        write_image(path, canvas)
    return canvas


def _bev_width(ground: GroundArea, height: int) -> int:
    """BEV width (pixels) whose picture comes out about ``height`` pixels tall (the
    figure's height follows the ground's aspect, at most 3 : 1, plus 0.6 in for the
    legend), so it is not scaled down beside the tiles and its text keeps its size."""
    gw, gh = ground.size
    ratio = float(np.clip(gh / max(gw, 1e-6), 0.2, 3.0))
    return max(360, int(round((height - 60) / ratio)))


def plot_diagnosis(
    images: Mapping[str, np.ndarray],
    calibration: Calibration,
    detections_xy: np.ndarray,
    path: str | Path,
    *,
    gt_xy: np.ndarray | None = None,
    masks: Mapping[str, np.ndarray] | None = None,
    title: str | None = None,
    max_width: int = 1400,
    note: str | None = None,
) -> Path:
    """One picture of a frame set, for finding out why it went wrong: the camera tiles with
    the segmented masks, projected detections (green; false positives orange) and GT
    (magenta; missed red) and their legend on the left, the bird's-eye view (matched,
    missed, false positives) on the right.

    images: camera name -> (H, W, 3) uint8 RGB; detections_xy: (N, 2) metres; gt_xy:
    optional (M, 2) metres; masks: optional camera name -> (h, w) int labels; note: a
    legend line (e.g. why there are no masks). Returns the PNG path written.
    """
    import tempfile

    from .imageio import read_image, write_image

    tiles = plot_camera_overlay(images, calibration, detections_xy, None, gt_xy=gt_xy,
                                max_width=max_width, masks=masks, errors=True, legend=True,
                                note=note)
    with tempfile.TemporaryDirectory() as tmp:
        bev_path = Path(tmp) / "bev.png"
        plot_bev(np.zeros((0, 2)) if gt_xy is None else gt_xy, detections_xy,
                 calibration.ground, bev_path, title=title, cameras=calibration,
                 width_px=_bev_width(calibration.ground, tiles.shape[0]))
        bev = read_image(bev_path)
    h = tiles.shape[0]
    bw = max(1, int(round(bev.shape[1] * h / bev.shape[0])))
    bev = cv2.resize(bev, (bw, h), interpolation=cv2.INTER_AREA)
    out = Path(path)
    write_image(out, np.concatenate([tiles, bev], axis=1))
    return out
