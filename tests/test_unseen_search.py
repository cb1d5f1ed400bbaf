"""Person search in crops on views whose person boxes are not trusted
(``SegmentationConfig.bg_search_crops``): a blob that holds pixels not yet trusted (seen as
background in fewer than ``bg_trust_frames`` frames) is searched for a person in a crop
around it; where one is found, the blob keeps of those pixels only the ones inside the
(narrowed) box, the rest being the seed's wrong filled-in floor or a ghost of the first
frame."""

from __future__ import annotations

import numpy as np
from test_fusion import H, W
from test_pipeline import _calibration

from dchm.config import DetectorConfig, SegmentationConfig
from dchm.pipeline import Detector, _BoxCache
from dchm.segmentation import BackgroundSegmenter

HOLE = (slice(10, 50), slice(20, 60))       # the seed's filled-in person box, never seen


class FakeBoxes:
    """A person detector that finds nobody in whole frames (so its boxes are never
    trusted) and, in any crop it is shown, a person at ``found`` (image pixels)."""

    def __init__(self, found: tuple[float, float, float, float] | None) -> None:
        self.found = found
        self.crops: list[np.ndarray] = []

    def detect(self, image: np.ndarray, *, score_threshold: float | None = None
               ) -> tuple[np.ndarray, np.ndarray]:
        return np.zeros((0, 4), np.float32), np.zeros(0, np.float32)

    def detect_in(self, image: np.ndarray, crops: np.ndarray, *,
                  score_threshold: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        self.crops.append(np.asarray(crops))
        if self.found is None or len(crops) == 0:
            return np.zeros((0, 4), np.float32), np.zeros(0, np.float32)
        return np.array([self.found], np.float32), np.array([0.5], np.float32)


def _site() -> np.ndarray:
    """The empty site: a textured floor (a uniform frame would count as a blanked feed)."""
    return np.random.default_rng(0).integers(60, 200, (H, W, 3)).astype(np.uint8)


def _scene(found: tuple[float, float, float, float] | None, crops: int = 32,
           trusted: bool = False, watched: bool = True, unseen_boxes: bool = True
           ) -> tuple[Detector, FakeBoxes, list[np.ndarray]]:
    """Two online views seeded with ``HOLE`` unknown; ``watched``: then shown the empty
    site with the hole kept out until the rest is trusted (else seen once, at the seed)."""
    cfg = DetectorConfig(segmentation=SegmentationConfig(bg_search_crops=crops,
                                                         bg_unseen_boxes=unseen_boxes))
    seg = BackgroundSegmenter(cfg.segmentation)
    boxes = FakeBoxes(found)
    det = Detector(_calibration(), cfg, segmenter=seg, person_boxes=boxes)  # type: ignore[arg-type]
    frame = _site()
    hole = np.zeros((H, W), bool)
    hole[HOLE] = True
    for cam in det.cameras:
        seg.seed(cam.name, frame, hole)
        for _ in range(cfg.segmentation.bg_trust_frames if watched else 0):
            seg.observe(frame, cam.name, hole.astype(np.int32))
        if trusted:
            seg.note_box_coverage(cam.name, 1.0)
    labels = [np.zeros((H, W), np.int32) for _ in det.cameras]
    labels[0][8:52, 18:62] = 1          # C1: the whole filled-in box differs from the frame
    return det, boxes, labels


def _search(det: Detector, labels: list[np.ndarray]) -> tuple[list[np.ndarray], list]:
    images = {c.name: _site() for c in det.cameras}
    return det._unseen_in_boxes(labels, _BoxCache(det, images))


def test_a_blob_keeps_its_untrusted_pixels_inside_the_found_box() -> None:
    det, boxes, labels = _scene(found=(30.0, 12.0, 50.0, 50.0))
    out, gone = _search(det, labels)
    assert len(boxes.crops) == 1 and len(boxes.crops[0]) == 1     # one blob, one crop
    x0, y0, x1, y1 = boxes.crops[0][0]
    assert x0 <= 18 and y0 <= 8 and x1 >= 62 and y1 >= 52       # the crop holds the blob
    lab = out[0]
    # the box narrowed to 80 % of its width: columns 32-47 of the unknown rows stay
    assert (lab[12:50, 33:47] == 1).all()
    assert (lab[12:50, 20:30] == 0).all() and (lab[12:50, 51:60] == 0).all()
    # pixels trusted as background are not the rule's: the blob's rim outside the hole
    # stays where it joins the kept part
    assert lab[9, 40] == 1 and lab[9, 20] == 1
    assert gone[0] is not None and (gone[0][12:50, 20:30] > 0).all()   # learned as before
    assert gone[1] is None and (out[1] == 0).all()


def test_floor_seen_only_in_the_first_frame_is_not_trusted_yet() -> None:
    # the first frame alone is one sighting: someone the seed boxes missed may have stood
    # there, and their ghost merges with the passer-by the crop finds
    det, boxes, labels = _scene(found=(30.0, 12.0, 50.0, 50.0), watched=False)
    lab = _search(det, labels)[0][0]
    assert (lab[12:50, 33:47] == 1).all()
    assert lab[9, 40] == 0 and lab[9, 20] == 0 and (lab[12:50, 18:30] == 0).all()


def test_the_search_runs_with_bg_unseen_boxes_off() -> None:
    # the search is its own setting (bg_search_crops): the trusted-boxes rule being off
    # does not switch it off too
    det, boxes, labels = _scene(found=(30.0, 12.0, 50.0, 50.0), unseen_boxes=False)
    lab = _search(det, labels)[0][0]
    assert len(boxes.crops) == 1
    assert (lab[12:50, 33:47] == 1).all() and (lab[12:50, 20:30] == 0).all()


def test_no_box_found_leaves_the_blob_alone() -> None:
    det, boxes, labels = _scene(found=None)
    out, gone = _search(det, labels)
    assert len(boxes.crops) == 1
    np.testing.assert_array_equal(out[0], labels[0])
    assert gone == [None, None]


def test_the_search_is_off_at_zero_crops_and_where_boxes_are_trusted() -> None:
    for kwargs in ({"crops": 0}, {"trusted": True}):
        det, boxes, labels = _scene(found=(30.0, 12.0, 50.0, 50.0), **kwargs)  # type: ignore[arg-type]
        out, _ = _search(det, labels)
        assert boxes.crops == []
        if kwargs.get("trusted"):
            continue    # trusted boxes: the frame's own (none here) decide, as before
        np.testing.assert_array_equal(out[0], labels[0])


def test_the_crops_per_frame_set_are_bounded_most_never_seen_pixels_first() -> None:
    det, boxes, labels = _scene(found=None, crops=2)
    labels[0][:] = 0
    labels[0][10:50, 20:30] = 1         # 400 never-seen pixels
    labels[0][10:50, 32:60] = 2         # 1120
    labels[1][HOLE] = 3                 # 1600, in the other view
    _search(det, labels)
    shown = np.concatenate(boxes.crops)
    assert len(shown) == 2              # the budget, over both views
    # the two largest: C2's blob and C1's label 2 (its crop centred on columns 32-60)
    centres = sorted(float(c[0] + c[2]) / 2 for c in shown)
    assert centres == [40.0, 46.0]
