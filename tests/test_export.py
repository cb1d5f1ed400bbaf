"""ONNX export: torch / onnxruntime parity and the model card."""

from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")
ort = pytest.importorskip("onnxruntime")

from training.config import NetConfig  # noqa: E402
from training.depthnet import DepthNet  # noqa: E402
from training.export import export_onnx  # noqa: E402


@pytest.mark.parametrize("extra", [("ground_depth", "mask"), ("ground_depth", "mask", "cardboard")])
def test_onnx_matches_torch(tmp_path, extra):
    cfg = NetConfig(input_height=48, input_width=80, widths=(8, 16, 32), head_init_std=0.3,
                    extra_channels=extra)
    torch.manual_seed(0)
    net = DepthNet(cfg).eval()
    onnx_path, card_path = export_onnx(net, tmp_path / "m.onnx",
                                       {"training": {"command": "test"}, "metrics": {"x": 1.0}})
    assert card_path == tmp_path / "m.json"
    rng = np.random.default_rng(3)
    x = rng.normal(size=(1, 3 + len(extra), 48, 80)).astype(np.float32)
    x[:, 3] = np.abs(x[:, 3]) * (rng.random((48, 80)) > 0.3)
    x[:, 4] = rng.random((48, 80)) > 0.5
    if len(extra) == 3:  # cardboard depth: known on some person pixels
        x[:, 5] = (np.abs(x[:, 5]) + 0.2) * x[:, 4] * (rng.random((48, 80)) > 0.4)
    sess = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    assert [i.name for i in sess.get_inputs()] == ["input"]
    assert [o.name for o in sess.get_outputs()] == ["depth"]
    y_ort = sess.run(["depth"], {"input": x})[0]
    with torch.no_grad():
        y_t = net(torch.from_numpy(x)).numpy()
    assert y_ort.shape == (1, 1, 48, 80)
    assert float(np.std(np.log(y_t))) > 0.05  # the residual head is not ~0: a real test
    np.testing.assert_allclose(y_ort, y_t, rtol=1e-4, atol=1e-4)

    card = json.loads(card_path.read_text())
    for key in ("name", "format_version", "input_size", "mean", "std", "extra_channels",
                "depth_scale", "output", "architecture", "parameters", "training", "metrics"):
        assert key in card
    assert card["input_size"] == [48, 80]
    assert card["extra_channels"] == list(extra)
    assert card["output"] == "metric"
    assert card["name"] == "m"
    assert card["parameters"] == sum(p.numel() for p in net.parameters())
    from dchm.config import DepthConfig

    dc = DepthConfig()   # the cardboard channel's settings in training, for the service
    assert card["cardboard"] == {"window": dc.cardboard_window,
                                 "half_width": dc.cardboard_half_width,
                                 "offset": dc.cardboard_offset}


def test_export_rejects_bad_suffix(tmp_path):
    net = DepthNet(NetConfig(input_height=32, input_width=32, widths=(8, 8)))
    with pytest.raises(ValueError, match=".onnx"):
        export_onnx(net, tmp_path / "m.pt")
