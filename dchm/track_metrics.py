"""CLEAR-MOT tracking scores (MOTA, MOTP, ID switches) on the ground plane, in numpy.

The rules of Bernardin and Stiefelhagen (2008), as py-motmetrics implements them (the
``dev`` extra's reference; ``tests/test_track_metrics.py`` compares the two): per frame, a
person still within ``threshold`` metres of the track it was last matched to keeps it; the
others are matched by the Hungarian method on the distance, pairs farther than the
threshold refused; a person matched to another track than last time is an ID switch.
``MOTA = 1 - (FN + FP + IDSW) / GT``; ``MOTP`` is the mean distance of the matched pairs.

Rows are ``[frame, id, x, y]`` (metres): ground truth with the annotations' ``personID``,
hypotheses with the tracks' ids (the ``dchm run --tracks`` rows).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from .tracking import assign

__all__ = ["MotResult", "HotaResult", "evaluate_mot", "evaluate_hota", "HOTA_ALPHAS",
           "DEFAULT_MOT_THRESHOLD"]

#: Largest distance of a person to a track that counts as found, metres (the usual
#: ground-plane tracking threshold; the MOD detection scores use 0.5 m).
DEFAULT_MOT_THRESHOLD = 1.0


@dataclass(frozen=True)
class MotResult:
    """mota: percent (may be negative; NaN without GT); motp: metres (NaN without
    matches); id_switches, tp, fp, fn, n_gt: counts; n_frames: frames scored."""

    mota: float
    motp: float
    id_switches: int
    tp: int
    fp: int
    fn: int
    n_gt: int
    n_frames: int

    def summary(self) -> str:
        """One line: ``MOTA 80.12  MOTP 0.213 m  ID switches 3  (TP .., FP .., ...)``."""
        return (f"MOTA {self.mota:.2f}  MOTP {self.motp:.3f} m  ID switches "
                f"{self.id_switches}  (TP {self.tp}, FP {self.fp}, FN {self.fn}, "
                f"GT {self.n_gt}, frames {self.n_frames})")


def _rows(a: np.ndarray, name: str) -> np.ndarray:
    arr = np.asarray(a, np.float64)
    if arr.size == 0:
        return np.zeros((0, 4))
    if arr.ndim != 2 or arr.shape[1] < 4:
        raise ValueError(f"{name}: expected (N, 4) rows [frame, id, x, y], got {arr.shape}")
    return arr[:, :4]


def _prepare(gt: np.ndarray, hyp: np.ndarray, frames: Iterable[int] | None,
             threshold: float) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """Checked ``(gt rows, hyp rows, frames scored)``: the given frames in order, or every
    frame of either, sorted."""
    if not threshold > 0:
        raise ValueError(f"threshold must be positive metres, got {threshold!r}")
    g, h = _rows(gt, "gt"), _rows(hyp, "hyp")
    order = sorted(set(g[:, 0].astype(int)) | set(h[:, 0].astype(int))) if frames is None \
        else [int(f) for f in frames]
    return g, h, order


def _frame(g: np.ndarray, h: np.ndarray, f: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Frame ``f``'s gt rows, hyp rows and their (G, H) distances, metres."""
    gf, hf = g[g[:, 0] == f], h[h[:, 0] == f]
    d = np.linalg.norm(gf[:, None, 2:4] - hf[None, :, 2:4], axis=2) if len(gf) and \
        len(hf) else np.zeros((len(gf), len(hf)))
    return gf, hf, d


def evaluate_mot(gt: np.ndarray, hyp: np.ndarray, frames: Iterable[int] | None = None,
                 threshold: float = DEFAULT_MOT_THRESHOLD) -> MotResult:
    """CLEAR-MOT scores of hypothesis tracks against ground truth.

    gt, hyp: (N, 4) ``[frame, id, x, y]`` rows, metres. frames: the frames scored, in
    order (default: every frame of either, sorted); a scored frame without rows counts
    its misses / false positives. threshold: metres.
    """
    g, h, order = _prepare(gt, hyp, frames, threshold)
    last: dict[int, int] = {}  # person id -> the track id it was last matched to
    tp = fp = fn = switches = 0
    dist_sum = 0.0
    for f in order:
        gf, hf, d = _frame(g, h, f)
        gids, hids = gf[:, 1].astype(int), hf[:, 1].astype(int)
        free_g = np.ones(len(gf), bool)
        free_h = np.ones(len(hf), bool)
        # A person still near the track they were last matched to keeps it.
        col = {int(t): j for j, t in enumerate(hids)}
        for i, p in enumerate(gids):
            j = col.get(last.get(int(p), -1))
            if j is not None and free_h[j] and d[i, j] <= threshold:
                free_g[i] = free_h[j] = False
                tp += 1
                dist_sum += float(d[i, j])
        gi, hj = np.flatnonzero(free_g), np.flatnonzero(free_h)
        if len(gi) and len(hj):
            rows, cols = assign(d[np.ix_(gi, hj)], threshold)
            for r, c in zip(rows, cols, strict=True):
                i, j = int(gi[r]), int(hj[c])
                p, t = int(gids[i]), int(hids[j])
                switches += p in last and last[p] != t
                last[p] = t
                free_g[i] = free_h[j] = False
                tp += 1
                dist_sum += float(d[i, j])
        fn += int(free_g.sum())
        fp += int(free_h.sum())
    n_gt = tp + fn
    mota = 100.0 * (1.0 - (fn + fp + switches) / n_gt) if n_gt else float("nan")
    motp = dist_sum / tp if tp else float("nan")
    return MotResult(mota, motp, int(switches), tp, fp, fn, n_gt, len(order))


@dataclass(frozen=True)
class HotaResult:
    """HOTA (Luiten et al., IJCV 2021) on the ground plane, percent: hota = sqrt(deta *
    assa) averaged over the localisation thresholds; deta: detection accuracy; assa:
    association accuracy (how much of each matched pair's life the two spend matched to
    each other); n_frames: frames scored."""

    hota: float
    deta: float
    assa: float
    n_frames: int

    def summary(self) -> str:
        return f"HOTA {self.hota:.2f}  DetA {self.deta:.2f}  AssA {self.assa:.2f}"


#: HOTA's localisation thresholds: a pair matches at alpha when its similarity >= alpha.
HOTA_ALPHAS = np.arange(0.05, 0.96, 0.05)


def evaluate_hota(gt: np.ndarray, hyp: np.ndarray, frames: Iterable[int] | None = None,
                  threshold: float = DEFAULT_MOT_THRESHOLD) -> HotaResult:
    """HOTA of hypothesis tracks against ground truth, as TrackEval computes it, with the
    similarity of a person and a track ``max(0, 1 - distance / threshold)`` (metres).

    gt, hyp: (N, 4) ``[frame, id, x, y]`` rows, metres. frames: the frames scored (default
    every frame of either). Per frame, pairs are matched by the Hungarian method on
    similarity times the pair's global alignment (how often the two are near each other
    over the whole sequence, against how often either is there); at each ``alpha`` of
    :data:`HOTA_ALPHAS` the matches with similarity >= alpha are the true positives.
    """
    from scipy.optimize import linear_sum_assignment

    g, h, order = _prepare(gt, hyp, frames, threshold)
    gid = {int(v): i for i, v in enumerate(np.unique(g[:, 1]))}
    hid = {int(v): i for i, v in enumerate(np.unique(h[:, 1]))}
    per: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    for f in order:
        gf, hf, d = _frame(g, h, f)
        gi = np.array([gid[int(v)] for v in gf[:, 1]], np.int64)
        hi = np.array([hid[int(v)] for v in hf[:, 1]], np.int64)
        per.append((gi, hi, np.clip(1.0 - d / threshold, 0.0, 1.0)))
    ng, nh = len(gid), len(hid)
    potential = np.zeros((ng, nh))
    g_count, h_count = np.zeros(ng), np.zeros(nh)
    for gi, hi, sim in per:
        if sim.size:
            denom = sim.sum(axis=1, keepdims=True) + sim.sum(axis=0, keepdims=True) - sim
            potential[np.ix_(gi, hi)] += np.divide(sim, denom, out=np.zeros_like(sim),
                                                   where=denom > 1e-12)
        np.add.at(g_count, gi, 1.0)
        np.add.at(h_count, hi, 1.0)
    align = potential / np.maximum(g_count[:, None] + h_count[None, :] - potential, 1e-12)
    na = len(HOTA_ALPHAS)
    tp, fn, fp = np.zeros(na), np.zeros(na), np.zeros(na)
    matches = np.zeros((na, ng, nh))
    for gi, hi, sim in per:
        if not len(gi) or not len(hi):
            fn += len(gi)
            fp += len(hi)
            continue
        r, k = linear_sum_assignment(-(align[np.ix_(gi, hi)] * sim))
        s = sim[r, k]
        for a, alpha in enumerate(HOTA_ALPHAS):
            ok = s >= alpha - 1e-9
            n = int(ok.sum())
            tp[a] += n
            fn[a] += len(gi) - n
            fp[a] += len(hi) - n
            np.add.at(matches[a], (gi[r[ok]], hi[k[ok]]), 1.0)
    deta = tp / np.maximum(tp + fn + fp, 1.0)
    assa = np.zeros(na)
    for a in range(na):
        m = matches[a]
        ass = m / np.maximum(g_count[:, None] + h_count[None, :] - m, 1.0)
        assa[a] = float((m * ass).sum() / max(tp[a], 1.0))
    hota = np.sqrt(deta * assa)
    return HotaResult(100.0 * float(hota.mean()), 100.0 * float(deta.mean()),
                      100.0 * float(assa.mean()), len(order))
