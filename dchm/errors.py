"""Why a detector is wrong: false positives and misses split by cause.

Scores alone say *how many* errors a run makes; the bench and ``dchm replay --plots`` also
need *which kind*, so that the next change targets the right stage. Per frame the GT and
the predictions are matched as the MOD metrics match them (:func:`dchm.evaluation.match_frame`,
0.5 m); each unmatched point then gets one cause, checked in the order listed.

False positives (unmatched predictions):

* ``outside``: farther than ``near`` metres outside the ground area (no GT can be there).
* ``offset``: an unmatched GT point lies within ``near`` metres: the right person, placed
  too far away (it is also a miss of cause ``offset``).
* ``duplicate``: a matched GT point lies within ``near`` metres: a second detection of a
  person already found (a person split in 3D).
* ``ghost``: no GT point within ``near`` metres: a detection on empty floor.

Misses (unmatched GT points):

* ``offset``: an unmatched prediction lies within ``near`` metres (see above).
* ``merged``: a matched prediction lies within ``near`` metres: two people fused into one
  detection.
* ``unseen``: the person is annotated in fewer than ``min_views`` views (when the boxes are
  known), so geometry across views cannot confirm them.
* ``missed``: none of the above: nothing was detected near a visible person (unsegmented,
  filtered out, or below the confidence floor).

Pure numpy; GT and predictions in metres.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

import numpy as np

from .calibration import GroundArea
from .evaluation import DEFAULT_THRESHOLD, match_frame

__all__ = ["FP_CAUSES", "FN_CAUSES", "ErrorSplit", "frame_errors", "error_split"]

FP_CAUSES = ("ghost", "duplicate", "offset", "outside")
FN_CAUSES = ("missed", "merged", "offset", "unseen")


@dataclass
class ErrorSplit:
    """Counts of false positives and misses by cause, over one or many frames.

    fp, fn: cause -> count (keys :data:`FP_CAUSES`, :data:`FN_CAUSES`).
    per_frame: ``(frame, fp_total, fn_total)`` rows, worst frames findable by sorting.
    """

    fp: dict[str, int] = field(default_factory=lambda: dict.fromkeys(FP_CAUSES, 0))
    fn: dict[str, int] = field(default_factory=lambda: dict.fromkeys(FN_CAUSES, 0))
    per_frame: list[tuple[int, int, int]] = field(default_factory=list)

    def add(self, other: ErrorSplit) -> None:
        for k, v in other.fp.items():
            self.fp[k] += v
        for k, v in other.fn.items():
            self.fn[k] += v
        self.per_frame += other.per_frame

    def worst(self, n: int) -> list[int]:
        """The ``n`` frames with the most errors (FP + FN), worst first."""
        rows = sorted(self.per_frame, key=lambda r: (-(r[1] + r[2]), r[0]))
        return [r[0] for r in rows[:n] if r[1] + r[2] > 0]

    def summary(self) -> str:
        fp = " ".join(f"{k} {v}" for k, v in self.fp.items())
        fn = " ".join(f"{k} {v}" for k, v in self.fn.items())
        return f"FP: {fp} | FN: {fn}"


def frame_errors(gt_xy: np.ndarray, pred_xy: np.ndarray, *, frame: int = 0,
                 ground: GroundArea | None = None, gt_views: np.ndarray | None = None,
                 threshold: float = DEFAULT_THRESHOLD, near: float = 1.0,
                 min_views: int = 2) -> ErrorSplit:
    """Error causes of one frame.

    gt_xy: (N, 2) GT ground points, metres; pred_xy: (M, 2) predictions, metres.
    ground: the site's area (for ``outside``); gt_views: (N,) int views that annotate each
    person (for ``unseen``); threshold: the match distance, metres; near: the radius of the
    cause tests, metres.
    """
    g = np.asarray(gt_xy, np.float64).reshape(-1, 2)
    p = np.asarray(pred_xy, np.float64).reshape(-1, 2)
    pairs, _ = match_frame(g, p, threshold)
    gm = np.zeros(len(g), bool)
    pm = np.zeros(len(p), bool)
    gm[pairs[:, 0]] = True
    pm[pairs[:, 1]] = True
    d = np.sqrt(((g[:, None, :] - p[None, :, :]) ** 2).sum(axis=2)) if len(g) and len(p) \
        else np.zeros((len(g), len(p)))
    out = ErrorSplit()
    for j in np.nonzero(~pm)[0]:
        close = d[:, j] < near if len(g) else np.zeros(0, bool)
        if ground is not None and not ground.contains(p[j:j + 1], near)[0]:
            out.fp["outside"] += 1
        elif (close & ~gm).any():
            out.fp["offset"] += 1
        elif (close & gm).any():
            out.fp["duplicate"] += 1
        else:
            out.fp["ghost"] += 1
    for i in np.nonzero(~gm)[0]:
        close = d[i] < near if len(p) else np.zeros(0, bool)
        if (close & ~pm).any():
            out.fn["offset"] += 1
        elif (close & pm).any():
            out.fn["merged"] += 1
        elif gt_views is not None and gt_views[i] < min_views:
            out.fn["unseen"] += 1
        else:
            out.fn["missed"] += 1
    out.per_frame.append((int(frame), int((~pm).sum()), int((~gm).sum())))
    return out


def error_split(gt_rows: np.ndarray, pred_rows: np.ndarray, frames: Iterable[int], *,
                ground: GroundArea | None = None,
                gt_views: Mapping[int, np.ndarray] | None = None,
                threshold: float = DEFAULT_THRESHOLD, near: float = 1.0,
                min_views: int = 2) -> ErrorSplit:
    """:func:`frame_errors` summed over ``frames``.

    gt_rows, pred_rows: (N, 3+) ``[frame, x, y, ...]`` metres. gt_views: frame -> (N_f,)
    views per GT person, in the order of that frame's GT rows.
    """
    gt = np.asarray(gt_rows, np.float64).reshape(-1, np.shape(gt_rows)[-1] if np.size(
        gt_rows) else 3)
    pr = np.asarray(pred_rows, np.float64).reshape(-1, np.shape(pred_rows)[-1] if np.size(
        pred_rows) else 3)
    total = ErrorSplit()
    for f in frames:
        gv = None if gt_views is None else gt_views.get(int(f))
        total.add(frame_errors(gt[gt[:, 0] == f, 1:3], pr[pr[:, 0] == f, 1:3], frame=int(f),
                               ground=ground, gt_views=gv, threshold=threshold, near=near,
                               min_views=min_views))
    return total
