"""One mask, one person: a cluster of one view that places a person another cluster of
several views already placed, along the same ray, is dropped while the view's background is
still being learned (``ClusteringConfig.one_mask_one_person``)."""

from __future__ import annotations

import numpy as np
from test_fusion import H, W
from test_pipeline import _calibration

from dchm.clustering import Cluster, cluster_view_counts
from dchm.fusion import Gaussians
from dchm.pipeline import Detector
from dchm.segmentation import BackgroundSegmenter


def _points(xy: tuple[float, float], view: int, label: int, n: int) -> Gaussians:
    means = np.tile([xy[0], xy[1], 1.0], (n, 1)).astype(np.float64)
    return Gaussians(means, np.zeros((n, 3), np.float32), np.full(n, 0.01, np.float32),
                     np.full(n, view, np.int32), np.full(n, label, np.int32))


def _scene(untrusted: bool) -> tuple[Detector, list[Cluster], Gaussians, list[np.ndarray]]:
    calib = _calibration()      # C1 at (2, -3) looks along +y; C2 at (-4, 3) along +x
    seg = BackgroundSegmenter()
    det = Detector(calib, segmenter=seg)
    frame = np.full((H, W, 3), 90, np.uint8)
    for cam in det.cameras:
        if untrusted:           # an online model seeded with a person box left unknown
            hole = np.zeros((H, W), bool)
            hole[20:40, 40:56] = True
            seg.seed(cam.name, frame, hole)
        else:                   # a registered empty site
            seg.fit({cam.name: frame})
    labels = [np.zeros((H, W), np.int32) for _ in det.cameras]
    labels[0][15:45, 38:58] = 1     # C1's mask, over the unknown pixels
    labels[1][10:50, 40:50] = 1
    parts = [
        _points((2.0, 3.0), 0, 1, 6), _points((2.0, 3.0), 1, 1, 40),   # A: both views
        _points((2.0, 1.4), 0, 1, 30),                                  # B: C1's ray, nearer
        _points((3.4, 1.4), 0, 1, 30),                                  # C: beside the ray
    ]
    g = Gaussians.concat(parts)
    starts = np.cumsum([0] + [len(p) for p in parts])
    members = [np.arange(starts[i], starts[i + 1]) for i in range(len(parts))]
    clusters = [Cluster(np.array([2.0, 3.0]), np.concatenate(members[:2]), 1),
                Cluster(np.array([2.0, 1.4]), members[2], 2),
                Cluster(np.array([3.4, 1.4]), members[3], 3)]
    return det, clusters, g, labels


def _dropped(untrusted: bool, lateral: float = 0.3) -> list[bool]:
    det, clusters, g, labels = _scene(untrusted)
    counts = cluster_view_counts(clusters, g.view, 2)
    multiview = (counts >= 4).sum(axis=1) >= 2
    assert multiview.tolist() == [True, False, False]
    passed = np.ones(len(clusters), bool)
    return det._placed_twice(clusters, g, counts, passed & multiview, passed & ~multiview,
                             4, lateral, labels).tolist()


def test_the_same_mask_along_the_same_ray_is_one_person() -> None:
    # B lies on C1's ray through A: C1 placed A's person twice; C is another person
    assert _dropped(untrusted=True) == [False, True, False]
    # across the ray C lies 1.4 m from A: a wide enough lateral takes it too
    assert _dropped(untrusted=True, lateral=2.0) == [False, True, True]


def test_a_learned_background_keeps_both_depths() -> None:
    # with a registered background two depths in one mask are two people
    assert _dropped(untrusted=False) == [False, False, False]


def test_untrusted_pixels_of_an_online_view() -> None:
    det, _, _, _ = _scene(untrusted=True)
    seg = det.segmenter
    low = seg.untrusted("C1", (H, W))
    assert low is not None and low.all()     # the seed alone is one sighting
    frame = np.full((H, W, 3), 90, np.uint8)
    frame[20:40, 40:56] = 230                # someone stands on the unknown pixels
    person = np.zeros((H, W), np.int32)
    person[20:40, 40:56] = 1
    for _ in range(seg.config.bg_trust_frames):
        seg.observe(frame, "C1", person)
    low = seg.untrusted("C1", (H, W))
    assert low is not None and low[30, 48] and not low[5, 5]
    half = det.segmenter.untrusted("C1", (H // 2, W // 2))
    assert half is not None and half.shape == (H // 2, W // 2) and half[15, 24]
    fitted, _, _, _ = _scene(untrusted=False)
    assert fitted.segmenter.untrusted("C1", (H, W)) is None


def test_cluster_reports_the_masks_of_its_detections_to_the_caller() -> None:
    # the learning step keeps these masks out of the background: the caller's own set must
    # receive them (a rebinding `|=` once left it empty and the boxes' recall at 0)
    det, _, _, labels = _scene(untrusted=False)
    rng = np.random.default_rng(0)
    parts = [_points((2.0, 3.0), 0, 1, 30), _points((2.0, 3.0), 1, 1, 30)]
    g = Gaussians.concat(parts)
    g.means[:, :2] += rng.normal(0, 0.03, (len(g), 2))
    ids = np.ones(len(g), np.int64)
    kept: set[tuple[int, int]] = set()
    dets = det._cluster(g, ids, labels, kept_masks=kept)
    assert len(dets) == 1
    assert kept == {(0, 1), (1, 1)}
