"""Per-person depth selection by cross-view agreement (dchm.consistency) and its place in
the Detector."""

from __future__ import annotations

import numpy as np
import pytest
from test_fusion import BOX, look_at, render_box, two_cameras

from dchm.calibration import Calibration, Camera, GroundArea
from dchm.config import ConfigError, DepthConfig, DetectorConfig
from dchm.consistency import instance_agreement, nearer_cut_masks, select_consistent_depth
from dchm.depth import CardboardDepth, OracleDepth
from dchm.pipeline import Detector
from dchm.segmentation import GivenSegmenter


def three_cameras():
    return [*two_cameras(), look_at("C3", (8.0, 3.5, 2.5), (2.0, 3.0, 0.9))]


def _scene(cams):
    labs, deps = zip(*(render_box(c, *BOX) for c in cams), strict=True)
    return [lab * 3 for lab in labs], list(deps)


def test_agreement_is_high_at_the_true_depth_and_falls_when_pushed_back() -> None:
    cams = three_cameras()
    labs, deps = _scene(cams)
    true = instance_agreement(labs[0], deps[0], 0, cams, labs)
    pushed = instance_agreement(labs[0], deps[0] * 1.4, 0, cams, labs)
    assert set(true) == {3}
    assert true[3] > 0.9
    assert pushed[3] < true[3] - 0.3


def test_agreement_is_nan_where_no_other_view_sees_the_mask() -> None:
    cams = three_cameras()
    labs, deps = _scene(cams)
    # a camera looking away from the person: it never sees the points
    away = look_at("C9", (2.0, 10.0, 2.5), (2.0, 20.0, 0.9))
    a = instance_agreement(labs[0], deps[0], 0, [cams[0], away],
                           [labs[0], np.zeros_like(labs[0])])
    assert np.isnan(a[3])
    assert instance_agreement(np.zeros_like(labs[0]), deps[0], 0, cams, labs) == {}


def test_gate_switches_only_the_misplaced_view() -> None:
    cams = three_cameras()
    labs, deps = _scene(cams)
    net = [d.copy() for d in deps]
    net[1] = net[1] * 1.4            # the network pushes the person back in view C2
    out, st = select_consistent_depth(labs, net, deps, cams, margin=0.1)
    assert st.instances == 3 and st.switched == 1
    np.testing.assert_array_equal(out[1], deps[1])        # C2 took the alternative
    np.testing.assert_array_equal(out[0], net[0])         # the others kept the network
    np.testing.assert_array_equal(out[2], net[2])


def test_gate_keeps_the_network_where_the_alternative_is_worse() -> None:
    cams = three_cameras()
    labs, deps = _scene(cams)
    wrong = [d * 0.6 for d in deps]  # the alternative (cardboard) is wrong everywhere
    out, st = select_consistent_depth(labs, deps, wrong, cams, margin=0.1)
    assert st.switched == 0
    for o, d in zip(out, deps, strict=True):
        np.testing.assert_array_equal(o, d)


def test_margin_bounds_and_validation() -> None:
    cams = three_cameras()
    labs, deps = _scene(cams)
    net = [d * 1.4 for d in deps]
    _, st = select_consistent_depth(labs, net, deps, cams, margin=1.0)
    assert st.switched == 0                       # nothing beats the network by more than 1
    _, st = select_consistent_depth(labs, net, deps, cams, margin=0.0)
    assert st.switched == 3
    with pytest.raises(ValueError, match="margin"):
        select_consistent_depth(labs, net, deps, cams, margin=1.5)
    with pytest.raises(ConfigError, match="gate_margin"):
        DepthConfig(gate_margin=-0.1)


class _PushBack:
    """A depth 'network' that is right except in one view, where it is 40 % too far."""

    def __init__(self, depths, bad: str) -> None:
        self.oracle = OracleDepth(depths)
        self.bad = bad

    def estimate(self, image, cam, *, ground_depth, mask=None):  # type: ignore[no-untyped-def]
        d = self.oracle.estimate(image, cam, ground_depth=ground_depth, mask=mask)
        return d * 1.4 if cam.name == self.bad else d


def test_detector_gates_a_network_but_never_cardboard_or_oracle_depth() -> None:
    cams = three_cameras()
    calib = Calibration(tuple(cams), GroundArea((-2.0, 6.0), (0.0, 6.0)))
    labs, deps = _scene(cams)
    images = {c.name: np.where(lab[..., None] > 0, 200, 90).astype(np.uint8).repeat(3, 2)
              for c, lab in zip(cams, labs, strict=True)}
    masks = {c.name: lab for c, lab in zip(cams, labs, strict=True)}
    depths = {c.name: d for c, d in zip(cams, deps, strict=True)}
    net = _PushBack(depths, "C2")
    on = Detector(calib, segmenter=GivenSegmenter(), depth=net)
    res = on.detect(images, masks=masks)
    assert on.gated and res.gate_switched == 1 and "gate" in res.timings_ms
    off = Detector(calib, DetectorConfig(depth=DepthConfig(consistency_gate=False)),
                   segmenter=GivenSegmenter(), depth=net)
    assert not off.gated and off.detect(images, masks=masks).gate_switched == 0
    assert not Detector(calib, depth=CardboardDepth()).gated
    assert not Detector(calib, depth=OracleDepth()).gated
    # depths handed in with the frame set replace the provider: nothing to gate
    assert on.detect(images, masks=masks, depths=depths).gate_switched == 0


def _cut_at_the_bottom(cams, labs, deps):
    """View C1 cropped just above the person's feet: the image's last row cuts the mask
    (cropping bottom rows keeps K, so the camera stays exact)."""
    rows = np.nonzero(labs[0].any(axis=1))[0]
    h = int(rows.max()) - 6
    c = cams[0]
    crop = Camera(c.name, c.width, h, c.K, c.dist, c.R, c.t)
    return [crop, *cams[1:]], [labs[0][:h], *labs[1:]], [deps[0][:h], *deps[1:]]


def test_a_mask_cut_by_the_bottom_edge_is_moved_nearer_where_the_views_agree() -> None:
    cams, labs, deps = _cut_at_the_bottom(*((c := three_cameras()), *_scene(c)))
    assert (labs[0][-1] > 0).sum() >= 3
    pushed = [d.copy() for d in deps]
    pushed[0] = pushed[0] * 1.25           # its board stood on the last row: too far
    pushed[1] = pushed[1] * 1.25           # C2 sees the feet: not cut, left alone
    out, moved = nearer_cut_masks(labs, pushed, cams, scales=(0.5, 0.6, 0.7, 0.8, 0.9),
                                  margin=0.05)
    assert moved == 1
    m = labs[0] > 0
    np.testing.assert_allclose(out[0][m], deps[0][m], rtol=1e-5)   # 1.25 x 0.8 = 1
    np.testing.assert_array_equal(out[1], pushed[1])
    np.testing.assert_array_equal(out[2], pushed[2])
    # at the right depth already, nothing nearer agrees better
    same, moved = nearer_cut_masks(labs, deps, cams, scales=(0.5, 0.7, 0.9), margin=0.05)
    assert moved == 0
    for o, d in zip(same, deps, strict=True):
        np.testing.assert_array_equal(o, d)
    # no scales, or a margin nothing can beat: unchanged
    for kw in ({"scales": (), "margin": 0.05}, {"scales": (0.8,), "margin": 1.0}):
        _, moved = nearer_cut_masks(labs, pushed, cams, **kw)
        assert moved == 0
    with pytest.raises(ValueError, match="margin"):
        nearer_cut_masks(labs, pushed, cams, scales=(0.7,), margin=-0.1)


def test_cut_scales_are_validated_and_read_from_json_lists() -> None:
    cfg = DetectorConfig.from_dict({"noisy": {"cut_scales": [0.6, 0.8]}})
    assert cfg.noisy.cut_scales == (0.6, 0.8)
    assert DetectorConfig.from_dict(cfg.to_dict()) == cfg
    for bad in ([0.0], ["0.5"], 0.5, [True]):
        with pytest.raises(ConfigError, match="cut_scales"):
            DetectorConfig.from_dict({"noisy": {"cut_scales": bad}})


def test_detector_moves_cut_masks_only_on_noisy_footage(monkeypatch: pytest.MonkeyPatch) -> None:
    import dchm.pipeline as pipeline

    cams, labs, deps = _cut_at_the_bottom(*((c := three_cameras()), *_scene(c)))
    calib = Calibration(tuple(cams), GroundArea((-2.0, 6.0), (0.0, 6.0)))
    images = {c.name: np.where(lab[..., None] > 0, 200, 90).astype(np.uint8).repeat(3, 2)
              for c, lab in zip(cams, labs, strict=True)}
    masks = {c.name: lab for c, lab in zip(cams, labs, strict=True)}
    net = _PushBack({c.name: d for c, d in zip(cams, deps, strict=True)}, "C1")
    moved: list[int] = []

    def spy(*args, **kwargs):  # type: ignore[no-untyped-def]
        out = nearer_cut_masks(*args, **kwargs)
        moved.append(out[1])
        return out

    monkeypatch.setattr(pipeline, "nearer_cut_masks", spy)
    for mode in ("on", "off"):
        # the gate off, so that C1 keeps the network's depth, 1.4 x too far
        cfg = DetectorConfig.from_dict({"noisy": {"mode": mode, "cut_scales": [0.5, 1 / 1.4]},
                                        "box_feet": {"mode": "off"},
                                        "depth": {"consistency_gate": False}})
        Detector(calib, cfg, segmenter=GivenSegmenter(), depth=net).detect(images, masks=masks)
    assert moved == [1]    # noisy: C1's mask (1.4 x too far) came nearer; clean: not run
