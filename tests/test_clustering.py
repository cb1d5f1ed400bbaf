"""Per-ID DBSCAN, confidence normalisation, ground NMS, crop, and the foot-point baseline."""

from __future__ import annotations

import numpy as np
import pytest
from test_fusion import BOX, look_at, render_box, two_cameras

from dchm.calibration import GroundArea
from dchm.clustering import (
    Cluster,
    cluster_by_id,
    cluster_confidence,
    cluster_masks,
    crop_to_area,
    dbscan_ground,
    dominant_masks,
    expected_points,
    ground_nms,
    mask_owners,
    split_by_masks,
)
from dchm.config import ClusteringConfig, ConfigError, FootpointConfig
from dchm.footpoint import cluster_foot_points, foot_pixels, foot_points


def _disc(rng: np.random.Generator, centre, n: int, r: float = 0.2) -> np.ndarray:
    ang = rng.uniform(0, 2 * np.pi, n)
    rad = r * np.sqrt(rng.uniform(0, 1, n))
    return np.asarray(centre) + np.stack([rad * np.cos(ang), rad * np.sin(ang)], axis=1)


def test_dbscan_splits_two_people_one_metre_apart() -> None:
    rng = np.random.default_rng(1)
    xy = np.concatenate([_disc(rng, (3.0, 4.0), 400), _disc(rng, (4.0, 4.0), 300)])
    ids = np.zeros(len(xy), np.int64)          # one ID (a merged blob)
    cl = cluster_by_id(xy, ids, ClusteringConfig())
    assert len(cl) == 2
    centres = sorted(c.centre[0] for c in cl)
    assert centres[0] == pytest.approx(3.0, abs=0.05)
    assert centres[1] == pytest.approx(4.0, abs=0.05)
    assert sorted(len(c.members) for c in cl) == [300, 400]


def test_tau_cluster_drops_small_ids_and_noise() -> None:
    rng = np.random.default_rng(2)
    xy = np.concatenate([_disc(rng, (0, 0), 50), _disc(rng, (5, 5), 8),
                         rng.uniform(10, 20, (5, 2))])
    ids = np.array([0] * 50 + [1] * 8 + [2] * 5)
    cl = cluster_by_id(xy, ids, ClusteringConfig(tau_cluster=10))
    assert [c.id for c in cl] == [0]


def test_dbscan_ground_matches_plain_labels_on_separated_clouds() -> None:
    rng = np.random.default_rng(3)
    xy = np.concatenate([_disc(rng, (0, 0), 100), _disc(rng, (2, 0), 100)])
    lab = dbscan_ground(xy, eps=0.15, min_samples=4)
    assert len(set(lab[:100])) == 1 and len(set(lab[100:])) == 1 and lab[0] != lab[150]


def test_split_by_masks_separates_people_one_view_sees_apart() -> None:
    rng = np.random.default_rng(3)
    a = rng.normal([0.0, 0.0], 0.08, (60, 2))
    b = rng.normal([0.8, 0.0], 0.08, (60, 2))
    bridge = np.stack([np.linspace(0, 0.8, 40), np.zeros(40)], axis=1)
    xy = np.concatenate([a, b, bridge])
    # view 0 sees the two people as two masks (labels 1, 2); view 1 as one blob (label 5)
    views = np.array([0] * 30 + [1] * 30 + [0] * 30 + [1] * 30 + [1] * 40)
    labels = np.array([1] * 30 + [5] * 30 + [2] * 30 + [5] * 30 + [5] * 40)
    one = [Cluster(np.median(xy, axis=0), np.arange(len(xy)), 7)]
    parts = split_by_masks(one, xy, views, labels, separation=0.5, min_points=20,
                           tau_cluster=10)
    assert len(parts) == 2 and all(p.id == 7 for p in parts)
    centres = sorted(float(p.centre[0]) for p in parts)
    assert abs(centres[0]) < 0.15 and abs(centres[1] - 0.8) < 0.15
    assert sum(p.members.size for p in parts) == len(xy)
    # masks closer than the separation (one person cut in two by a post) stay one cluster
    near = split_by_masks(one, xy, views, labels, separation=1.0, min_points=20,
                          tau_cluster=10)
    assert len(near) == 1 and near[0] is one[0]
    # too few points in a mask to name a person, or the split switched off
    assert len(split_by_masks(one, xy, views, labels, separation=0.5, min_points=31,
                              tau_cluster=10)) == 1
    assert split_by_masks(one, xy, views, labels, separation=0.0, min_points=20,
                          tau_cluster=10) == one


def test_ground_nms_keeps_the_best_within_radius() -> None:
    xy = np.array([[0.0, 0.0], [0.3, 0.0], [1.0, 0.0], [0.0, 0.44]])
    keep = ground_nms(xy, np.array([0.5, 0.9, 0.4, 0.1]), radius=0.45)
    # 1 (best) suppresses 0 (0.3 m); 2 is 0.7 m from 1: kept; 3 is 0.44 m from 0 (gone)
    # but 0.53 m from 1: kept
    assert keep.tolist() == [1, 2, 3]


def test_crop_to_area() -> None:
    area = GroundArea((0, 10), (0, 5))
    xy = np.array([[1, 1], [11, 1], [10.2, 5.0]])
    assert crop_to_area(xy, area).tolist() == [True, False, False]
    assert crop_to_area(xy, area, margin=0.5).tolist() == [True, False, True]


def test_expected_points_fall_with_distance_squared() -> None:
    cam = look_at("C1", (0.0, -10.0, 2.0), (0.0, 0.0, 0.8))
    exp = expected_points(np.array([[0.0, -5.0], [0.0, 0.0], [0.0, -30.0]]), [cam], 2, 0.5, 1.7)
    assert exp[2, 0] == 0.0                     # behind the camera
    z = cam.project(np.array([[0.0, -5.0, 0.85], [0.0, 0.0, 0.85]]))[1]
    expect = cam.K[0, 0] * cam.K[1, 1] * 0.5 * 1.7 / z**2 / 4
    np.testing.assert_allclose(exp[:2, 0], expect)


def test_expected_points_count_only_what_the_image_shows() -> None:
    # a camera 1.5 m high looking ahead: a person 1.5 m in front has the feet below the
    # image's bottom edge; one 6 m away is whole in the picture
    cam = look_at("C1", (0.0, 0.0, 1.5), (0.0, 5.0, 1.0))
    xy = np.array([[0.0, 1.5], [0.0, 6.0]])
    whole = expected_points(xy, [cam], 1, 0.5, 1.7)[:, 0]
    seen = expected_points(xy, [cam], 1, 0.5, 1.7, clip_to_image=True)[:, 0]
    foot = cam.project(np.array([[0.0, 1.5, 0.0], [0.0, 1.5, 1.7]]))[0]
    assert foot[0, 1] > cam.height > foot[1, 1] > 0          # the image cuts the legs off
    frac = (cam.height - foot[1, 1]) / (foot[0, 1] - foot[1, 1])
    assert seen[0] == pytest.approx(whole[0] * frac, rel=0.02)
    assert seen[1] == pytest.approx(whole[1])
    with pytest.raises(ConfigError, match="clip_expected"):
        ClusteringConfig(clip_expected=1)  # type: ignore[arg-type]


def test_confidence_normalised_per_best_view() -> None:
    cams = two_cameras()
    centre = np.array([2.0, 3.0])
    exp = expected_points(centre[None], cams, 2, 0.5, 1.7)[0]
    assert (exp > 0).all()
    views = np.array([0] * int(exp[0] / 2) + [1] * 5)
    cl = [Cluster(centre, np.arange(len(views)), 0)]
    conf = cluster_confidence(cl, views, cams, 2, ClusteringConfig(normalise="best_view"))
    assert conf[0] == pytest.approx(int(exp[0] / 2) / exp[0])
    raw = cluster_confidence(cl, views, cams, 2, ClusteringConfig(normalise="none"))
    assert raw[0] == len(views) and cl[0].confidence == len(views)


def test_clustering_config_validation() -> None:
    with pytest.raises(ConfigError, match="eps"):
        ClusteringConfig(eps=0)
    with pytest.raises(ConfigError, match="normalise"):
        ClusteringConfig(normalise="sum")


# -- foot-point baseline -------------------------------------------------------------------
def test_foot_pixel_is_the_median_column_of_the_lowest_rows() -> None:
    lab = np.zeros((50, 70), np.int32)
    lab[10:40, 20:30] = 3
    lab[38:41, 24:27] = 3       # a foot sticking out below: lowest row 40, columns 24..26
    uv, ids = foot_pixels(lab, foot_rows=0.05)
    assert ids.tolist() == [3]
    assert uv[0].tolist() == [25.0, 40.0]


def test_foot_points_of_two_views_cluster_to_the_person() -> None:
    cams = two_cameras()
    labs = [render_box(c, *BOX)[0] for c in cams]
    fp = foot_points(labs, cams, FootpointConfig())
    assert fp.xy.shape == (2, 2)
    groups = cluster_foot_points(fp, FootpointConfig())
    assert len(groups) == 1
    centre, conf, views = groups[0]
    assert np.hypot(*(centre - [2.0, 3.0])) < 0.35
    assert conf == 2.0 and views == [0, 1]


def test_dominant_and_contributing_masks_of_clusters() -> None:
    # points: view 0 label 3 (5), view 0 label 4 (2), view 1 label 7 (4); one empty cluster
    views = np.array([0] * 7 + [1] * 4)
    labels = np.array([3, 3, 3, 3, 3, 4, 4, 7, 7, 7, 7])
    a = Cluster(np.zeros(2), np.arange(11), 1)
    b = Cluster(np.zeros(2), np.array([5, 6, 7]), 2)
    empty = Cluster(np.zeros(2), np.zeros(0, np.int64), 3)
    dom = dominant_masks([a, b, empty], views, labels, 2)
    assert dom.tolist() == [[0, 3], [0, 4], [-1, -1]]
    assert cluster_masks([a, b, empty], views, labels, 4) == [{(0, 3), (1, 7)}, set(), set()]
    assert cluster_masks([b], views, labels, 1) == [{(0, 4), (1, 7)}]
    assert mask_owners([a, b, empty], views, labels, 1) == {(0, 3): [0], (0, 4): [0, 1],
                                                             (1, 7): [0, 1]}
    assert mask_owners([a, b, empty], views, labels, 4) == {(0, 3): [0], (1, 7): [0]}
    assert dominant_masks([], views, labels, 2).shape == (0, 2)
