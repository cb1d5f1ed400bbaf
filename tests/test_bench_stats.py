"""The training bench's paired bootstrap intervals and the site pooling (bench/)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))

from pool_sites import pooled  # noqa: E402
from train_bench import _totals, paired_ci  # noqa: E402


def _rec(rows):
    return {"per_frame": [list(r) for r in rows]}


# [frame, TP, FP, FN, GT, misalignment sum (m), pairs]
BASE = [[f, 8, 1, 2, 10, 3.0 + f, 3] for f in range(20)]


def test_totals_are_moda_and_mean_misalignment():
    moda, mis = _totals(np.asarray(BASE, float))
    assert moda == pytest.approx(100 * (1 - (20 * 3) / 200))
    assert mis == pytest.approx(sum(3.0 + f for f in range(20)) / 60)


def test_identical_records_differ_by_exactly_zero():
    ci = paired_ci(_rec(BASE), _rec(BASE))
    assert ci["moda"] == pytest.approx((0.0, 0.0, 0.0))
    assert ci["misalignment_m"] == pytest.approx((0.0, 0.0, 0.0))


def test_one_less_false_positive_per_frame_is_ten_moda_points():
    better = [[f, tp, fp - 1, fn, gt, ms - 0.3, p] for f, tp, fp, fn, gt, ms, p in BASE]
    ci = paired_ci(_rec(better), _rec(BASE))
    assert ci["moda"] == pytest.approx((10.0, 10.0, 10.0))  # the same gain in every frame
    d, lo, hi = ci["misalignment_m"]
    assert d == pytest.approx(-0.1) and lo <= d <= hi < 0


def test_frame_to_frame_noise_gives_an_interval_around_zero():
    # One more false positive in even frames, one less in odd ones: no difference overall,
    # but a bootstrap interval of real width on both sides of zero.
    noisy = [[f, tp, fp + (1 if f % 2 == 0 else -1), fn, gt, ms, p]
             for f, tp, fp, fn, gt, ms, p in BASE]
    d, lo, hi = paired_ci(_rec(noisy), _rec(BASE))["moda"]
    assert d == pytest.approx(0.0)
    assert lo < -1.0 and hi > 1.0


def test_records_over_other_frames_are_refused():
    other = [[r[0] + 100, *r[1:]] for r in BASE]
    with pytest.raises(ValueError, match="same frames"):
        paired_ci(_rec(BASE), _rec(other))


def test_pooling_keeps_sites_apart(tmp_path):
    dirs = []
    for i in range(2):
        d = tmp_path / f"site{i}"
        d.mkdir()
        res = {"superpixel": [_rec(BASE)], "cardboard": [_rec(BASE)], "untrained": [_rec(BASE)]}
        (d / "results.json").write_text(json.dumps(res))
        dirs.append(d)
    p = pooled(dirs, "superpixel")
    frames = p["last"]["per_frame"][:, 0]
    assert len(frames) == 40 and len(np.unique(frames)) == 40
    with pytest.raises(SystemExit, match="pixel-wise"):
        pooled(dirs, "pixel-wise")


def test_pooling_keeps_the_gate_off_rows_only_when_every_site_has_them(tmp_path):
    worse = [[f, tp, fp + 1, fn, gt, ms, p] for f, tp, fp, fn, gt, ms, p in BASE]
    dirs = []
    for i in range(2):
        d = tmp_path / f"site{i}"
        d.mkdir()
        last = {**_rec(BASE), "per_frame_nogate": [list(r) for r in worse]}
        res = {"superpixel": [last], "cardboard": [_rec(BASE)], "untrained": [_rec(BASE)]}
        (d / "results.json").write_text(json.dumps(res))
        dirs.append(d)
    p = pooled(dirs, "superpixel")
    assert set(p) == {"last", "cardboard", "untrained", "last-noGate"}
    # the gate saves one false positive per frame: +10 MODA, in every resample
    assert paired_ci(p["last"], p["last-noGate"])["moda"] == pytest.approx((10.0, 10.0, 10.0))
    res = json.loads((dirs[1] / "results.json").read_text())
    del res["superpixel"][0]["per_frame_nogate"]
    (dirs[1] / "results.json").write_text(json.dumps(res))
    assert "last-noGate" not in pooled(dirs, "superpixel")
