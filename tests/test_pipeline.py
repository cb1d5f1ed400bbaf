"""The Detector: validation, config round trip, constructed and synthetic end-to-end runs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from test_fusion import BOX, H, W, render_box, two_cameras

from dchm.calibration import Calibration, GroundArea
from dchm.config import ConfigError, DetectorConfig, FusionConfig
from dchm.depth import CardboardDepth, OracleDepth
from dchm.pipeline import STAGES, Detector, FrameSetError, processing_size
from dchm.segmentation import BackgroundSegmenter, GivenSegmenter


def _calibration() -> Calibration:
    return Calibration(tuple(two_cameras()), GroundArea((-2.0, 6.0), (0.0, 6.0)))


def _frame(calib: Calibration):
    images, masks, depths = {}, {}, {}
    for cam in calib.cameras:
        lab, dep = render_box(cam, *BOX)
        img = np.full((H, W, 3), 90, np.uint8)
        img[lab > 0] = (200, 40, 40)
        images[cam.name], masks[cam.name], depths[cam.name] = img, lab * 5, dep
    return images, masks, depths


def test_config_round_trip_and_errors() -> None:
    cfg = DetectorConfig(method="footpoint", fusion=FusionConfig(stride=3))
    d = cfg.to_dict()
    assert d["matching"]["tau_vis"] == 0.05
    back = DetectorConfig.from_dict(d)
    assert back == cfg
    partial = DetectorConfig.from_dict({"clustering": {"eps": 0.3}})
    assert partial.clustering.eps == 0.3 and partial.fusion == FusionConfig()
    with pytest.raises(ConfigError, match="bogus"):
        DetectorConfig.from_dict({"fusion": {"bogus": 1}})
    with pytest.raises(ConfigError, match="stride"):
        DetectorConfig.from_dict({"fusion": {"stride": 0}})
    with pytest.raises(ConfigError, match="method"):
        DetectorConfig(method="mvdet")
    assert cfg.replace(fusion={"stride": 4}).fusion.stride == 4


def test_processing_size_never_upscales() -> None:
    assert processing_size(1920, 1080, 640) == (640, 360)
    assert processing_size(96, 64, 640) == (96, 64)


def test_validation_errors_name_the_problem() -> None:
    calib = _calibration()
    det = Detector(calib, segmenter=GivenSegmenter(), depth=OracleDepth())
    images, masks, depths = _frame(calib)
    with pytest.raises(FrameSetError, match="missing \\['C2'\\]"):
        det.detect({"C1": images["C1"]})
    with pytest.raises(FrameSetError, match="unknown \\['C9'\\]"):
        det.detect({**images, "C9": images["C1"]})
    with pytest.raises(FrameSetError, match="size 64x96"):
        det.detect({**images, "C1": np.zeros((96, 64, 3), np.uint8)})
    with pytest.raises(FrameSetError, match="uint8"):
        det.detect({**images, "C1": images["C1"].astype(np.float32)})
    with pytest.raises(FrameSetError, match="masks"):
        det.detect(images, masks={"C1": masks["C1"]})
    with pytest.raises(FrameSetError, match="integer labels"):
        det.detect(images, masks={n: m.astype(np.float32) for n, m in masks.items()},
                   depths=depths)
    with pytest.raises(FrameSetError, match="given"):
        det.detect(images)
    with pytest.raises(FrameSetError, match="oracle"):
        det.detect(images, masks=masks)


def test_box_person_found_with_oracle_depth_and_given_masks() -> None:
    calib = _calibration()
    images, masks, depths = _frame(calib)
    det = Detector(calib, DetectorConfig.from_dict({"fusion": {"stride": 1}}))
    res = det.detect(images, masks=masks, depths=depths)
    assert len(res.detections) == 1
    d = res.detections[0]
    # the visible surfaces are the front faces; the median lies within the box footprint
    assert abs(d.x - 2.0) < 0.2 and abs(d.y - 3.0) < 0.2
    assert d.views == ["C1", "C2"] and d.confidence > 0.1
    assert set(STAGES) | {"total"} == set(res.timings_ms)
    assert res.timings_ms["total"] >= res.timings_ms["match"]


def test_box_person_with_background_and_cardboard_and_footpoint() -> None:
    calib = _calibration()
    images, _, _ = _frame(calib)
    bgs = {n: np.full((H, W, 3), 90, np.uint8) for n in calib.names}
    cfg = DetectorConfig.from_dict({"fusion": {"stride": 1}})
    det = Detector(calib, cfg, segmenter=BackgroundSegmenter(cfg.segmentation).fit(bgs),
                   depth=CardboardDepth(cfg.depth))
    res = det.detect(images)
    assert len(res.detections) == 1
    assert np.hypot(res.detections[0].x - 2.0, res.detections[0].y - 3.0) < 0.35
    assert set(np.unique(res.masks["C1"]).tolist()) == {0, 1}
    foot = Detector(calib, cfg.replace(method="footpoint"),
                    segmenter=BackgroundSegmenter(cfg.segmentation).fit(bgs))
    r2 = foot.detect(images)
    assert len(r2.detections) == 1 and r2.detections[0].views == ["C1", "C2"]
    assert np.hypot(r2.detections[0].x - 2.0, r2.detections[0].y - 3.0) < 0.35


def test_noisy_footage_keeps_the_opening_that_clean_footage_drops() -> None:
    # a 2-pixel-wide bar (a far person's leg) beside the box: clean footage keeps it (no
    # opening), the noisy-footage setting opens it away; the box stays either way
    calib = _calibration()
    images, _, _ = _frame(calib)
    bgs = {n: np.full((H, W, 3), 90, np.uint8) for n in calib.names}
    for img in images.values():
        img[5:45, 3:5] = (200, 40, 40)
    found = {}
    for mode in ("off", "on"):
        cfg = DetectorConfig.from_dict({"noisy": {"mode": mode}})
        det = Detector(calib, cfg, segmenter=BackgroundSegmenter(cfg.segmentation).fit(bgs),
                       depth=CardboardDepth(cfg.depth))
        assert det.noisy == (mode == "on")
        labels = det.segment(images)
        found[mode] = labels[0][5:45, 3:5] > 0
        assert (labels[0] > 0).sum() > 100
    assert found["off"].all() and not found["on"].any()


def test_empty_frame_gives_no_detections() -> None:
    calib = _calibration()
    images = {n: np.full((H, W, 3), 90, np.uint8) for n in calib.names}
    det = Detector(calib)
    res = det.detect(images)          # online background: the first frame is the background
    assert res.detections == []


def test_synthetic_scene_given_masks_oracle_depth(tmp_path: Path) -> None:
    sim = pytest.importorskip("dchm.simulation")
    from dchm.datasets import Dataset
    from dchm.evaluation import evaluate_mod

    sim.write_scene(tmp_path / "s", sim.SceneConfig(cameras=4, people=8, frames=3, width=320,
                                                    height=180, seed=11))
    ds = Dataset.open(tmp_path / "s")
    det = Detector(ds.calibration)
    bg_det = Detector(ds.calibration,
                      segmenter=BackgroundSegmenter().fit(ds.backgrounds() or {}))
    gt, pred, pred_bg, pred_card = [], [], [], []
    for f in ds.frames:
        fs = ds.load_frame(f)
        res = det.detect(fs.images, masks=fs.masks, depths=fs.depths)
        pred += [[f, d.x, d.y] for d in res.detections]
        pred_bg += [[f, d.x, d.y] for d in bg_det.detect(fs.images, depths=fs.depths).detections]
        pred_card += [[f, d.x, d.y] for d in bg_det.detect(fs.images).detections]
        gt += [[f, *p] for p in ds.ground_truth(f).positions]
    gt_rows = np.array(gt)
    assert len(gt_rows) >= 15
    r = evaluate_mod(gt_rows, np.array(pred).reshape(-1, 3), frames=ds.frames)
    assert r.recall >= 90 and r.precision >= 90
    r_bg = evaluate_mod(gt_rows, np.array(pred_bg).reshape(-1, 3), frames=ds.frames)
    assert r_bg.recall >= 80 and r_bg.precision >= 80
    # the service default: background segmentation + cardboard depth
    r_card = evaluate_mod(gt_rows, np.array(pred_card).reshape(-1, 3), frames=ds.frames)
    assert r_card.recall >= 60 and r_card.precision >= 70, r_card.summary()


class _FixedBoxes:
    """A person detector that returns given boxes per view, in calibration order."""

    def __init__(self, boxes: list[np.ndarray]) -> None:
        self.boxes, self.calls = boxes, 0

    def detect(self, image: np.ndarray, *, score_threshold: float | None = None):
        b = self.boxes[self.calls % len(self.boxes)]
        self.calls += 1
        return b, np.ones(len(b), np.float32)


def test_box_feet_put_a_person_whose_legs_fade_back_on_their_feet() -> None:
    # the lower 40 % of the person has the floor's colour in every view: the masks end at
    # the hips and cardboard depth stands them metres too far; a person box (here the
    # rendered person's bounding box) gives the feet back
    calib = _calibration()
    images, masks, _ = _frame(calib)
    boxes = []
    for cam in calib.cameras:
        rows, cols = np.nonzero(masks[cam.name])
        top, bottom = rows.min(), rows.max()
        cut = int(bottom - 0.4 * (bottom - top))
        images[cam.name][cut:][masks[cam.name][cut:] > 0] = 90
        boxes.append(np.array([[cols.min(), top, cols.max() + 1, bottom + 1]], np.float32))
    bgs = {n: np.full((H, W, 3), 90, np.uint8) for n in calib.names}
    err = {}
    for mode in ("off", "on", "auto"):
        cfg = DetectorConfig.from_dict({"fusion": {"stride": 1}, "box_feet": {"mode": mode},
                                        "noisy": {"mode": "off"}})
        fake = _FixedBoxes(boxes)
        det = Detector(calib, cfg, segmenter=BackgroundSegmenter(cfg.segmentation).fit(bgs),
                       depth=CardboardDepth(cfg.depth), person_boxes=fake)  # type: ignore[arg-type]
        res = det.detect(images)
        assert det.box_feet_on == (mode == "on")
        assert fake.calls == (len(calib.cameras) if mode == "on" else 0)
        d = min(res.detections, key=lambda d: np.hypot(d.x - 2.0, d.y - 3.0), default=None)
        err[mode] = np.inf if d is None else float(np.hypot(d.x - 2.0, d.y - 3.0))
    assert err["on"] < 0.35 < err["off"]
    assert err["auto"] == err["off"]       # clean footage: auto leaves the masks' feet


def test_a_person_box_vouches_for_a_person_only_one_view_sees() -> None:
    # C2 does not see the person (painted over); C1's points alone make a cluster below
    # the one-view confidence (0.9 here), which a person box holding C1's mask lowers to
    # box_feet.boxed_confidence; a box elsewhere, or none, does not
    calib = _calibration()
    images, masks, _ = _frame(calib)
    images["C2"][:] = 90
    rows, cols = np.nonzero(masks["C1"])
    on_person = np.array([[cols.min(), rows.min(), cols.max() + 1, rows.max() + 1]], np.float32)
    elsewhere = on_person + np.array([[40, 0, 40, 0]], np.float32)
    bgs = {n: np.full((H, W, 3), 90, np.uint8) for n in calib.names}
    found = {}
    for name, c1_boxes, boxed_conf in (("box", on_person, 0.1), ("box elsewhere", elsewhere, 0.1),
                                       ("no box", np.zeros((0, 4), np.float32), 0.1),
                                       ("box, same bar", on_person, 0.9)):
        cfg = DetectorConfig.from_dict({
            "fusion": {"stride": 1, "max_rejections": 1}, "noisy": {"mode": "off"},
            "clustering": {"min_confidence": 0.9},
            "box_feet": {"mode": "on", "boxed_confidence": boxed_conf}})
        det = Detector(calib, cfg, segmenter=BackgroundSegmenter(cfg.segmentation).fit(bgs),
                       depth=CardboardDepth(cfg.depth),
                       person_boxes=_FixedBoxes([c1_boxes, np.zeros((0, 4), np.float32)]))  # type: ignore[arg-type]
        res = det.detect(images)
        assert res.feet["C1"].boxed == (frozenset({1}) if c1_boxes is on_person else frozenset())
        found[name] = [(round(d.x, 1), round(d.y, 1), d.views) for d in res.detections]
    assert len(found["box"]) == 1 and found["box"][0][2] == ["C1"]
    assert np.hypot(found["box"][0][0] - 2.0, found["box"][0][1] - 3.0) < 0.5
    assert found["box elsewhere"] == found["no box"] == found["box, same bar"] == []


class _Boxes:
    """A stand-in for the detector's per-frame person boxes."""

    def __init__(self, boxes: dict[str, np.ndarray]) -> None:
        self.boxes = boxes

    def available(self) -> bool:
        return True

    def get(self, name: str) -> np.ndarray:
        return self.boxes[name]


def test_foreground_on_unseen_pixels_counts_only_inside_person_boxes() -> None:
    from dchm.pipeline import _narrowed, _with_unseen

    calib = _calibration()
    seg = BackgroundSegmenter()
    det = Detector(calib, segmenter=seg, depth=OracleDepth())
    cams = det.cameras
    hole = np.zeros((cams[0].height, cams[0].width), bool)
    hole[10:40, 10:40] = True
    for cam in cams:
        img = np.full((cam.height, cam.width, 3), 90, np.uint8)
        seg.seed(cam.name, img, hole if cam.name == "C1" else None)
        seg.note_box_coverage(cam.name, 1.0)
    labels = []
    for cam in cams:
        lab = np.zeros((cam.height, cam.width), np.int32)
        lab[10:40, 10:40] = 1            # a remnant of the seed's fill on C1
        lab[10:40, 50:60] = 2            # a person beside it, away from the fill
        labels.append(lab)
    boxes = _Boxes({c.name: np.zeros((0, 4), np.float32) for c in cams})
    out, gone = det._unseen_in_boxes(labels, boxes)  # type: ignore[arg-type]
    assert not (out[0] == 1).any() and (out[0] == 2).sum() == 300
    assert np.array_equal(out[1], labels[1]) and gone[1] is None
    back = _with_unseen(out, gone)
    assert np.array_equal(back[0] > 0, labels[0] > 0) and np.array_equal(back[1], labels[1])
    # a person box over the fill keeps what is inside its middle (bg_unseen_box_width)
    boxes.boxes["C1"] = np.array([[10, 10, 30, 40]], np.float32)
    out, _ = det._unseen_in_boxes(labels, boxes)  # type: ignore[arg-type]
    cols = np.nonzero((out[0] == 1).any(axis=0))[0]
    assert cols.min() == 12 and cols.max() == 27    # 20 px wide -> 16 px, centred on 20
    assert np.array_equal(_narrowed(np.array([[10, 0, 30, 5]]), 0.5), [[15, 0, 25, 5]])
    with pytest.raises(ConfigError, match="bg_unseen_box_width"):
        DetectorConfig.from_dict({"segmentation": {"bg_unseen_box_width": 0}})


def test_ghosts_are_left_out_of_the_frame_sets_own_detections(tmp_path: Path) -> None:
    """A cold start with people in view: where they stood in the seed frame becomes a ghost
    once they walk on. Left out before detection, it gives no detection on empty floor;
    learned only after detection (the rule off), it does, once."""
    import shutil

    from dchm.datasets import Dataset
    from dchm.simulation import cold_start_tiny_config, write_scene

    root = tmp_path / "site"
    write_scene(root, cold_start_tiny_config(frames=3))
    shutil.rmtree(root / "background")
    ds = Dataset.open(root)

    def far_from_everyone(on: bool) -> int:
        det = Detector(ds.calibration, DetectorConfig.from_dict(
            {"segmentation": {"bg_ghost_before_detection": on}}))
        n = 0
        for f in ds.frames:
            res = det.detect(ds.load_frame(f).images)
            gt = ds.ground_truth(f).positions
            n += sum(int(np.min(np.linalg.norm(gt - [d.x, d.y], axis=1)) > 0.5)
                     for d in res.detections)
        return n

    assert far_from_everyone(True) < far_from_everyone(False)
