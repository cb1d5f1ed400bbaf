"""Depth network, its input builder, the loss and fine-tuning."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from training.config import FinetuneConfig, NetConfig, TrainingConfigError  # noqa: E402
from training.depthnet import DepthNet, load_backbone, make_input  # noqa: E402
from training.finetune import (  # noqa: E402
    depth_loss,
    finetune,
    make_sample,
    scale_invariant_loss,
)

# The scan prior (no cardboard channel) is tested with SMALL; CARD adds the cardboard channel.
SMALL = NetConfig(input_height=32, input_width=48, widths=(8, 16, 16), foot_window=0,
                  extra_channels=("ground_depth", "mask"))
CARD = dataclasses.replace(SMALL, extra_channels=("ground_depth", "mask", "cardboard"))


def test_output_shape_and_ground_prior():
    torch.manual_seed(0)
    net = DepthNet(SMALL).eval()
    x = torch.randn(2, 5, 32, 48)
    g = torch.rand(2, 1, 32, 48) + 0.5
    g[:, :, :4] = 0.0  # sky rows: no ground
    x[:, 3:4] = g
    x[:, 4] = 0.0  # no person pixels: the prior is the ground depth
    with torch.no_grad():
        y = net(x)
    assert y.shape == (2, 1, 32, 48)
    # Untrained (random init, tiny residual head): close to the prior.
    np.testing.assert_allclose(y[:, :, 4:].numpy(), g[:, :, 4:].numpy(), rtol=0.05)
    np.testing.assert_allclose(y[:, :, :4].numpy(), SMALL.sky_prior, rtol=0.05)


def test_cardboard_prior_on_person_pixels():
    net = DepthNet(SMALL)
    x = torch.zeros(1, 5, 32, 48)
    rows = torch.linspace(3.0, 0.5, 32)  # ground depth falls towards the bottom rows
    x[0, 3] = rows[:, None].expand(32, 48)
    x[0, 3, :, 40:] = 0.0  # columns 40.. see no ground
    x[0, 4, 10:20, 5:9] = 1.0  # a person: rows 10..19, columns 5..8
    x[0, 4, 25:, 30:33] = 1.0  # a person cut by the bottom edge
    x[0, 4, 10:20, 42:44] = 1.0  # a person with no ground below
    x[0, 4, 8:22, 20] = 1.0  # a person with a hole at row 14: the nearest gap wins
    x[0, 4, 14, 20] = 0.0
    p = net.head.prior(x)[0, 0]
    torch.testing.assert_close(p[8:14, 20], rows[14].expand(6))
    torch.testing.assert_close(p[15:22, 20], rows[22].expand(7))
    torch.testing.assert_close(p[10:20, 5:9], rows[20].expand(10, 4))  # foot row below
    torch.testing.assert_close(p[25:, 30:33], rows[25:, None].expand(7, 3))  # own ground
    torch.testing.assert_close(p[10:20, 42:44], torch.full((10, 2), SMALL.sky_prior))
    torch.testing.assert_close(p[:10, 5:9], rows[:10, None].expand(10, 4))  # background


def test_prior_window_bridges_leg_gaps():
    cfg = dataclasses.replace(SMALL, foot_window=2, foot_search=1.0)
    net = DepthNet(cfg)
    x = torch.zeros(1, 5, 32, 48)
    rows = torch.linspace(3.0, 0.5, 32)
    x[0, 3] = rows[:, None].expand(32, 48)
    x[0, 4, 10:26, 10:15] = 1.0  # legs: columns 10 and 14 reach row 25, a gap at 11..13
    x[0, 4, 18:26, 11:14] = 0.0
    p = net.head.prior(x)[0, 0]
    # Without the window the gap columns would take rows[18] (the ground behind).
    torch.testing.assert_close(p[10:18, 10:15], rows[26].expand(8, 5))


def test_cardboard_channel_is_the_person_prior():
    net = DepthNet(CARD)
    x = torch.zeros(1, 6, 32, 48)
    x[0, 3] = 2.0  # ground everywhere at 20 m
    x[0, 4, 10:20, 5:9] = 1.0  # a person ...
    x[0, 5, 10:20, 5:8] = 0.7  # ... whose cardboard depth is known on 3 of its 4 columns
    p = net.head.prior(x)[0, 0]
    torch.testing.assert_close(p[10:20, 5:8], torch.full((10, 3), 0.7))
    torch.testing.assert_close(p[10:20, 8], torch.full((10,), 2.0))  # unknown: ground prior
    torch.testing.assert_close(p[:10], torch.full((10, 48), 2.0))


def test_make_input_cardboard_channel_matches_dchm(look_at_camera):
    from dchm.depth import cardboard_depth
    from dchm.geometry import ground_depth_map

    cam = look_at_camera("C1", (0.0, -8.0, 2.5), (0.0, 2.0, 0.0))
    gd = ground_depth_map(cam)
    mask = np.zeros((90, 160), np.int32)
    mask[30:70, 60:75] = 1
    img = np.zeros((90, 160, 3), np.uint8)
    with pytest.raises(ValueError, match="camera"):
        make_input(img, gd, mask, CARD)
    x = make_input(img, gd, mask, CARD, cam)
    assert x.shape == (6, 32, 48)
    from dchm.config import DepthConfig

    dc = DepthConfig()   # make_input takes the detector's default cardboard settings
    want = cardboard_depth(mask, gd, dc.cardboard_window, cam=cam,
                           half_width=dc.cardboard_half_width, offset=dc.cardboard_offset)
    assert want.max() > 0
    import cv2

    want_small = cv2.resize(want / CARD.depth_scale, (48, 32), interpolation=cv2.INTER_NEAREST)
    np.testing.assert_allclose(x[5], want_small, rtol=1e-6)


def test_samples_and_predictions_stand_the_cardboard_channel_on_box_feet(look_at_camera):
    """Training builds the cardboard channel as the detector does at run time: on the feet
    person boxes give a blob whose legs were not segmented."""
    from dchm.box_feet import ViewFeet
    from dchm.depth import view_cardboard
    from dchm.geometry import ground_depth_map
    from training.finetune import predict_depth

    cam = look_at_camera("C1", (0.0, -8.0, 2.5), (0.0, 2.0, 0.0))
    gd = ground_depth_map(cam)
    mask = np.zeros((90, 160), np.int32)
    mask[30:50, 60:75] = 1                      # torso only: the legs (rows 50-69) are lost
    img = np.zeros((90, 160, 3), np.uint8)
    floor = np.full(160, -1, np.int64)
    floor[60:75] = 69
    feet = ViewFeet({1: floor})
    ch = 3 + list(CARD.extra_channels).index("cardboard")
    plain = make_sample(img, mask, gd, None, None, CARD, cam).x[ch]
    footed = make_sample(img, mask, gd, None, None, CARD, cam, feet=feet).x[ch]
    on = footed > 0
    assert on.any() and (footed[on] < plain[on]).all()   # the feet are nearer than the hips
    board = view_cardboard(mask, gd, cam, foot_floor=feet.floor)
    np.testing.assert_allclose(footed[on].min() * CARD.depth_scale, board[mask > 0].min(),
                               rtol=0.05)
    torch.manual_seed(0)
    net = DepthNet(CARD)
    d0 = predict_depth(net, img, gd, mask, cam=cam)
    d1 = predict_depth(net, img, gd, mask, cam=cam, feet=feet)
    assert np.median(d1[mask > 0]) < 0.9 * np.median(d0[mask > 0])


def test_make_input_board_height_channel(look_at_camera):
    from dchm.depth import BOARD_HEIGHT_SCALE, board_height, view_cardboard
    from dchm.geometry import ground_depth_map

    cfg = dataclasses.replace(SMALL, extra_channels=("ground_depth", "mask", "cardboard",
                                                     "board_height"))
    cam = look_at_camera("C1", (0.0, -8.0, 2.5), (0.0, 2.0, 0.0))
    gd = ground_depth_map(cam)
    mask = np.zeros((90, 160), np.int32)
    mask[30:70, 60:75] = 1
    x = make_input(np.zeros((90, 160, 3), np.uint8), gd, mask, cfg, cam)
    assert x.shape == (7, 32, 48)
    import cv2

    h = board_height(view_cardboard(mask, gd, cam), cam)
    assert h.max() > 0.5  # the blob's top stands well above its foot
    want = cv2.resize(h / BOARD_HEIGHT_SCALE, (48, 32), interpolation=cv2.INTER_NEAREST)
    np.testing.assert_allclose(x[6], want, rtol=1e-6)
    with pytest.raises(TrainingConfigError, match="board_height"):
        NetConfig(extra_channels=("ground_depth", "mask", "board_height"))


def test_config_rejects_bad_size():
    with pytest.raises(TrainingConfigError, match="divisible by 4"):
        NetConfig(input_height=30, input_width=48, widths=(8, 16, 16))
    with pytest.raises(TrainingConfigError, match="ground_depth"):
        NetConfig(extra_channels=("mask",))


def test_make_input_channels_asymmetric():
    H, W = 90, 160
    img = np.zeros((H, W, 3), np.uint8)
    img[..., 0] = 255  # pure red
    gd = np.zeros((H, W), np.float32)
    gd[45:] = 20.0  # lower half sees ground at 20 m
    mask = np.zeros((H, W), np.int32)
    mask[:, :40] = 3  # left quarter is a person
    x = make_input(img, gd, mask, SMALL)
    assert x.shape == (5, 32, 48)
    np.testing.assert_allclose(x[0], (1.0 - 0.485) / 0.229, rtol=1e-5)
    np.testing.assert_allclose(x[1], (0.0 - 0.456) / 0.224, rtol=1e-5)
    assert np.allclose(x[3, :15], 0.0) and np.allclose(x[3, 17:], 2.0)  # 20 m / depth_scale 10
    assert np.all(x[4, :, :11] == 1.0) and np.all(x[4, :, 13:] == 0.0)


def test_scale_invariant_loss_hand_values():
    t = torch.ones(1, 2, 2)
    v = torch.ones(1, 2, 2, dtype=torch.bool)
    # A global scale error: e = log 2 everywhere -> lambda = 1 gives 0, lambda = 0.5 (log 2)^2/2.
    p = 2 * t
    assert float(scale_invariant_loss(p, t, v, 1.0)) == pytest.approx(0.0, abs=1e-7)
    assert float(scale_invariant_loss(p, t, v, 0.5)) == pytest.approx(np.log(2) ** 2 / 2)
    # Only valid pixels count.
    p2 = torch.tensor([[[np.e, 1.0], [1.0, 1.0]]], dtype=torch.float32)
    v2 = torch.tensor([[[True, True], [False, False]]])
    # e = (1, 0): mean e^2 = 0.5, mean e = 0.5 -> 0.5 - 0.5 * 0.25
    assert float(scale_invariant_loss(p2, t, v2, 0.5)) == pytest.approx(0.375, rel=1e-6)


def test_depth_loss_ground_term():
    p = torch.full((1, 1, 2, 2), 2.0)
    t = torch.zeros(1, 2, 2)
    v = torch.zeros(1, 2, 2, dtype=torch.bool)
    g = torch.tensor([[[1.0, 0.0], [0.0, 4.0]]])
    loss, parts = depth_loss(p, t, v, g, FinetuneConfig(ground_weight=0.5))
    assert parts["si"] == 0.0
    assert parts["ground"] == pytest.approx(np.log(2) ** 2, rel=1e-6)
    assert float(loss) == pytest.approx(0.5 * np.log(2) ** 2, rel=1e-6)


def test_finetune_fits_pseudo_depth():
    rng = np.random.default_rng(0)
    H, W = 90, 160
    gd = np.zeros((H, W), np.float32)
    gd[30:] = np.linspace(30, 5, H - 30, dtype=np.float32)[:, None]
    samples = []
    for k in range(2):
        img = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
        mask = np.zeros((H, W), np.int32)
        c = 30 + 25 * k
        mask[20:70, c : c + 20] = 1
        pd = np.where(mask > 0, 20.0, 0)  # prior (foot row) ~13 m.astype(np.float32)
        samples.append(make_sample(img, mask, gd, pd, mask > 0, SMALL))
    assert samples[0].valid.sum() > 0 and samples[0].ground.max() > 0
    assert not np.any(samples[0].valid & (samples[0].ground > 0))
    torch.manual_seed(0)
    net = DepthNet(SMALL)
    x = torch.from_numpy(np.stack([s.x for s in samples]))
    t = torch.from_numpy(np.stack([s.target for s in samples]))
    v = torch.from_numpy(np.stack([s.valid for s in samples]))

    def err() -> float:
        with torch.no_grad():
            p = net.eval()(x)[:, 0]
        return float((p[v] / t[v] - 1).abs().mean())

    before = err()
    finetune(net, samples, FinetuneConfig(epochs=25, lr=3e-3, batch_size=2), progress=False)
    after = err()
    assert after < 0.5 * before


def test_load_backbone_roundtrip(tmp_path):
    torch.manual_seed(1)
    net = DepthNet(SMALL).eval()
    p = tmp_path / "ck.pt"
    torch.save({"net": net.state_dict(), "net_config": SMALL.to_dict()}, p)
    net2 = load_backbone(p).eval()
    x = torch.randn(1, 5, 32, 48)
    with torch.no_grad():
        assert torch.equal(net(x), net2(x))
    bad = tmp_path / "bad.pt"
    torch.save({"net": {"nope": torch.zeros(1)}}, bad)
    with pytest.raises(ValueError, match="does not fit DepthNet"):
        load_backbone(bad, SMALL)
    with pytest.raises(ValueError, match="no such file"):
        load_backbone(tmp_path / "missing.pt")
