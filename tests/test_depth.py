"""Depth providers: cardboard, oracle, ONNX + model card, ground-median scale."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper

from dchm.calibration import Camera, GroundArea
from dchm.config import DepthConfig
from dchm.depth import (
    CardboardDepth,
    DepthError,
    OnnxDepth,
    OracleDepth,
    board_height,
    cardboard_boards,
    cardboard_depth,
    ground_median_scale,
    load_card,
    make_depth,
)
from dchm.geometry import ground_depth_map, pixel_grid, pixel_rays

H, W = 60, 80


def _ground() -> np.ndarray:
    """Ground depth growing towards the bottom rows (near), 0 on the top 10 rows (sky)."""
    rows = np.arange(H, dtype=np.float32)
    gd = np.where(rows >= 10, 100.0 / np.maximum(rows - 5.0, 1.0), 0.0).astype(np.float32)
    return np.repeat(gd[:, None], W, axis=1)


def test_cardboard_box_takes_the_foot_row_depth() -> None:
    gd = _ground()
    lab = np.zeros((H, W), np.int32)
    lab[20:41, 10:20] = 3           # feet on row 40
    lab[30:51, 50:55] = 5           # feet on row 50
    d = cardboard_depth(lab, gd, window=0)
    # the ground at the foot pixel's lower edge: mean of the foot row's and the next row's
    assert np.allclose(d[20:41, 10:20], (100.0 / 35.0 + 100.0 / 36.0) / 2)
    assert np.allclose(d[30:51, 50:55], (100.0 / 45.0 + 100.0 / 46.0) / 2)
    assert (d[lab == 0] == 0).all()
    off = cardboard_depth(lab, gd, window=0, offset=0.5)
    assert np.allclose(off[lab > 0], d[lab > 0] + 0.5)


def test_cardboard_window_gives_an_arm_the_feet_depth() -> None:
    gd = _ground()
    lab = np.zeros((H, W), np.int32)
    lab[20:41, 10:16] = 1           # body, feet on row 40
    lab[25:30, 16:18] = 1           # an arm: its lowest row is 29
    no_win = cardboard_depth(lab, gd, window=0)
    win = cardboard_depth(lab, gd, window=2)
    assert no_win[27, 17] == pytest.approx((100.0 / 24.0 + 100.0 / 25.0) / 2)
    assert win[27, 17] == pytest.approx((100.0 / 35.0 + 100.0 / 36.0) / 2)


def test_cardboard_fills_columns_without_ground_from_the_nearest() -> None:
    gd = _ground()
    gd[:, 30:33] = 0.0               # no calibrated ground under these columns
    lab = np.zeros((H, W), np.int32)
    lab[10:41, 28:36] = 1
    d = cardboard_depth(lab, gd, window=0)
    assert np.allclose(d[10:41, 28:36], (100.0 / 35.0 + 100.0 / 36.0) / 2)
    # a blob with no ground at all stays unknown
    lab2 = np.zeros((H, W), np.int32)
    lab2[0:8, 60:70] = 2
    assert not cardboard_depth(lab2, gd).any()


def _flat_person(cam: Camera, height: float) -> tuple[np.ndarray, np.ndarray]:
    """The rectangle x in [-0.3, 0.3], z in [0, height] m on the plane y = 2 m, seen by cam.

    Returns (labels (H, W) int32, 1 on the person; hit (H * W, 3) each pixel's ray hit on
    the plane, metres).
    """
    o, dirs = pixel_rays(pixel_grid(H, W), cam)
    s = (2.0 - o[1]) / dirs[:, 1]
    hit = o + dirs * s[:, None]
    on = (np.abs(hit[:, 0]) <= 0.3) & (hit[:, 2] >= 0) & (hit[:, 2] <= height)
    return on.reshape(H, W).astype(np.int32), hit


def test_cardboard_with_camera_is_a_vertical_board_through_the_foot() -> None:
    cam = _camera()
    gd = ground_depth_map(cam, GroundArea((-20, 20), (-5, 40)))
    lab, _ = _flat_person(cam, 1.7)
    assert lab.sum() > 50
    d = cardboard_depth(lab, gd, window=0, cam=cam, offset=0.0)
    r, c = np.nonzero(lab)
    pts = cam.backproject(np.stack([c, r], 1).astype(float), d[r, c])
    # every pixel lands on the plane y = 2 (to a pixel footprint), top and bottom alike
    assert np.abs(pts[:, 1] - 2.0).max() < 0.2
    top = r < r.min() + 3
    assert np.abs(np.median(pts[top, 1]) - np.median(pts[~top, 1])) < 0.05
    # the board without the camera is perpendicular to the (pitched) optical axis instead
    flat = cardboard_depth(lab, gd, window=0)
    pts_flat = cam.backproject(np.stack([c, r], 1).astype(float), flat[r, c])
    assert np.median(pts_flat[top, 1]) - np.median(pts_flat[~top, 1]) > 0.2
    off = cardboard_depth(lab, gd, window=0, cam=cam, offset=0.3)
    pts_off = cam.backproject(np.stack([c, r], 1).astype(float), off[r, c])
    np.testing.assert_allclose(pts_off[:, 1], pts[:, 1] + 0.3, atol=0.005)  # n ~ +y


def test_cardboard_boards_at_several_offsets_match_one_board_each() -> None:
    cam = _camera()
    gd = ground_depth_map(cam, GroundArea((-20, 20), (-5, 40)))
    lab, _ = _flat_person(cam, 1.7)
    lab = lab.astype(np.int32)
    lab[:, W // 2:] *= 2  # two labels, so that the feet are found per label
    for kw in ({"cam": cam, "half_width": 0.2}, {}):
        boards = cardboard_boards(lab, gd, 3, offsets=(0.0, 0.15, 0.4), **kw)
        assert len(boards) == 3
        for off, b in zip((0.0, 0.15, 0.4), boards, strict=True):
            np.testing.assert_array_equal(b, cardboard_depth(lab, gd, 3, offset=off, **kw))
        assert (boards[2][lab > 0] > boards[0][lab > 0]).all()
    empty = cardboard_boards(np.zeros((H, W), np.int32), gd, offsets=(0.0, 0.1))
    assert len(empty) == 2 and all(not e.any() for e in empty)


def test_board_height_is_the_height_of_the_pixel_on_its_board() -> None:
    cam = _camera()
    gd = ground_depth_map(cam, GroundArea((-20, 20), (-5, 40)))
    # a flat person 1.7 m tall on the plane y = 2: its top pixels stand ~1.7 m high, its
    # feet ~0 m; a second, taller "person" (2.6 m) merged above it reads above 2 m
    lab, hit = _flat_person(cam, 2.6)
    d = cardboard_depth(lab, gd, window=0, cam=cam, offset=0.0)
    h = board_height(d, cam)
    z = hit[:, 2].reshape(H, W)
    known = d > 0
    assert known.sum() > 50
    np.testing.assert_allclose(h[known], z[known], atol=0.15)
    assert h[~known].max() == 0.0
    assert h[known].max() > 2.3 and h[known].min() < 0.2


def test_cardboard_provider_checks_shapes() -> None:
    cam = _camera()
    p = CardboardDepth(DepthConfig(cardboard_window=0))
    with pytest.raises(DepthError, match="mask"):
        p.estimate(np.zeros((H, W, 3), np.uint8), cam, ground_depth=_ground(),
                   mask=np.zeros((H, W + 1), np.int32))


def test_ground_median_scale() -> None:
    gd = _ground()
    pred = np.where(gd > 0, gd / 4.0, 0.0)     # relative depth, 4x too small
    mask = np.zeros((H, W), np.int32)
    pred[30:40, 10:20] = 123.0                  # person pixels must not count
    mask[30:40, 10:20] = 1
    assert ground_median_scale(pred, gd, mask) == pytest.approx(4.0)
    assert ground_median_scale(pred, gd * 0, mask) is None


def test_oracle_resizes_nearest_and_needs_a_map() -> None:
    cam = _camera()
    gt = np.full((2 * H, 2 * W), 5.0, np.float32)
    gt[:, :W] = 7.0
    o = OracleDepth({"C1": gt})
    d = o.estimate(np.zeros((H, W, 3), np.uint8), cam, ground_depth=_ground(),
                   mask=np.zeros((H, W), np.int32))
    assert d.shape == (H, W) and d[0, 0] == 7.0 and d[0, -1] == 5.0
    with pytest.raises(DepthError, match="oracle"):
        OracleDepth().estimate(np.zeros((H, W, 3), np.uint8), cam, ground_depth=_ground(),
                               mask=np.zeros((H, W), np.int32))
    assert isinstance(make_depth(DepthConfig(kind="oracle")), OracleDepth)


# -- ONNX --------------------------------------------------------------------------------
def _camera() -> Camera:
    """A camera 3 m up at y = -5 looking along +y, tilted down; fx != fy."""
    pitch = np.deg2rad(20.0)
    fwd = np.array([0.0, np.cos(pitch), -np.sin(pitch)])
    right = np.array([1.0, 0.0, 0.0])
    down = np.cross(fwd, right)
    R = np.stack([right, down, fwd])
    c = np.array([0.0, -5.0, 3.0])
    K = [[70.0, 0, 39.5], [0, 65.0, 29.5], [0, 0, 1]]
    return Camera("C1", W, H, K, np.zeros(5), R, -R @ c)


def _write_model(tmp: Path, *, channel: int, mul: float, output: str, depth_scale: float,
                 extra: list[str]) -> Path:
    """A one-node ONNX model: depth = input[:, channel] * mul, at input size 30 x 40."""
    C = 3 + len(extra)
    x = helper.make_tensor_value_info("input", TensorProto.FLOAT, [1, C, 30, 40])
    y = helper.make_tensor_value_info("depth", TensorProto.FLOAT, [1, 1, 30, 40])
    starts = helper.make_tensor("s", TensorProto.INT64, [1], [channel])
    ends = helper.make_tensor("e", TensorProto.INT64, [1], [channel + 1])
    axes = helper.make_tensor("a", TensorProto.INT64, [1], [1])
    k = helper.make_tensor("k", TensorProto.FLOAT, [], [mul])
    nodes = [helper.make_node("Slice", ["input", "s", "e", "a"], ["sl"]),
             helper.make_node("Mul", ["sl", "k"], ["depth"])]
    graph = helper.make_graph(nodes, "g", [x], [y], initializer=[starts, ends, axes, k])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    model.ir_version = 8
    path = tmp / "tiny.onnx"
    onnx.save(model, str(path))
    card = {"name": "tiny", "format_version": 1, "input_size": [30, 40],
            "mean": [0.5, 0.5, 0.5], "std": [0.25, 0.25, 0.25], "extra_channels": extra,
            "depth_scale": depth_scale, "output": output, "architecture": "slice",
            "parameters": 0, "training": {}, "metrics": {}}
    path.with_suffix(".json").write_text(json.dumps(card))
    return path


def test_onnx_metric_model_returns_ground_depth_channel(tmp_path: Path) -> None:
    cam = _camera()
    gd = ground_depth_map(cam, GroundArea((-20, 20), (-5, 40)))
    # output = ground_depth channel (= gd / depth_scale); metric -> * depth_scale = gd
    path = _write_model(tmp_path, channel=3, mul=1.0, output="metric", depth_scale=10.0,
                        extra=["ground_depth", "mask"])
    prov = OnnxDepth(path)
    img = np.zeros((H, W, 3), np.uint8)
    d = prov.estimate(img, cam, ground_depth=gd, mask=np.zeros((H, W), np.int32))
    assert d.shape == (H, W) and d.dtype == np.float32
    rows = slice(40, 55)   # ground rows, away from the horizon where resizing blurs
    np.testing.assert_allclose(d[rows], gd[rows], rtol=0.06)


def test_onnx_relative_model_gets_the_ground_median_scale(tmp_path: Path) -> None:
    cam = _camera()
    gd = ground_depth_map(cam, GroundArea((-20, 20), (-5, 40)))
    # output = the red channel of a white image: (1 - 0.5) / 0.25 = 2.0 everywhere;
    # relative -> scale = median(gd / 2), depth = median(gd) everywhere
    path = _write_model(tmp_path, channel=0, mul=1.0, output="relative", depth_scale=1.0,
                        extra=[])
    img = np.full((H, W, 3), 255, np.uint8)
    d = OnnxDepth(path).estimate(img, cam, ground_depth=gd, mask=np.zeros((H, W), np.int32))
    expect = float(np.median(gd[gd > 0]))
    np.testing.assert_allclose(d, expect, rtol=1e-4)


def test_onnx_input_channels_follow_the_card(tmp_path: Path) -> None:
    path = _write_model(tmp_path, channel=4, mul=1.0, output="metric", depth_scale=1.0,
                        extra=["ground_depth", "mask"])
    prov = OnnxDepth(path)
    img = np.zeros((H, W, 3), np.uint8)
    mask = np.zeros((H, W), np.int32)
    mask[:, : W // 2] = 4
    x = prov.prepare(img, np.full((H, W), 8.0, np.float32), mask)
    assert x.shape == (1, 5, 30, 40)
    np.testing.assert_allclose(x[0, 0], -2.0)       # (0 - 0.5) / 0.25
    np.testing.assert_allclose(x[0, 3], 8.0)        # ground depth / depth_scale
    assert x[0, 4, :, :20].min() == 1.0 and x[0, 4, :, 20:].max() == 0.0


def test_onnx_uses_a_cardboard_the_caller_already_has(tmp_path: Path) -> None:
    from dchm.depth import view_cardboard

    cam = _camera()
    gd = ground_depth_map(cam, GroundArea((-20, 20), (-5, 40)))
    # output = the cardboard channel: the network keeps the cardboard depth as it is
    path = _write_model(tmp_path, channel=5, mul=1.0, output="metric", depth_scale=10.0,
                        extra=["ground_depth", "mask", "cardboard"])
    prov = OnnxDepth(path)
    img = np.zeros((H, W, 3), np.uint8)
    mask = np.zeros((H, W), np.int32)
    mask[25:50, 30:40] = 1
    board = view_cardboard(mask, gd, cam, prov.config)
    assert (board[mask > 0] > 0).all()
    own = prov.estimate(img, cam, ground_depth=gd, mask=mask)
    given = prov.estimate(img, cam, ground_depth=gd, mask=mask, cardboard=board)
    np.testing.assert_array_equal(own, given)
    # the handed-in map is the one used: a board twice as far gives twice the depth
    far = prov.estimate(img, cam, ground_depth=gd, mask=mask, cardboard=2.0 * board)
    np.testing.assert_allclose(far[mask > 0], 2.0 * own[mask > 0], rtol=1e-5)
    with pytest.raises(DepthError, match="cardboard"):
        prov.estimate(img, cam, ground_depth=gd, mask=mask, cardboard=board[:-1])


def test_card_errors(tmp_path: Path) -> None:
    path = _write_model(tmp_path, channel=0, mul=1.0, output="metric", depth_scale=1.0,
                        extra=[])
    card = json.loads(path.with_suffix(".json").read_text())
    card["extra_channels"] = ["normals"]
    path.with_suffix(".json").write_text(json.dumps(card))
    with pytest.raises(DepthError, match="extra_channels"):
        load_card(path)
    del card["output"]
    path.with_suffix(".json").write_text(json.dumps(card))
    with pytest.raises(DepthError, match="output"):
        load_card(path)
    path.with_suffix(".json").unlink()
    with pytest.raises(DepthError, match="card not found"):
        OnnxDepth(path)


def test_refine_full_resolution_carries_the_ratio_onto_the_full_res_cardboard() -> None:
    from dchm.depth import refine_full_resolution

    # Low-res (2 x 4): the network says "20 % further" on the left person, nothing known
    # on the right half; full res (4 x 8).
    card_low = np.array([[5.0, 5.0, 0.0, 0.0], [5.0, 5.0, 0.0, 0.0]], np.float32)
    pred_low = np.array([[6.0, 6.0, 9.0, 9.0], [6.0, 6.0, 9.0, 9.0]], np.float32)
    card_full = np.zeros((4, 8), np.float32)
    card_full[:, :3] = np.array([4.0, 5.0, 6.0])  # finer detail than the low-res map
    out = refine_full_resolution(pred_low, card_low, card_full)
    assert out.shape == (4, 8)
    np.testing.assert_allclose(out[:, :3], card_full[:, :3] * 1.2, rtol=1e-5)
    # Without full-res cardboard: the upsampled network output.
    np.testing.assert_allclose(out[:, 6:], 9.0, rtol=1e-6)


def test_onnx_cardboard_channel_keeps_the_settings_the_card_records(tmp_path: Path) -> None:
    from dchm.depth import view_cardboard

    cam = _camera()
    gd = ground_depth_map(cam, GroundArea((-20, 20), (-5, 40)))
    path = _write_model(tmp_path, channel=5, mul=1.0, output="metric", depth_scale=1.0,
                        extra=["ground_depth", "mask", "cardboard"])
    mask = np.zeros((H, W), np.int32)
    mask[20:50, 30:40] = 1
    img = np.zeros((H, W, 3), np.uint8)
    cfg = DepthConfig(cardboard_offset=0.0, full_res_refine=False)
    plain = OnnxDepth(path, cfg)              # no "cardboard" field: the detector's settings
    assert plain.config.cardboard_offset == 0.0
    card = json.loads(path.with_suffix(".json").read_text())
    card["cardboard"] = {"window": 3, "half_width": 0.25, "offset": 0.5}
    path.with_suffix(".json").write_text(json.dumps(card))
    trained = OnnxDepth(path, cfg)
    assert trained.config.cardboard_offset == 0.5 and trained.config.cardboard_window == 3
    # the network's cardboard input is the card's board, 0.5 m farther than the detector's
    near = view_cardboard(mask, gd, cam, cfg)
    far = view_cardboard(mask, gd, cam, trained.config)
    on = (near > 0) & (far > 0)
    assert on.any() and np.all(far[on] > near[on])
    x_plain = plain.prepare(img, gd, mask, cam)[0, 5]
    x_trained = trained.prepare(img, gd, mask, cam)[0, 5]
    assert x_trained.max() > x_plain.max()
    card["cardboard"] = {"offset": "far"}
    path.with_suffix(".json").write_text(json.dumps(card))
    with pytest.raises(DepthError, match="cardboard"):
        OnnxDepth(path, cfg)
