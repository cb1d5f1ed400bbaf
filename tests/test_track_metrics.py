"""CLEAR-MOT scores (``dchm.track_metrics``): hand-made cases and py-motmetrics (the dev
extra) on random sequences with misses, false tracks and swapped ids."""

from __future__ import annotations

import numpy as np
import pytest

from dchm.track_metrics import evaluate_mot


def test_perfect_tracks_score_100_and_a_swap_is_one_switch() -> None:
    gt = np.array([[0, 1, 0.0, 0.0], [0, 2, 5.0, 0.0],
                   [1, 1, 0.1, 0.0], [1, 2, 5.1, 0.0],
                   [2, 1, 0.2, 0.0], [2, 2, 5.2, 0.0]])
    same = gt.copy()
    same[:, 1] += 10  # other id numbers, the same identities
    r = evaluate_mot(gt, same)
    assert r.mota == 100.0 and r.id_switches == 0 and r.motp == 0.0
    swapped = same.copy()
    swapped[4, 1] = 99  # person 1 gets a new track in frame 2
    r = evaluate_mot(gt, swapped)
    assert r.id_switches == 1 and r.tp == 6 and r.mota == pytest.approx(100 * (1 - 1 / 6))


def test_misses_false_tracks_and_empty_frames_count() -> None:
    gt = np.array([[0, 1, 0.0, 0.0], [1, 1, 0.0, 0.0]])
    hyp = np.array([[0, 7, 0.3, 0.0], [1, 7, 3.0, 0.0]])  # frame 1: too far (> 1 m)
    r = evaluate_mot(gt, hyp, frames=[0, 1, 2])
    assert (r.tp, r.fn, r.fp, r.n_frames) == (1, 1, 1, 3)
    assert r.motp == pytest.approx(0.3) and r.mota == pytest.approx(0.0)
    with pytest.raises(ValueError, match="frame, id, x, y"):
        evaluate_mot(np.zeros((2, 3)), hyp)


def test_equals_motmetrics_on_random_sequences() -> None:
    mm = pytest.importorskip("motmetrics", reason="motmetrics is in the dev extra")
    rng = np.random.default_rng(7)
    for trial in range(5):
        gt_rows, hyp_rows = [], []
        acc = mm.MOTAccumulator(auto_id=True)
        pos = rng.uniform(0, 10, (6, 2))
        ids = np.arange(100, 106) + trial
        for f in range(15):
            pos += rng.normal(0, 0.3, pos.shape)
            seen = rng.random(len(pos)) > 0.15
            hyp = pos[seen] + rng.normal(0, 0.35, (int(seen.sum()), 2))
            hid = np.flatnonzero(seen) + 1 + (f > 8) * (np.flatnonzero(seen) % 2) * 50
            extra = rng.uniform(0, 10, (int(rng.integers(0, 2)), 2))
            hyp = np.concatenate([hyp, extra])
            hid = np.concatenate([hid, 900 + np.arange(len(extra))])
            gt_rows += [[f, i, x, y] for i, (x, y) in zip(ids, pos, strict=True)]
            hyp_rows += [[f, i, x, y] for i, (x, y) in zip(hid, hyp, strict=True)]
            d = mm.distances.norm2squared_matrix(pos, hyp, max_d2=1.0)
            acc.update(ids.tolist(), hid.tolist(), np.sqrt(d))
        ref = mm.metrics.create().compute(acc, metrics=["mota", "motp", "num_switches",
                                                        "num_misses", "num_false_positives"],
                                          name="x")
        ours = evaluate_mot(np.array(gt_rows), np.array(hyp_rows), threshold=1.0)
        assert ours.id_switches == int(ref["num_switches"].iloc[0]) > 0
        assert ours.fn == int(ref["num_misses"].iloc[0])
        assert ours.fp == int(ref["num_false_positives"].iloc[0])
        assert ours.mota == pytest.approx(100 * float(ref["mota"].iloc[0]))
        assert ours.motp == pytest.approx(float(ref["motp"].iloc[0]))


def test_hota_known_answers():
    from dchm.track_metrics import evaluate_hota

    frames = list(range(10))
    gt = np.array([[f, 7, 1.0, 2.0] for f in frames], float)
    perfect = evaluate_hota(gt, np.array([[f, 3, 1.0, 2.0] for f in frames], float))
    assert (perfect.hota, perfect.deta, perfect.assa) == pytest.approx((100.0, 100.0, 100.0))
    # the track's id changes half way: every detection right, association 1/2
    split = np.array([[f, 1 if f < 5 else 2, 1.0, 2.0] for f in frames], float)
    r = evaluate_hota(gt, split)
    assert r.deta == pytest.approx(100.0) and r.assa == pytest.approx(50.0)
    assert r.hota == pytest.approx(100.0 * np.sqrt(0.5))
    # 0.5 m off at a 1 m threshold: similarity 0.5, a match for the alphas up to 0.5
    off = evaluate_hota(gt, np.array([[f, 3, 1.5, 2.0] for f in frames], float))
    assert off.deta == pytest.approx(100.0 * 10 / 19)
    # nothing found: zero; a scored frame with no rows counts nothing either way
    assert evaluate_hota(gt, np.zeros((0, 4))).hota == 0.0
    assert evaluate_hota(gt, split, frames=frames + [50]).n_frames == 11
    with pytest.raises(ValueError):
        evaluate_hota(gt, split, threshold=0.0)
