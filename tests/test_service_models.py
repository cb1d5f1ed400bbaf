"""The model folder (issue 10 item 4, issue 11 findings 5 and 6): scenes name their depth
model by name, each model is loaded once and shared, ``/health`` lists them, and a bad
model stops start-up with one line and exit 2."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from dchm.cli import main as cli_main
from dchm.datasets import Dataset
from dchm.imageio import encode_image
from dchm.simulation import SceneConfig, write_scene
from service.core.config import Settings
from service.main import create_app

onnx = pytest.importorskip("onnx")

W, H = 240, 135


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Dataset:
    root = tmp_path_factory.mktemp("models") / "scene"
    write_scene(root, SceneConfig(cameras=3, people=3, frames=1, width=W, height=H, seed=2))
    return Dataset.open(root)


def tiny_model(folder: Path, name: str, *, value: float = 1.0, card_size=None,  # type: ignore[no-untyped-def]
               card_extra=None) -> Path:
    """A 'relative' ONNX depth net answering ``value`` everywhere, plus its card."""
    from onnx import TensorProto, helper

    h, w = 36, 64
    nodes = [helper.make_node("ReduceMean", ["input"], ["m"], axes=[1], keepdims=1),
             helper.make_node("Mul", ["m", "zero"], ["z"]),
             helper.make_node("Add", ["z", "one"], ["depth"])]
    graph = helper.make_graph(
        nodes, name,
        [helper.make_tensor_value_info("input", TensorProto.FLOAT, [1, 3, h, w])],
        [helper.make_tensor_value_info("depth", TensorProto.FLOAT, [1, 1, h, w])],
        initializer=[helper.make_tensor("zero", TensorProto.FLOAT, [], [0.0]),
                     helper.make_tensor("one", TensorProto.FLOAT, [], [value])])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    model.ir_version = 8
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{name}.onnx"
    onnx.save(model, str(path))
    card = {"name": name, "format_version": 1, "input_size": card_size or [h, w],
            "mean": [0.5, 0.5, 0.5], "std": [0.25, 0.25, 0.25],
            "extra_channels": card_extra or [], "depth_scale": 1.0, "output": "relative",
            "architecture": "constant", "parameters": 0, "training": {}, "metrics": {}}
    path.with_suffix(".json").write_text(json.dumps(card))
    return path


def register(c: TestClient, ds: Dataset, sid: str, **fields: str):
    files = [("calibration", ("c.json", ds.calibration.to_json().encode(), "application/json"))]
    return c.put(f"/scenes/{sid}", files=files, data={"segmenter": "given", **fields})


def detect(c: TestClient, ds: Dataset, sid: str):
    fs = ds.load_frame(ds.frames[0])
    files = [(n, (f"{n}.png", encode_image(im, ".png"), "image/png"))
             for n, im in fs.images.items()]
    import cv2

    for n, m in fs.masks.items():
        ok, buf = cv2.imencode(".png", m.astype(np.uint16))
        files.append((f"mask_{n}", ("m.png", buf.tobytes(), "image/png")))
    return c.post("/detect", data={"scene": sid}, files=files)


def test_scenes_name_their_model_loaded_once_and_shared(tmp_path: Path, scene: Dataset) -> None:
    folder = tmp_path / "models"
    tiny_model(folder, "a-default")
    tiny_model(folder, "site", value=2.0)
    with TestClient(create_app(Settings(model_dir=folder))) as c:
        h = c.get("/health").json()
        assert h["model"]["name"] == "a-default"  # the folder's first model by name
        assert h["models"] == {"folder": str(folder), "available": ["a-default", "site"],
                               "others": {}, "loaded": ["a-default"]}
        r1 = register(c, scene, "one", depth_model="site")
        assert r1.status_code == 201, r1.text
        assert r1.json()["depth"] == "onnx" and r1.json()["depth_model"] == "site"
        assert register(c, scene, "two", depth_model="site").status_code == 201
        assert register(c, scene, "three").status_code == 201  # the default model
        assert c.get("/health").json()["models"]["loaded"] == ["a-default", "site"]
        a, b, d = (detect(c, scene, s) for s in ("one", "two", "three"))
        assert (a.status_code, b.status_code, d.status_code) == (200, 200, 200), a.text
        assert a.json()["model"] == b.json()["model"] == "site"
        assert d.json()["model"] == "a-default"
        rt = c.app.state.runtime
        det1 = rt.detector_for(rt.store.get("one")).detector
        det2 = rt.detector_for(rt.store.get("two")).detector
        assert det1.depth is det2.depth is rt.models.loaded()["site"].provider
        assert rt.detector_for(rt.store.get("three")).detector.depth is rt.model.provider
        # A model name that is not in the folder: 422, and the scene keeps its model.
        r = register(c, scene, "one", depth_model="other")
        assert r.status_code == 422 and "no model 'other'" in r.json()["detail"]
        assert c.get("/scenes/one").json()["depth_model"] == "site"


def test_model_name_needs_onnx_depth(tmp_path: Path, scene: Dataset) -> None:
    tiny_model(tmp_path, "site")
    with TestClient(create_app(Settings(model_dir=tmp_path, no_model=True))) as c:
        r = register(c, scene, "x", depth="cardboard", depth_model="site")
        assert r.status_code == 422 and "needs depth 'onnx'" in r.json()["detail"]
        # With no default model, naming one is enough for onnx depth.
        r = register(c, scene, "y", depth_model="site")
        assert r.status_code == 201 and r.json()["depth"] == "onnx"


def test_replay_registers_with_a_model_name(tmp_path: Path, scene: Dataset) -> None:
    from service.replay import HttpBackend, ReplayOptions, replay

    tiny_model(tmp_path, "site")
    with TestClient(create_app(Settings(model_dir=tmp_path, no_model=True))) as c:
        opts = ReplayOptions(split="all", segmenter="given", model_name="site",
                             progress=False, scene_id="rp")
        res = replay(scene, HttpBackend(c), opts)
        assert not res.failed
        assert c.get("/scenes/rp").json()["depth_model"] == "site"


def test_replay_command_has_model_name() -> None:
    from dchm.cli import build_parser

    args = build_parser().parse_args(["replay", "--dataset", "d", "--url", "http://x",
                                      "--out", "p.txt", "--model-name", "site"])
    assert args.model_name == "site"


# -- finding 6: every bad model is one line and exit 2 ------------------------------------
def _bad_models(folder: Path) -> dict[str, Path]:
    good = tiny_model(folder / "good", "good")
    data = good.read_bytes()
    out = {}
    for kind, content in (("truncated", data[: len(data) // 2]), ("empty", b""),
                          ("random", np.random.default_rng(0).bytes(4096))):
        d = folder / kind
        d.mkdir()
        p = d / f"{kind}.onnx"
        p.write_bytes(content)
        p.with_suffix(".json").write_text(good.with_suffix(".json").read_text())
        out[kind] = p
    out["card-size"] = tiny_model(folder / "cs", "cs", card_size=[72, 128])
    out["card-channels"] = tiny_model(folder / "cc", "cc", card_extra=["ground_depth"])
    return out


@pytest.mark.parametrize("kind", ["truncated", "empty", "random", "card-size",
                                  "card-channels"])
@pytest.mark.parametrize("how", ["--model", "--model-dir"])
def test_bad_model_is_one_line_and_exit_2(tmp_path: Path, kind: str, how: str,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    path = _bad_models(tmp_path)[kind]
    arg = str(path) if how == "--model" else str(path.parent)
    rc = cli_main(["serve", "--port", "0", how, arg])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert len(err) == 1 and err[0].startswith("dchm serve: error:"), err
    assert path.name in err[0]


def test_shipped_model_is_a_depth_model_whatever_sorts_first(tmp_path) -> None:
    import json

    from dchm.models import shipped_model

    for name, card in (("a-boxes", {"task": "person-boxes"}), ("b-depth", {"input_size": [1, 1]})):
        (tmp_path / f"{name}.onnx").write_bytes(b"x")
        (tmp_path / f"{name}.json").write_text(json.dumps(card))
    assert shipped_model(tmp_path) == tmp_path / "b-depth.onnx"
    (tmp_path / "b-depth.json").unlink()
    assert shipped_model(tmp_path) is None
