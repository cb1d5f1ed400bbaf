"""Segmentation: background model (shadows, dark clothing, gain), YOLO-seg decode, given masks."""

from __future__ import annotations

import numpy as np
import pytest

from dchm.config import ConfigError, SegmentationConfig
from dchm.segmentation import (
    BackgroundSegmenter,
    GivenSegmenter,
    SegmentationError,
    YoloSegDecoder,
    components,
    consensus_background,
    letterbox,
    make_segmenter,
    nms,
)

H, W = 90, 160  # H != W on purpose


def _background() -> np.ndarray:
    """A textured grey-beige ground with a colour gradient (no flat chroma)."""
    yy, xx = np.mgrid[0:H, 0:W]
    bg = np.stack([120 + 30 * np.sin(xx / 9.0), 110 + 20 * np.cos(yy / 7.0),
                   90 + 0.2 * xx], axis=2)
    return np.clip(bg, 0, 255).astype(np.uint8)


def test_shadow_suppressed_dark_person_kept() -> None:
    bg = _background()
    img = bg.copy()
    # cast shadow: same chromaticity, 60 % brightness, rows 60..80, cols 10..60
    img[60:80, 10:60] = (bg[60:80, 10:60].astype(np.float32) * 0.6).astype(np.uint8)
    # dark-clothed person (near black, grey chroma) rows 20..70, cols 100..115
    img[20:70, 100:115] = 18
    seg = BackgroundSegmenter().fit({"C1": bg})
    lab = seg.segment(img, "C1")
    assert lab.dtype == np.int32 and lab.shape == (H, W)
    person = lab[20:70, 100:115] > 0
    shadow = lab[62:78, 12:58] > 0
    assert person.mean() > 0.95
    assert shadow.mean() < 0.02
    assert len(np.unique(lab[lab > 0])) == 1


def test_coloured_person_in_shadow_band_brightness_is_kept() -> None:
    bg = _background()
    img = bg.copy()
    # darker but a different hue (red shirt): chromaticity distortion is large
    img[30:60, 40:50] = (150, 20, 20)
    lab = BackgroundSegmenter().fit({"C1": bg}).segment(img, "C1")
    assert (lab[30:60, 40:50] > 0).mean() > 0.95


def test_gain_correction_removes_exposure_shift() -> None:
    bg = _background()
    img = np.clip(bg.astype(np.float32) * 1.25, 0, 255).astype(np.uint8)
    img[10:40, 20:30] = (30, 140, 40)
    on = BackgroundSegmenter().fit({"C1": bg}).segment(img, "C1")
    off = BackgroundSegmenter(SegmentationConfig(gain_correction=False, shadow_high=0.9,
                                                 noise_k=0.0)  # the noise floor alone hides it
                              ).fit({"C1": bg}).segment(img, "C1")
    outside = np.ones((H, W), bool)
    outside[8:42, 18:32] = False
    assert (on[outside] > 0).mean() < 0.01
    assert (off[outside] > 0).mean() > 0.5
    assert (on[10:40, 20:30] > 0).mean() > 0.9


def test_min_area_and_components() -> None:
    fg = np.zeros((H, W), bool)
    fg[5:8, 5:8] = True        # 9 px
    fg[20:40, 50:60] = True    # 200 px
    fg[20:40, 80:90] = True
    lab = components(fg, min_area_px=20)
    assert sorted(np.unique(lab).tolist()) == [0, 1, 2]
    assert lab[6, 6] == 0 and lab[30, 55] != lab[30, 85]


def _crowded_footage(T: int = 10, seed: int = 0, textured: bool = True
                     ) -> tuple[np.ndarray, np.ndarray]:
    """(T, H, W, 3) frames of the background with people over the middle patch in 7 of
    every 10 frames (random colours per pixel, or one colour per frame), and the
    background."""
    bg = _background()
    rng = np.random.default_rng(seed)
    frames = np.repeat(bg[None], T, axis=0)
    patch = (slice(20, 70), slice(40, 120))
    for t in range(T):
        if t % 10 < 7:      # the floor is seen in only 3 frames of 10 there
            frames[t][patch] = rng.integers(0, 256, (50, 80, 3) if textured else 3)
    return frames, bg


def test_consensus_background_needs_the_floor_only_most_often_not_mostly() -> None:
    frames, bg = _crowded_footage()
    got = consensus_background(frames, 15.0)
    assert got.shape == (H, W, 3) and got.dtype == np.uint8
    err = np.abs(got.astype(int) - bg.astype(int)).max(axis=2)
    # exact but where two people's random colours happened to agree as well
    assert (err == 0).mean() > 0.99 and np.percentile(err, 99.5) <= 15
    # the per-pixel median blends the people in (the reason for the consensus)
    med = np.median(frames, axis=0).astype(np.uint8)
    err = np.abs(med.astype(int) - bg.astype(int)).sum(axis=2)
    assert (err[20:70, 40:120] > 15).mean() > 0.5


def test_consensus_background_works_at_a_smaller_size_and_scales_back() -> None:
    frames, bg = _crowded_footage(textured=False)
    noisy = np.clip(frames.astype(int) + np.random.default_rng(1).integers(
        -3, 4, frames.shape), 0, 255).astype(np.uint8)
    got = consensus_background(noisy, 15.0, work_side=80, max_candidates=4)
    assert got.shape == (H, W, 3)
    err = np.abs(got.astype(int) - bg.astype(int)).max(axis=2)
    assert np.percentile(err, 90) <= 6          # the agreeing samples' mean, scaled back
    with pytest.raises(SegmentationError, match="stack"):
        consensus_background(frames[0], 15.0)
    two = consensus_background(frames[:2], 15.0)  # too few to vote: the median
    np.testing.assert_array_equal(two, np.median(frames[:2], axis=0).astype(np.uint8))


def test_seed_settings_are_checked() -> None:
    with pytest.raises(ConfigError, match="bg_seed_candidates"):
        SegmentationConfig(bg_seed_candidates=0)
    with pytest.raises(ConfigError, match="bg_seed_tolerance"):
        SegmentationConfig(bg_seed_tolerance=0.0)


def test_fit_with_a_stack_takes_the_consensus() -> None:
    frames, bg = _crowded_footage(textured=False)
    seg = BackgroundSegmenter().fit({"C1": frames})
    np.testing.assert_array_equal(seg.background("C1", H, W), bg.astype(np.float32))


def test_fit_with_a_stack_uses_the_median() -> None:
    bg = _background()
    frames = np.stack([bg, bg, bg.copy()])
    frames[2, 10:30, 10:30] = 0  # a passer-by in one of three frames
    seg = BackgroundSegmenter().fit({"C1": frames})
    np.testing.assert_array_equal(seg.background("C1", H, W), bg.astype(np.float32))


def test_online_running_median_learns_the_background() -> None:
    bg = _background()
    cfg = SegmentationConfig(bg_history=5, bg_update_every=1)
    seg = BackgroundSegmenter(cfg)
    rng = np.random.default_rng(0)
    for _ in range(5):
        f = bg.copy()
        c = int(rng.integers(0, W - 12))
        f[20:60, c:c + 10] = (200, 30, 200)  # a person at a new place every frame
        seg.segment(f, "C1")
    f = bg.copy()
    f[20:60, 70:80] = (200, 30, 200)
    lab = seg.segment(f, "C1")
    assert (lab[20:60, 70:80] > 0).mean() > 0.9
    assert (lab[:, :60] > 0).mean() < 0.01


def test_background_resized_to_the_frame() -> None:
    bg = _background()
    seg = BackgroundSegmenter().fit({"C1": bg})
    assert seg.background("C1", 45, 80).shape == (45, 80, 3)


def test_missing_background_and_bad_image() -> None:
    seg = BackgroundSegmenter().fit({"C1": _background()})
    with pytest.raises(SegmentationError, match="uint8"):
        seg.segment(np.zeros((H, W), np.uint8), "C1")
    with pytest.raises(SegmentationError, match="C2"):
        seg.background("C2", H, W)


def test_config_validation_names_the_field() -> None:
    with pytest.raises(ConfigError, match="shadow_low"):
        SegmentationConfig(shadow_low=0.99, shadow_high=0.9)
    with pytest.raises(ConfigError, match="onnx_model"):
        SegmentationConfig(kind="onnx")


def test_given_segmenter_resizes_nearest() -> None:
    m = np.zeros((H, W), np.int32)
    m[10:20, 30:50] = 7
    g = GivenSegmenter({"C1": m})
    out = g.segment(np.zeros((H // 2, W // 2, 3), np.uint8), "C1")
    assert out.shape == (H // 2, W // 2)
    assert set(np.unique(out).tolist()) == {0, 7}
    with pytest.raises(SegmentationError, match="C2"):
        g.segment(np.zeros((H, W, 3), np.uint8), "C2")
    assert isinstance(make_segmenter(SegmentationConfig(kind="given")), GivenSegmenter)


# -- YOLO-seg -----------------------------------------------------------------------------
def test_nms_suppresses_overlaps() -> None:
    boxes = np.array([[0, 0, 10, 10], [1, 1, 11, 11], [20, 20, 30, 30]], float)
    keep = nms(boxes, np.array([0.9, 0.8, 0.7]), 0.5)
    assert keep.tolist() == [0, 2]


def test_letterbox_geometry() -> None:
    img = np.zeros((H, W, 3), np.uint8)
    blob, lb = letterbox(img, (64, 64))
    assert blob.shape == (1, 3, 64, 64)
    assert lb.scale == pytest.approx(64 / 160)
    assert lb.pad_x == 0 and lb.pad_y == pytest.approx(14.0)   # (64 - 36) / 2


def _yolo_outputs(nc: int = 3, nm: int = 2, size: int = 64, mh: int = 16):
    """Three anchors: a person (class 0), a duplicate of it (lower score), a car (class 1).

    Prototype 0 is +8 on the input's left half, prototype 1 is +8 everywhere."""
    A = 3
    out0 = np.zeros((1, 4 + nc + nm, A), np.float32)
    # person box: centre (20, 32), 16 x 24 in input pixels
    out0[0, 0:4, 0] = [20, 32, 16, 24]
    out0[0, 4, 0] = 0.9
    out0[0, 4 + nc:, 0] = [1.0, 0.0]   # coefficient on prototype 0
    out0[0, 0:4, 1] = [21, 32, 16, 24]
    out0[0, 4, 1] = 0.6
    out0[0, 4 + nc:, 1] = [1.0, 0.0]
    out0[0, 0:4, 2] = [48, 32, 16, 24]
    out0[0, 4 + 1, 2] = 0.95            # car
    out0[0, 4, 2] = 0.3
    out0[0, 4 + nc:, 2] = [0.0, 1.0]
    protos = np.full((1, nm, mh, mh), -8.0, np.float32)
    protos[0, 0, :, : mh // 2] = 8.0
    protos[0, 1] = 8.0
    return out0, protos


def test_yolo_decode_keeps_one_person_mask_inside_its_box() -> None:
    out0, protos = _yolo_outputs()
    img = np.zeros((32, 64, 3), np.uint8)       # letterboxed into 64 x 64: pad_y = 16
    _, lb = letterbox(img, (64, 64))
    lab = YoloSegDecoder(num_classes=3).decode(out0, protos, lb, (64, 64))
    assert lab.shape == (32, 64)
    assert set(np.unique(lab).tolist()) == {0, 1}
    ys, xs = np.nonzero(lab)
    # box x 12..28, y 20..44 in input -> image y 4..28 (pad 16, scale 1)
    assert xs.min() >= 11 and xs.max() <= 28
    assert ys.min() >= 3 and ys.max() <= 28
    assert (lab[8:24, 14:26] == 1).all()
    assert (lab[:, 40:] == 0).all()           # the car is not a person


def test_yolo_decode_shape_errors() -> None:
    out0, protos = _yolo_outputs()
    _, lb = letterbox(np.zeros((32, 64, 3), np.uint8), (64, 64))
    with pytest.raises(SegmentationError, match="rows"):
        YoloSegDecoder(num_classes=80).decode(out0, protos, lb, (64, 64))
    with pytest.raises(SegmentationError, match="expected"):
        YoloSegDecoder(num_classes=3).decode(out0[0], protos, lb, (64, 64))


def test_yolo_decode_nothing_above_threshold() -> None:
    out0, protos = _yolo_outputs()
    _, lb = letterbox(np.zeros((32, 64, 3), np.uint8), (64, 64))
    lab = YoloSegDecoder(num_classes=3, conf=0.95).decode(out0, protos, lb, (64, 64))
    assert not lab.any()


def test_onnx_segmenter_runs_a_yolo_seg_layout_model(tmp_path) -> None:
    """A constant two-output ONNX model in the YOLO-seg layout, run by onnxruntime."""
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper, numpy_helper

    from dchm.segmentation import OnnxSegmenter

    out0, protos = _yolo_outputs()
    x = helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, 64, 64])
    y0 = helper.make_tensor_value_info("output0", TensorProto.FLOAT, list(out0.shape))
    y1 = helper.make_tensor_value_info("output1", TensorProto.FLOAT, list(protos.shape))
    zero = helper.make_tensor("z", TensorProto.FLOAT, [], [0.0])
    nodes = [
        # output = constant + 0 * mean(input), so the input is used
        helper.make_node("ReduceMean", ["images"], ["m"], keepdims=0),
        helper.make_node("Mul", ["m", "z"], ["m0"]),
        helper.make_node("Constant", [], ["c0"], value=numpy_helper.from_array(out0)),
        helper.make_node("Constant", [], ["c1"], value=numpy_helper.from_array(protos)),
        helper.make_node("Add", ["c0", "m0"], ["output0"]),
        helper.make_node("Add", ["c1", "m0"], ["output1"]),
    ]
    graph = helper.make_graph(nodes, "yolo", [x], [y0, y1], initializer=[zero])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    model.ir_version = 8
    path = tmp_path / "seg.onnx"
    onnx.save(model, str(path))
    seg = OnnxSegmenter(path)
    assert seg.input_size == (64, 64) and seg.decoder.num_classes == 3
    lab = seg.segment(np.zeros((32, 64, 3), np.uint8), "C1")
    assert lab.shape == (32, 64) and set(np.unique(lab).tolist()) == {0, 1}
    assert (lab[8:24, 14:26] == 1).all()
    with pytest.raises(SegmentationError, match="not found"):
        OnnxSegmenter(tmp_path / "missing.onnx")


def test_mog2_online_background() -> None:
    bg = _background()
    seg = BackgroundSegmenter(SegmentationConfig(bg_method="mog2", bg_history=10))
    for _ in range(12):
        seg.segment(bg, "C1")
    f = bg.copy()
    f[20:60, 70:80] = (200, 30, 200)
    lab = seg.segment(f, "C1")
    assert (lab[20:60, 70:80] > 0).mean() > 0.9
    assert (lab[:, :60] > 0).mean() < 0.01


def test_window_follows_light_drift_but_not_a_person_standing_still() -> None:
    """Seeded with an empty frame, the window learns a brightening of half the scene, while
    a person who stands still the whole time, handed in as the frame's people (as the
    Detector does with its final masks), stays foreground (selective update)."""
    bg = _background()
    cfg = SegmentationConfig(bg_history=5, bg_sample_every=2, bg_update_every=2,
                             noise_k=0.0)
    seg = BackgroundSegmenter(cfg, auto_observe=False).fit({"C1": bg})
    lit = np.clip(bg.astype(int) + np.where(np.arange(W) < W // 2, 40, 0)[None, :, None],
                  0, 255).astype(np.uint8)      # the left half got brighter (sun)
    person = np.zeros((H, W), bool)
    person[20:60, 120:130] = True
    for _ in range(24):
        f = lit.copy()
        f[person] = (200, 30, 200)              # standing still at the same place
        lab = seg.segment(f, "C1")
        seg.observe(f, "C1", person)
    assert (lab[:, : W // 2 - 5] > 0).mean() < 0.01     # the light change was learned
    assert (lab[20:60, 120:130] > 0).mean() > 0.9       # the person was not


def test_what_stays_foreground_too_long_is_learned() -> None:
    """On its own the segmenter keeps its own foreground out of the samples, but not for
    more than ``bg_max_masked`` samples in a row."""
    bg = _background()
    cfg = SegmentationConfig(bg_history=5, bg_sample_every=1, bg_update_every=1,
                             bg_max_masked=6, noise_k=0.0)
    seg = BackgroundSegmenter(cfg).fit({"C1": bg})
    changed = bg.copy()
    changed[10:50, 10:60] = (30, 160, 40)       # a new poster on the wall
    first = seg.segment(changed, "C1")
    for _ in range(6):
        assert (seg.segment(changed, "C1")[10:50, 10:60] > 0).mean() > 0.9
    for _ in range(6):
        last = seg.segment(changed, "C1")
    assert (first[10:50, 10:60] > 0).mean() > 0.9 and not (last > 0).any()


def test_frozen_background_does_not_learn() -> None:
    bg = _background()
    seg = BackgroundSegmenter(SegmentationConfig(bg_adapt=False, bg_history=3,
                                                 bg_sample_every=1, bg_update_every=1))
    seg.fit({"C1": bg})
    shifted = np.clip(bg.astype(int) + 60, 0, 255).astype(np.uint8)
    shifted[:, :, 0] = bg[:, :, 0]              # a colour change, not a gain
    for _ in range(10):
        seg.segment(shifted, "C1")
    np.testing.assert_array_equal(seg.background("C1", H, W), bg.astype(np.float32))
    assert not seg.learns("C1")


def test_noise_floor_raises_the_threshold_on_noisy_frames() -> None:
    bg = _background()
    rng = np.random.default_rng(1)
    noisy = np.clip(bg + rng.normal(0, 12, bg.shape), 0, 255).astype(np.uint8)
    fixed = BackgroundSegmenter(SegmentationConfig(noise_k=0.0, bg_adapt=False)).fit(
        {"C1": bg})
    adaptive = BackgroundSegmenter(SegmentationConfig(noise_k=2.5, bg_adapt=False)).fit(
        {"C1": bg})
    assert fixed.foreground(noisy, "C1").mean() > 0.2            # noise is "foreground"
    assert adaptive.foreground(noisy, "C1").mean() < 0.02
    person = noisy.copy()
    person[20:60, 70:80] = (200, 30, 200)
    assert adaptive.foreground(person, "C1")[20:60, 70:80].mean() > 0.9


def test_seeded_at_full_size_then_fed_smaller_frames_keeps_the_seed() -> None:
    """Empty frames at the camera's size seed a model that then sees processing-size
    frames: the seed is resized, not thrown away for a frame with people in it."""
    bg = _background()
    cfg = SegmentationConfig(bg_history=5, bg_sample_every=1, bg_update_every=1)
    seg = BackgroundSegmenter(cfg).fit({"C1": bg})
    import cv2
    small = cv2.resize(bg, (W // 2, H // 2), interpolation=cv2.INTER_AREA)
    f = small.copy()
    f[10:30, 30:35] = (200, 30, 200)
    for _ in range(3):
        lab = seg.segment(f, "C1")
    assert (lab[10:30, 30:35] > 0).mean() > 0.9
    assert seg.background("C1", H // 2, W // 2).shape == (H // 2, W // 2, 3)


def test_unseen_pixels_outside_every_person_box_once_the_boxes_are_trusted() -> None:
    bg = _background()
    first = bg.copy()
    first[20:60, 40:60] = (200, 30, 200)          # a person in the first frame
    hole = np.zeros((H, W), bool)
    hole[15:65, 35:65] = True                     # their person box: filled in, unseen
    seg = BackgroundSegmenter(SegmentationConfig(bg_box_trust=0.7, noise_smoothing=1.0))
    seg.seed("C1", first, hole)
    boxes = np.zeros((H, W), bool)
    boxes[15:65, 35:50] = True                    # this frame's box covers the left part
    assert seg.unseen_outside("C1", boxes) is None      # box recall not measured yet
    seg.note_box_coverage("C1", 0.6)
    assert seg.unseen_outside("C1", boxes) is None      # boxes not trusted
    seg.note_box_coverage("C1", 0.95)
    out = seg.unseen_outside("C1", boxes)
    assert out is not None and np.array_equal(out, hole & ~boxes)
    assert seg.unseen_outside("C1", hole) is None       # every unseen pixel in a box
    assert seg.unseen_outside("C1", np.zeros((H // 2, W // 2), bool)) is None  # other size
    off = BackgroundSegmenter(SegmentationConfig(bg_unseen_boxes=False))
    off.seed("C1", first, hole)
    off.note_box_coverage("C1", 1.0)
    assert off.unseen_outside("C1", boxes) is None
    fitted = BackgroundSegmenter().fit({"C1": bg})
    fitted.note_box_coverage("C1", 1.0)
    assert fitted.unseen_outside("C1", boxes) is None
    with pytest.raises(ConfigError, match="bg_unseen_boxes"):
        SegmentationConfig(bg_unseen_boxes=1)  # type: ignore[arg-type]


def _persistent_on_unseen(box_cover: float, frames: int = 24) -> float:
    """A green patch stays in view, as foreground, on pixels never seen as background (the
    first frame's filled-in person box) for ``frames`` frame sets. Returns how far (mean RGB
    distance) the model is from the green patch there."""
    bg = _background()
    first = bg.copy()
    first[20:60, 40:60] = (200, 30, 200)
    hole = np.zeros((H, W), bool)
    hole[15:65, 35:65] = True
    seg = BackgroundSegmenter(SegmentationConfig(bg_box_trust=0.7, noise_smoothing=1.0))
    seg.seed("C1", first, hole)
    seg.note_box_coverage("C1", box_cover)
    frame = bg.copy()
    frame[25:55, 42:58] = (40, 200, 40)
    labels = np.zeros((H, W), np.int32)
    labels[25:55, 42:58] = 1
    for _ in range(frames):
        seg.observe(frame, "C1", labels)
    model = seg.background("C1", H, W)[25:55, 42:58].astype(np.float64)
    return float(np.abs(model - (40, 200, 40)).sum(axis=2).mean())


def test_foreground_staying_on_never_seen_pixels_is_learned_sooner_without_trusted_boxes(
) -> None:
    cfg = SegmentationConfig()
    assert cfg.bg_unseen_max_masked < cfg.bg_max_masked
    assert _persistent_on_unseen(box_cover=0.2) < 10.0     # boxes not trusted: learned
    assert _persistent_on_unseen(box_cover=0.95) > 100.0   # trusted: bg_max_masked only
    with pytest.raises(ConfigError, match="bg_unseen_max_masked"):
        SegmentationConfig(bg_unseen_max_masked=-1)


def _walker_left(vote_frames: int, frames: int = 5, box_cover: float = 0.0) -> float:
    """Someone the seed boxes missed stands in the first frame (so the model starts with
    them), then leaves: the frames show the floor there, and the foreground still holds
    their ghost (no person box anywhere: ``people`` is an empty box mask). Returns how far
    (mean RGB distance) the model is from the floor there after ``frames`` frame sets."""
    bg = _background()
    first = bg.copy()
    first[20:60, 40:60] = (200, 30, 200)
    seg = BackgroundSegmenter(SegmentationConfig(bg_vote_frames=vote_frames,
                                                 bg_ghost_min_edge=0.0, noise_smoothing=1.0))
    seg.seed("C1", first)                          # nobody boxed: nothing filled in
    seg.note_box_coverage("C1", box_cover)
    ghost = np.zeros((H, W), np.int32)
    ghost[20:60, 40:60] = 1
    for _ in range(frames):
        seg.observe(bg, "C1", ghost, people=np.zeros((H, W), bool))
    model = seg.background("C1", H, W)[20:60, 40:60].astype(np.float64)
    return float(np.abs(model - bg[20:60, 40:60]).sum(axis=2).mean())


def test_the_first_frames_vote_out_the_people_the_seed_boxes_missed() -> None:
    # floor seen only in the first frame is not trusted yet: in a view's first
    # bg_vote_frames frames only person boxes keep people out there, so the median over
    # those samples replaces the departed person with the floor
    assert SegmentationConfig().bg_vote_frames > 0
    assert _walker_left(vote_frames=6) < 10.0
    # off, the ghost's foreground kept the floor out of every sample: the person stays
    assert _walker_left(vote_frames=0) > 100.0
    # where the boxes are trusted they alone keep people out anyway (bg_box_trust)
    assert _walker_left(vote_frames=0, box_cover=1.0) < 10.0
    with pytest.raises(ConfigError, match="bg_vote_frames"):
        SegmentationConfig(bg_vote_frames=-1)


def test_after_the_first_frames_foreground_on_untrusted_floor_is_kept_out_again() -> None:
    # someone who stops on floor that is not yet trusted after the first frames is not
    # learned: the foreground keeps them out again (within the window they would be)
    bg = _background()
    person = bg.copy()
    person[20:60, 40:60] = (40, 200, 40)
    fg = np.zeros((H, W), np.int32)
    fg[20:60, 40:60] = 1
    boxed = fg > 0

    def model_after(vote_frames: int) -> float:
        seg = BackgroundSegmenter(SegmentationConfig(bg_vote_frames=vote_frames,
                                                     bg_ghost_min_edge=0.0))
        seg.seed("C1", bg)
        for _ in range(3):          # a person box keeps them out: the floor stays untrusted
            seg.observe(person, "C1", fg, people=boxed)
        for _ in range(4):          # then the boxes lose them
            seg.observe(person, "C1", fg, people=np.zeros((H, W), bool))
        model = seg.background("C1", H, W)[20:60, 40:60].astype(np.float64)
        return float(np.abs(model - bg[20:60, 40:60]).sum(axis=2).mean())

    assert model_after(vote_frames=3) < 10.0       # still the floor
    assert model_after(vote_frames=10) > 100.0     # inside the window: learned


# -- ghosts: floor the model still holds a departed person on -------------------------------
def _floor(h: int = 60, w: int = 80) -> np.ndarray:
    """(h, w, 3) uint8: a smooth floor, no edges."""
    ramp = np.linspace(90, 130, w, dtype=np.float32)[None, :, None]
    return np.broadcast_to(ramp, (h, w, 3)).astype(np.uint8).copy()


def _with_person(img: np.ndarray, x: int) -> np.ndarray:
    out = img.copy()
    out[15:50, x:x + 10] = (30, 40, 160)
    return out


def test_a_departed_person_is_a_ghost_and_an_arriving_one_is_not() -> None:
    seg = BackgroundSegmenter(SegmentationConfig(bg_seed_boxes=False))
    floor = _floor()
    seg.seed("C", _with_person(floor, 20))          # the seed frame holds a person at x=20
    # the person walked off to x=55: a ghost where they stood, a person where they are
    frame = _with_person(floor, 55)
    fg = seg.foreground(frame, "C", learn=False)
    labels = components(fg)
    at_seed, at_new = int(labels[30, 25]), int(labels[30, 60])
    assert at_seed > 0 and at_new > 0 and at_seed != at_new
    ghosts = seg.ghosts(frame, "C", labels)
    assert at_seed in ghosts.tolist()
    assert at_new not in ghosts.tolist()


def test_ghosts_are_none_on_fitted_cameras_or_with_the_edge_test_off() -> None:
    floor = _floor()
    frame = _with_person(floor, 55)
    labels = np.zeros(floor.shape[:2], np.int32)
    labels[15:50, 20:30] = 1
    fitted = BackgroundSegmenter(SegmentationConfig())
    fitted.fit({"C": _with_person(floor, 20)})
    assert fitted.ghosts(frame, "C", labels).size == 0
    off = BackgroundSegmenter(SegmentationConfig(bg_seed_boxes=False, bg_ghost_min_edge=0.0))
    off.seed("C", _with_person(floor, 20))
    assert off.ghosts(frame, "C", labels).size == 0
