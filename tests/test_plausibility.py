"""Plausibility: blobs stood upright on the calibrated ground, and view support of spots."""

from __future__ import annotations

import numpy as np
import pytest

from dchm.calibration import GroundArea
from dchm.plausibility import blob_geometry, plausible_blobs, view_support

GROUND = GroundArea((0.0, 10.0), (0.0, 10.0))


@pytest.fixture
def cam(look_at_camera):
    # 3 m high, looking at the middle of the area; asymmetric K and image
    return look_at_camera("C1", (5.0, -4.0, 3.0), (5.0, 5.0, 0.0), width=320, height=240,
                          fx=260.0, fy=240.0)


def _paint_board(cam, x: float, y: float, height: float, width: float, label: int,
                 lab: np.ndarray) -> None:
    """Paint the image of an upright ``width x height`` m cross of two boards standing at
    (x, y), one along x and one along y, so that every view sees its full width."""
    zs = np.linspace(0.0, height, 60)
    ds = np.linspace(-width / 2, width / 2, 30)
    pts = np.array([p for z in zs for d in ds for p in ([x + d, y, z], [x, y + d, z])])
    uv, z = cam.project(pts)
    u = np.rint(uv[:, 0]).astype(int)
    v = np.rint(uv[:, 1]).astype(int)
    ok = (z > 0) & (u >= 0) & (u < lab.shape[1]) & (v >= 0) & (v < lab.shape[0])
    lab[v[ok], u[ok]] = label
    import cv2
    m = cv2.morphologyEx((lab == label).astype(np.uint8), cv2.MORPH_CLOSE, np.ones((3, 3)))
    lab[m > 0] = label


def test_geometry_recovers_height_width_and_foot(cam) -> None:
    lab = np.zeros((cam.height, cam.width), np.int32)
    _paint_board(cam, 4.0, 5.0, 1.75, 0.5, 1, lab)
    _paint_board(cam, 6.5, 3.0, 1.2, 0.4, 2, lab)
    geo = blob_geometry(lab, cam)
    assert list(geo.labels) == [1, 2]
    np.testing.assert_allclose(geo.height, [1.75, 1.2], atol=0.1)
    np.testing.assert_allclose(geo.width, [0.5, 0.4], atol=0.15)  # head nearer than feet
    # the nearest edge of the cross is the foot the camera sees
    np.testing.assert_allclose(geo.foot[0, :2], [4.0, 4.75], atol=0.15)
    np.testing.assert_allclose(geo.foot[:, 2], 0.0, atol=1e-9)
    assert not geo.cut_top.any() and not geo.cut_bottom.any()


def test_floor_patch_wall_and_outside_are_dropped_people_kept(cam) -> None:
    lab = np.zeros((cam.height, cam.width), np.int32)
    _paint_board(cam, 4.0, 5.0, 1.75, 0.5, 1, lab)          # a person
    _paint_board(cam, 3.0, 2.0, 1.7, 2.5, 2, lab)           # merged people: wide, kept
    # a lit floor patch 1 m x 1.5 m on the ground
    pts = np.array([[x, y, 0.0] for x in np.linspace(6.0, 7.0, 30)
                    for y in np.linspace(6.0, 7.5, 30)])
    uv, _ = cam.project(pts)
    lab[np.rint(uv[:, 1]).astype(int), np.rint(uv[:, 0]).astype(int)] = 3
    lab[5:15, 150:200] = 4                                   # above the horizon: a wall
    _paint_board(cam, 5.0, 14.0, 1.7, 0.5, 5, lab)          # 4 m beyond the area
    out, dropped = plausible_blobs(lab, cam, GROUND)
    assert dropped == 3
    assert set(np.unique(out)) == {0, 1, 2}
    np.testing.assert_array_equal(out == 1, lab == 1)       # kept blobs are untouched


def test_cut_blobs_are_not_judged_on_what_is_cut(cam) -> None:
    lab = np.zeros((cam.height, cam.width), np.int32)
    lab[200:, 100:130] = 1          # a person's upper body entering from the bottom edge
    lab[0:30, 40:60] = 2            # touches the top: only a lower bound on height
    out, dropped = plausible_blobs(lab, cam, GROUND, max_height=0.5 + 1e-3, min_height=0.5)
    assert (out == 1).any()         # cut at the bottom: foot unknown, kept
    assert dropped <= 1


def test_view_support_counts_seeing_and_confirming_views(look_at_camera) -> None:
    a = look_at_camera("A", (5.0, -4.0, 3.0), (5.0, 5.0, 0.0), width=320, height=240)
    b = look_at_camera("B", (-4.0, 5.0, 3.0), (5.0, 5.0, 0.0), width=200, height=150)
    c = look_at_camera("C", (5.0, 30.0, 3.0), (5.0, 40.0, 0.0))       # looks away
    fa = np.zeros((240, 320), np.int32)
    fb = np.zeros((150, 200), np.int32)
    _paint_board(a, 5.0, 5.0, 1.7, 0.5, 1, fa)
    _paint_board(b, 5.0, 5.0, 1.7, 0.5, 1, fb)
    _paint_board(a, 3.0, 7.0, 1.7, 0.5, 2, fa)   # a ghost only A shows
    fc = np.zeros((c.height, c.width), np.int32)
    seen, conf = view_support(np.array([[5.0, 5.0], [3.0, 7.0], [9.0, 9.5]]), [a, b, c],
                              [fa, fb, fc])
    assert list(seen[:2]) == [2, 2]
    assert list(conf) == [2, 1, 0]
    assert seen[2] <= 2


def test_detector_drops_a_one_view_ghost_where_others_see_the_spot(look_at_camera) -> None:
    from dchm.calibration import Calibration
    from dchm.config import DetectorConfig
    from dchm.pipeline import Detector

    a = look_at_camera("A", (5.0, -4.0, 3.0), (5.0, 5.0, 0.0), width=320, height=240,
                       fx=260.0, fy=240.0)
    b = look_at_camera("B", (-4.0, 5.0, 3.0), (5.0, 5.0, 0.0), width=320, height=240,
                       fx=260.0, fy=240.0)
    calib = Calibration((a, b), GROUND)
    fa = np.zeros((240, 320), np.int32)
    fb = np.zeros((240, 320), np.int32)
    _paint_board(a, 5.0, 5.0, 1.7, 0.5, 1, fa)
    _paint_board(b, 5.0, 5.0, 1.7, 0.5, 1, fb)
    _paint_board(a, 3.0, 7.0, 1.7, 0.5, 2, fa)   # in view of B too, but B shows nothing
    images = {n: np.full((240, 320, 3), 120, np.uint8) for n in ("A", "B")}
    masks = {"A": fa, "B": fb}
    base = {"depth": {"kind": "cardboard"}, "fusion": {"max_rejections": 100}}
    on = Detector(calib, DetectorConfig.from_dict(
        {**base, "plausibility": {"view_support": True}})).detect(images, masks=masks)
    off = Detector(calib, DetectorConfig.from_dict(
        {**base, "plausibility": {"view_support": False}})).detect(images, masks=masks)
    near = lambda r, x, y: [d for d in r.detections if np.hypot(d.x - x, d.y - y) < 0.6]  # noqa: E731
    assert near(on, 5.0, 5.0) and near(off, 5.0, 5.0)
    assert near(off, 3.0, 7.0) and not near(on, 3.0, 7.0)


def test_noisy_footage_switches_the_stricter_filters_by_the_noise_floor(look_at_camera
                                                                        ) -> None:
    """``noisy.mode = auto``: the background model's noise floor (near 0 on a clean render,
    well above on a noisy camera) picks the fusion and clustering settings; no labels."""
    from dchm.calibration import Calibration
    from dchm.config import DetectorConfig
    from dchm.pipeline import Detector
    from dchm.segmentation import BackgroundSegmenter

    a = look_at_camera("A", (5.0, -4.0, 3.0), (5.0, 5.0, 0.0), width=320, height=240)
    calib = Calibration((a,), GROUND)
    rng = np.random.default_rng(3)
    bg = rng.integers(60, 200, (240, 320, 3)).astype(np.uint8)
    cfg = DetectorConfig.from_dict({"depth": {"kind": "cardboard"}})
    clean = Detector(calib, cfg, segmenter=BackgroundSegmenter(cfg.segmentation).fit({"A": bg}))
    clean.detect({"A": bg})
    assert clean.segmenter.noise_floor() < 1.0 and not clean.noisy
    assert clean.effective_filters() == (cfg.fusion, cfg.clustering)
    noisy = Detector(calib, cfg, segmenter=BackgroundSegmenter(cfg.segmentation).fit({"A": bg}))
    for _ in range(3):
        frame = np.clip(bg + rng.normal(0, 8, bg.shape), 0, 255).astype(np.uint8)
        noisy.detect({"A": frame})
    assert noisy.segmenter.noise_floor() > cfg.noisy.noise_level and noisy.noisy
    fc, cc = noisy.effective_filters()
    assert (fc.min_confirmations, fc.confirm_weight, fc.filter_dilation) == (
        cfg.noisy.min_confirmations, cfg.noisy.confirm_weight, cfg.noisy.filter_dilation)
    assert cc.min_confidence == cfg.noisy.min_confidence
    assert cc.multiview_confidence == cfg.noisy.multiview_confidence
    forced = Detector(calib, cfg.replace(noisy={"mode": "off"}),
                      segmenter=noisy.segmenter)
    assert not forced.noisy


def test_points_no_other_camera_covers_are_kept_by_the_confirmation_rule(look_at_camera
                                                                         ) -> None:
    from dchm.fusion import Gaussians, foreground_filter, ground_coverage

    a = look_at_camera("A", (5.0, -4.0, 3.0), (5.0, 5.0, 0.0), width=320, height=240)
    b = look_at_camera("B", (-4.0, 5.0, 3.0), (5.0, 5.0, 0.0), width=320, height=240)
    # from A: one point B sees on background, one behind B's back (B does not cover it)
    means = np.array([[5.0, 5.0, 1.0], [-8.0, 5.0, 1.0]])
    g = Gaussians(means, np.zeros((2, 3), np.float32), np.ones(2, np.float32),
                  np.zeros(2, np.int32), np.ones(2, np.int32))
    cover = ground_coverage(g, [a, b])
    assert list(cover) == [1, 0]
    fgs = [np.ones((240, 320), np.int32), np.zeros((240, 320), np.int32)]
    keep = foreground_filter(g, [a, b], fgs, min_confirmations=1, unseen_ok=cover == 0)
    assert list(keep) == [False, True]
    keep = foreground_filter(g, [a, b], fgs, min_confirmations=1, unseen_ok=np.zeros(2, bool))
    assert list(keep) == [False, False]


def test_blobs_cut_by_the_bottom_edge_give_no_points_on_noisy_footage() -> None:
    from dchm.pipeline import _without_cut_bottom

    lab = np.zeros((20, 30), np.int32)
    lab[5:20, 2:6] = 1      # reaches the bottom row: feet out of the picture
    lab[3:12, 10:14] = 2
    out = _without_cut_bottom(lab)
    assert not (out == 1).any() and ((out == 2) == (lab == 2)).all()
    assert _without_cut_bottom(np.zeros((4, 4), np.int32)).sum() == 0


def test_points_of_two_views_pass_at_the_lower_multiview_confidence(look_at_camera) -> None:
    """A cluster two views put points into passes at ``multiview_confidence``; one that a
    single view's points make needs ``min_confidence``."""
    from dchm.calibration import Calibration
    from dchm.config import ClusteringConfig, DetectorConfig
    from dchm.fusion import Gaussians
    from dchm.pipeline import Detector

    a = look_at_camera("A", (5.0, -4.0, 3.0), (5.0, 5.0, 0.0), width=320, height=240)
    b = look_at_camera("B", (-4.0, 5.0, 3.0), (5.0, 5.0, 0.0), width=320, height=240)
    det = Detector(Calibration((a, b), GROUND), DetectorConfig.from_dict(
        {"depth": {"kind": "cardboard"}, "clustering": {"position": "median"}}))
    grid = np.stack(np.meshgrid(np.arange(6), np.arange(5)), -1).reshape(-1, 2) * 0.02
    two = np.concatenate([grid + (5.0, 5.0)] * 2)          # 30 points from A, 30 from B
    one = np.concatenate([grid + (3.0, 7.0)] * 2)          # 60 points, all from A
    xy = np.concatenate([two, one])
    n = len(xy)
    g = Gaussians(np.concatenate([xy, np.full((n, 1), 1.0)], axis=1),
                  np.zeros((n, 3), np.float32), np.full(n, 0.01, np.float32),
                  np.array([0] * 30 + [1] * 30 + [0] * 60, np.int32), np.ones(n, np.int32))
    ids = np.array([1] * 60 + [2] * 60)
    labels = [np.zeros((240, 320), np.int32)] * 2

    def found(cc: ClusteringConfig) -> list[tuple[float, float]]:
        return sorted((round(d.x), round(d.y)) for d in det._cluster(g, ids, labels, cc))

    loose = ClusteringConfig(position="median", min_confidence=0.0)
    assert found(loose) == [(3, 7), (5, 5)]           # both are clusters at all
    strict = ClusteringConfig(position="median", min_confidence=10.0,
                              multiview_confidence=10.0)
    assert found(strict) == []
    multiview = ClusteringConfig(position="median", min_confidence=10.0,
                                 multiview_confidence=0.0)
    assert found(multiview) == [(5, 5)]
    # a multiview threshold above min_confidence changes nothing
    above = ClusteringConfig(position="median", min_confidence=0.0, multiview_confidence=10.0)
    assert found(above) == found(loose)
