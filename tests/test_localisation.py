"""Detection positions from the views' bearing lines (dchm.localisation)."""

from __future__ import annotations

import numpy as np
import pytest

from dchm.config import ClusteringConfig, ConfigError
from dchm.localisation import bearing_positions


def _board(cam: np.ndarray, person: np.ndarray, depth_error: float, n: int = 40,
           half_width: float = 0.2) -> np.ndarray:
    """(n, 2) points a view at ``cam`` lifts for a person at ``person``: a board across the
    ray, ``depth_error`` metres too far along it."""
    ray = person - cam
    dist = np.hypot(*ray)
    d = ray / dist
    nrm = np.array([-d[1], d[0]])
    s = np.linspace(-half_width, half_width, n)
    return cam + d * (dist + depth_error) + s[:, None] * nrm


def test_two_views_that_misjudge_the_distance_meet_at_the_person() -> None:
    person = np.array([3.0, 4.0])
    cams = np.array([[0.0, 0.0], [8.0, 0.0]])
    pts = np.concatenate([_board(cams[0], person, +0.6), _board(cams[1], person, -0.5)])
    view = np.repeat([0, 1], 40)
    start = pts.mean(axis=0)[None]          # what a median of the points gives
    assert np.hypot(*(start[0] - person)) > 0.1
    got, used = bearing_positions(start, pts, view, cams, depth_window=1.0,
                                  depth_weight=1e-3, iterations=3)
    assert used.tolist() == [2]
    assert np.hypot(*(got[0] - person)) < 0.02


def test_one_view_gives_its_own_point_and_no_evidence_keeps_the_start() -> None:
    person = np.array([2.0, 5.0])
    cams = np.array([[0.0, 0.0], [9.0, 9.0]])
    pts = _board(cams[0], person, 0.0)
    view = np.zeros(len(pts), np.int64)
    got, used = bearing_positions(person[None] + [0.05, 0.0], pts, view, cams)
    assert used.tolist() == [1]
    np.testing.assert_allclose(got[0], person, atol=0.02)
    far = np.array([[8.0, 1.0]])             # no view has points near it
    got, used = bearing_positions(far, pts, view, cams)
    assert used.tolist() == [0]
    np.testing.assert_array_equal(got, far)
    got, used = bearing_positions(np.zeros((0, 2)), pts, view, cams)
    assert got.shape == (0, 2) and used.shape == (0,)


def test_a_neighbour_beyond_the_lateral_window_does_not_pull() -> None:
    a, b = np.array([3.0, 5.0]), np.array([3.8, 5.0])
    cams = np.array([[3.0, 0.0], [9.0, 5.0]])
    pts = np.concatenate([_board(cams[0], a, 0.3), _board(cams[0], b, 0.0),
                          _board(cams[1], a, 0.0)])
    view = np.repeat([0, 0, 1], 40)
    got, _ = bearing_positions(a[None] + [0.1, 0.2], pts, view, cams, lateral=0.3,
                               depth_weight=1e-3)
    assert np.hypot(*(got[0] - a)) < 0.05


def test_position_settings_are_checked() -> None:
    assert ClusteringConfig().position == "bearings"
    with pytest.raises(ConfigError, match="position"):
        ClusteringConfig(position="mean")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="bearing_lateral"):
        ClusteringConfig(bearing_lateral=0.0)
    with pytest.raises(ConfigError, match="bearing_min_points"):
        ClusteringConfig(bearing_min_points=0)
    with pytest.raises(ConfigError, match="bearing_iterations"):
        ClusteringConfig(bearing_iterations=0)
    with pytest.raises(ConfigError, match="bearing_max_points"):
        ClusteringConfig(bearing_max_points=0)
