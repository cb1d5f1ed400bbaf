"""The error split: each unmatched point gets the cause its neighbourhood says."""

from __future__ import annotations

import numpy as np

from dchm.calibration import GroundArea
from dchm.errors import error_split, frame_errors


def test_each_cause_is_found_once() -> None:
    ground = GroundArea((0.0, 10.0), (0.0, 10.0))
    gt = np.array([[1.0, 1.0],      # matched exactly; a duplicate 0.7 m away
                   [5.0, 5.0],      # detected 0.8 m off: offset (FP and FN)
                   [8.0, 2.0],      # two people 0.6 m apart, one detection between: merged
                   [8.0, 2.6],
                   [2.0, 8.0],      # nothing near: missed
                   [9.0, 9.0]])     # nothing near, seen by one view only: unseen
    pred = np.array([[1.0, 1.0], [1.7, 1.0], [5.8, 5.0], [8.0, 2.3],
                     [5.0, 9.0],    # ghost on empty floor
                     [15.0, 5.0]])  # outside the area
    views = np.array([3, 3, 3, 3, 3, 1])
    e = frame_errors(gt, pred, frame=7, ground=ground, gt_views=views)
    assert e.fp == {"ghost": 1, "duplicate": 1, "offset": 1, "outside": 1}
    assert e.fn == {"missed": 1, "merged": 1, "offset": 1, "unseen": 1}
    assert e.per_frame == [(7, 4, 4)]


def test_split_sums_frames_and_ranks_the_worst() -> None:
    gt = np.array([[0, 1.0, 1.0], [1, 1.0, 1.0], [1, 4.0, 4.0]])
    pred = np.array([[0, 1.0, 1.1], [1, 7.0, 7.0]])
    e = error_split(gt, pred, [0, 1, 2])
    assert sum(e.fp.values()) == 1 and sum(e.fn.values()) == 2
    assert e.worst(5) == [1]            # frames without errors are not "worst"
    assert "ghost 1" in e.summary()
