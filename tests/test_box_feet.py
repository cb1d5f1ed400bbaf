"""Feet from person boxes (dchm.box_feet) and the cardboard boards that stand on them."""

from __future__ import annotations

import numpy as np
import pytest

from dchm.box_feet import box_feet, box_foot_rows, boxed_labels
from dchm.depth import cardboard_boards, cardboard_depth

H, W = 60, 80


def _ground() -> np.ndarray:
    """Ground depth growing towards the bottom rows (near), 0 on the top 10 rows (sky)."""
    rows = np.arange(H, dtype=np.float32)
    gd = np.where(rows >= 10, 100.0 / np.maximum(rows - 5.0, 1.0), 0.0).astype(np.float32)
    return np.repeat(gd[:, None], W, axis=1)


def _edge_depth(row: int) -> float:
    """The cardboard's depth for a foot on ``row`` (the ground at the pixel's lower edge)."""
    return (100.0 / (row - 5.0) + 100.0 / (row + 1 - 5.0)) / 2


def test_a_box_lowers_the_feet_of_a_blob_that_lost_its_legs() -> None:
    lab = np.zeros((H, W), np.int32)
    lab[12:30, 20:30] = 4              # head and torso: the legs (rows 30-49) were not segmented
    box = np.array([[18.0, 11.0, 32.0, 50.0]])   # the person detector's box: feet on row 49
    floors = box_foot_rows(lab, box)
    assert set(floors) == {4}
    fl = floors[4]
    core = slice(int(np.floor(18 + 0.2 * 14)), int(np.ceil(32 - 0.2 * 14)))
    assert (fl[core][lab[:, core].any(axis=0)] == 49).all()
    assert (fl[:18] == -1).all() and (fl[33:] == -1).all()
    d0 = cardboard_depth(lab, _ground(), window=0)
    d1 = cardboard_depth(lab, _ground(), window=0, foot_floor=floors)
    # without the box the blob stands on its hips (row 29), with it on its feet (row 49)
    assert d0[20, 25] == pytest.approx(_edge_depth(29))
    assert d1[20, 25] == pytest.approx(_edge_depth(49))
    assert d1[20, 25] < d0[20, 25]


def test_a_box_leaves_blobs_that_have_their_feet_or_are_someone_else() -> None:
    lab = np.zeros((H, W), np.int32)
    lab[12:49, 10:20] = 1              # whole person: feet on row 48, box bottom row 49
    lab[2:45, 40:50] = 2               # a blob taller than the box above it (not this person)
    lab[30:40, 60:70] = 3              # a blob outside every box
    boxes = np.array([[8.0, 11.0, 22.0, 50.0],     # holds label 1, feet already there
                      [38.0, 20.0, 52.0, 56.0]])   # label 2 starts far above this box
    assert box_foot_rows(lab, boxes) == {}
    # ... and a blob below the gap threshold is left alone, one above it is lowered
    assert box_foot_rows(lab, boxes[:1], min_gap=0.0) != {}


def test_box_feet_change_only_the_blob_they_hold_and_nothing_without_boxes() -> None:
    lab = np.zeros((H, W), np.int32)
    lab[12:30, 20:30] = 4
    lab[20:45, 50:60] = 7
    gd = _ground()
    floors = box_foot_rows(lab, np.array([[18.0, 11.0, 32.0, 50.0]]))
    plain = cardboard_boards(lab, gd, 3, offsets=(0.0, 0.15))
    with_f = cardboard_boards(lab, gd, 3, offsets=(0.0, 0.15), foot_floor=floors)
    for a, b in zip(plain, with_f, strict=True):
        np.testing.assert_array_equal(a[lab == 7], b[lab == 7])
        assert (b[lab == 4] < a[lab == 4]).all()
        assert (b[lab == 0] == 0).all()
    assert box_foot_rows(lab, np.zeros((0, 4))) == {}
    none = cardboard_boards(lab, gd, 3, foot_floor={})
    np.testing.assert_array_equal(none[0], plain[0])
    # a floor for a label the image does not hold is ignored
    ghost = cardboard_boards(lab, gd, 3, foot_floor={99: np.full(W, 55)})
    np.testing.assert_array_equal(ghost[0], plain[0])


def test_box_foot_rows_rejects_bad_arguments() -> None:
    with pytest.raises(ValueError, match="labels"):
        box_foot_rows(np.zeros(5, np.int32), np.zeros((0, 4)))
    with pytest.raises(ValueError, match="core"):
        box_foot_rows(np.zeros((H, W), np.int32), np.zeros((0, 4)), core=0.0)
    with pytest.raises(ValueError, match="contain"):
        box_foot_rows(np.zeros((H, W), np.int32), np.zeros((0, 4)), contain=1.5)


def test_foot_shift_raises_the_feet_above_a_loose_box_bottom() -> None:
    lab = np.zeros((H, W), np.int32)
    lab[12:30, 20:30] = 4
    box = np.array([[18.0, 10.0, 32.0, 50.0]])      # 40 px tall
    assert (box_foot_rows(lab, box)[4] <= 49).all()
    shifted = box_foot_rows(lab, box, foot_shift=0.1)[4]     # 4 px above the bottom edge
    assert shifted.max() == 45



def test_a_blob_of_two_people_is_cut_per_box_and_each_part_stands_on_its_own_feet() -> None:
    from dchm.box_feet import box_feet, split_by_boxes

    lab = np.zeros((H, W), np.int32)
    lab[10:50, 10:24] = 3              # the front person, feet on row 49
    lab[8:40, 24:38] = 3               # the person behind, feet hidden: one blob with the first
    boxes = np.array([[9.0, 9.0, 25.0, 50.0], [23.0, 7.0, 39.0, 41.0]])
    cut, rows = split_by_boxes(lab, boxes)
    assert (lab[lab > 0] == 3).all()                  # the input is not changed
    parts = sorted(np.unique(cut[cut > 0]).tolist())
    assert parts == [3, 4]
    assert (cut[20, 12:20] == 3).all() and (cut[20, 28:36] == 4).all()
    assert rows[3][15] == 49 and rows[4][30] == 40
    gd = _ground()
    # a window as wide as a person, as the cardboard's is with a camera
    whole = cardboard_depth(lab, gd, window=14)
    new, feet = box_feet(lab, boxes)
    d = cardboard_depth(new, gd, window=14, foot_floor=feet.floor, foot_rows=feet.rows)
    # the person behind stood on the front person's feet (row 49); now on their own (row 40)
    assert whole[20, 30] == pytest.approx(_edge_depth(49))
    assert d[20, 30] == pytest.approx(_edge_depth(40))
    assert d[20, 15] == pytest.approx(_edge_depth(49))
    # boxes too close together (the same person twice) or one box: no cut
    same = np.array([[9.0, 9.0, 25.0, 50.0], [11.0, 9.0, 27.0, 50.0]])
    assert split_by_boxes(lab, same)[1] == {}
    assert split_by_boxes(lab, boxes[:1])[1] == {}
    off, _ = box_feet(lab, boxes, separation=0.0)
    np.testing.assert_array_equal(off, lab)


def test_feet_follow_their_labels_through_a_nearest_neighbour_resize() -> None:
    import cv2

    from dchm.box_feet import ViewFeet

    floor = np.full(W, -1, np.int64)
    floor[20:30] = 49
    rows = np.full(W, -1, np.int64)
    rows[50:55] = 40
    feet = ViewFeet({4: floor}, {7: rows})
    assert feet.resized((H, W), (H, W)) is feet
    for h, w in ((120, 160), (30, 40), (288, 360)):
        got = feet.resized((H, W), (h, w))
        # a picture with the foot rows marked, resized as the labels are
        for key, fr, src in ((4, got.floor[4], floor), (7, got.rows[7], rows)):
            marks = np.zeros((H, W), np.uint8)
            cols = np.nonzero(src >= 0)[0]
            for c in cols:
                marks[: src[c] + 1, c] = 1     # a blob that reaches down to the foot row
            big = cv2.resize(marks, (w, h), interpolation=cv2.INTER_NEAREST)
            want = np.full(w, -1, np.int64)
            for c in range(w):
                r = np.nonzero(big[:, c])[0]
                if r.size:
                    want[c] = r.max()          # the blob's lowest row after the resize
            assert np.array_equal(fr, want), (key, h, w)


def test_boxed_labels_are_the_blobs_a_box_holds() -> None:
    lab = np.zeros((H, W), np.int32)
    lab[12:30, 20:30] = 4              # inside the box
    lab[5:55, 50:60] = 6               # a tall blob: the box at its side does not hold it
    lab[40:45, 70:75] = 9              # no box near
    boxes = np.array([[18.0, 11.0, 32.0, 50.0], [48.0, 20.0, 62.0, 40.0]])
    assert boxed_labels(lab, boxes) == frozenset({4})
    assert boxed_labels(lab, np.zeros((0, 4))) == frozenset()
    assert boxed_labels(np.zeros((H, W), np.int32), boxes) == frozenset()
    _, feet = box_feet(lab, boxes)
    assert feet.boxed == frozenset({4})
    with pytest.raises(ValueError, match="labels"):
        boxed_labels(lab[0], boxes)
