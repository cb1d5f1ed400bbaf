"""A tiny end-to-end ``dchm train`` on a small synthetic scene (seconds on CPU)."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("torch")
ort = pytest.importorskip("onnxruntime")

from dchm.cli import main  # noqa: E402

FAST = ["--iterations", "5", "--processing-width", "160", "--epochs", "2",
        "--loop-lr-decay", "0.5", "--input-size", "48", "80", "--no-progress", "--seed", "3"]


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    from dchm.simulation import SceneConfig, write_scene

    root = tmp_path_factory.mktemp("tiny_site")
    write_scene(root, SceneConfig(cameras=3, people=4, frames=3, width=160, height=90,
                                  seed=4242))
    return root


def test_train_end_to_end_and_resume(scene, tmp_path, capsys):
    out = tmp_path / "models" / "tiny.onnx"
    work = tmp_path / "work"
    rc = main(["train", "--dataset", str(scene), "--out", str(out), "--loops", "1",
               "--work", str(work), *FAST])
    assert rc == 0
    assert out.is_file() and out.with_suffix(".json").is_file()
    assert (work / "loop1.pt").is_file() and (work / "masks1.npz").is_file()
    card = json.loads(out.with_suffix(".json").read_text())
    assert card["input_size"] == [48, 80]
    assert card["extra_channels"] == ["ground_depth", "mask", "cardboard", "board_height"]
    assert card["output"] == "metric" and card["name"] == "tiny"
    assert card["training"]["loops"] == 1 and card["training"]["seed"] == 3
    assert card["training"]["command"].startswith("dchm train")
    assert card["parameters"] > 0
    rec = card["metrics"]["per_loop"][0]
    for key in ("valid_fraction", "pseudo_absrel", "misalignment_m", "moda",
                "gs_seconds_per_frame", "loop_seconds", "seed_gate_switched"):
        assert key in rec
    assert card["training"]["config"]["seed_gate_margin"] is None  # off by default
    assert rec["seed_gate_switched"] == 0
    assert 0.0 <= rec["valid_fraction"] <= 1.0
    # Per-frame test rows add up to the totals (the bench's bootstrap intervals use them).
    rows = np.asarray(rec["per_frame"], float)
    assert rows.shape[1] == 7
    assert rows[:, 1:4].sum(0).tolist() == [rec["tp"], rec["fp"], rec["fn"]]
    if rec["misalignment_m"] is not None:
        assert rows[:, 5].sum() / rows[:, 6].sum() == pytest.approx(rec["misalignment_m"])
    if rec["valid_fraction"] > 0:  # the synthetic scene has GT depth
        assert rec["pseudo_absrel"] is not None and rec["pseudo_absrel"] >= 0
    first = capsys.readouterr().out
    assert "loop 1: valid pseudo-depth" in first

    # The exported model runs in onnxruntime at the card's size.
    sess = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    y = sess.run(["depth"], {"input": np.zeros((1, 7, 48, 80), np.float32)})[0]
    assert y.shape == (1, 1, 48, 80) and np.all(y > 0)

    # Resume: loop 1 comes from the checkpoint, only loop 2 runs.
    rc = main(["train", "--dataset", str(scene), "--out", str(out), "--loops", "2",
               "--work", str(work), *FAST])
    assert rc == 0
    log = json.loads((work / "log.json").read_text())
    assert [r["loop"] for r in log["loops"]] == [1, 2]
    assert log["loops"][0]["valid_fraction"] == rec["valid_fraction"]  # from the checkpoint
    assert "resumed" not in first
    assert (work / "loop2.pt").is_file()
    # Loop 2 fine-tunes at the decayed learning rate (--loop-lr-decay 0.5 in FAST).
    assert log["loops"][1]["finetune_lr"] == pytest.approx(0.5 * log["loops"][0]["finetune_lr"])
    card2 = json.loads(out.with_suffix(".json").read_text())
    assert card2["training"]["loops"] == 2 and len(card2["metrics"]["per_loop"]) == 2


def test_bad_dataset_is_one_line_exit_2(tmp_path, capsys):
    rc = main(["train", "--dataset", str(tmp_path / "nope"), "--out",
               str(tmp_path / "m.onnx"), "--no-progress"])
    assert rc == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("dchm train: error:") and "\n" not in err


def test_bad_out_suffix(tmp_path, scene, capsys):
    rc = main(["train", "--dataset", str(scene), "--out", str(tmp_path / "m.pt"),
               "--no-progress"])
    assert rc == 2
    assert ".onnx" in capsys.readouterr().err


@pytest.mark.parametrize(("flag", "value", "field"), [
    ("--loop-lr-decay", "0", "loop_lr_decay"),
    ("--seed-gate-margin", "2", "seed_gate_margin"),
])
def test_bad_training_setting_is_one_line_exit_2(tmp_path, scene, capsys, flag, value, field):
    rc = main(["train", "--dataset", str(scene), "--out", str(tmp_path / "m.onnx"),
               flag, value, "--no-progress"])
    assert rc == 2
    err = capsys.readouterr().err.strip()
    assert field in err and "\n" not in err


def test_network_depths_gate_a_network_that_pushes_people_back(scene):
    """A network that puts every person 40 % too far: the gate hands the masks the other
    views contradict back to cardboard depth; without the gate the network's depth stays."""
    import math

    import torch

    from dchm.datasets import Dataset
    from dchm.depth import view_cardboard
    from dchm.geometry import ground_depth_map
    from training.config import NetConfig
    from training.depthnet import DepthNet
    from training.loop import network_depths

    ds = Dataset.open(scene)
    fs = ds.load_frame(0)
    calib = ds.calibration
    ground = {c.name: ground_depth_map(c, calib.ground) for c in calib}
    net = DepthNet(NetConfig(input_height=48, input_width=80))
    with torch.no_grad():
        net.out.weight.zero_()
        net.out.bias.fill_(math.log(1.4))
    plain, n0 = network_depths(net, fs.images, fs.masks, ground, calib)
    gated, n1 = network_depths(net, fs.images, fs.masks, ground, calib, gate_margin=0.1)
    assert n0 == 0 and n1 > 0
    back = 0
    for name, lab in fs.masks.items():
        board = view_cardboard(lab, ground[name], calib.camera(name))
        on = (lab > 0) & (board > 0)
        assert np.median(plain[name][on] / board[on]) > 1.2  # pushed back
        back += int(np.isclose(gated[name][on], board[on], rtol=1e-4).sum())
    assert back > 0  # switched masks carry the cardboard depth


def test_default_work_folder_is_beside_the_model_folder(tmp_path, monkeypatch):
    """``models/site.onnx`` trains in ``models.work/site/``: the folder a service serves
    holds models only."""
    from training.loop import default_work_dir

    monkeypatch.chdir(tmp_path)
    assert default_work_dir("models/site.onnx") == tmp_path / "models.work" / "site"
    assert default_work_dir(tmp_path / "m" / "a.onnx") == tmp_path / "m.work" / "a"
    assert default_work_dir("site.onnx") == tmp_path.parent / f"{tmp_path.name}.work" / "site"


def test_partly_annotated_test_split_scores_the_annotated_frames(scene, tmp_path):
    """A site annotated in part ("no annotation file number 2940" before): training scores
    only the test frames that have annotations, and the work folder stays out of the model
    folder."""
    import shutil

    from training.commands.train import add_arguments, build_config
    from training.loop import train

    site = tmp_path / "site"
    shutil.copytree(scene, site)
    (site / "annotations_positions" / "00002.json").unlink()
    out = tmp_path / "models" / "part.onnx"
    import argparse

    p = argparse.ArgumentParser()
    add_arguments(p)
    cfg = build_config(p.parse_args(["--dataset", str(site), "--out", str(out), *FAST]))
    rep = train(site, out, cfg, loops=1, progress=False, test_frames=(1, 2))
    card = json.loads(rep.card_path.read_text())
    assert card["metrics"]["test_frames"] == 1          # frame 1; frame 2 has no annotation
    assert [r[0] for r in card["metrics"]["per_loop"][0]["per_frame"]] == [1]
    assert card["metrics"]["final"]["moda"] is not None
    assert sorted(p.name for p in (tmp_path / "models").iterdir()) == ["part.json", "part.onnx"]
    assert rep.work_dir == tmp_path / "models.work" / "part"
    assert (rep.work_dir / "loop1.pt").is_file()


def test_loop_line_leaves_out_figures_a_real_site_cannot_give():
    from training.commands.train import loop_line

    rec = {"loop": 1, "valid_fraction": 0.4, "frames": 4, "agreement_network": 0.8,
           "agreement_cardboard": 0.7, "pseudo_absrel": None, "misalignment_m": None,
           "moda": 81.5, "modp": 60.0, "loop_seconds": 3.0, "gs_seconds_per_frame": 0.5}
    line = loop_line(rec)
    assert "n/a" not in line and "AbsRel" not in line and "misalignment" not in line
    assert "MODA 81.50" in line
    assert "AbsRel 0.050" in loop_line({**rec, "pseudo_absrel": 0.05})
    from training.loop import _summary  # the log line says the same

    logged = _summary(rec)
    assert "n/a" not in logged and "AbsRel" not in logged and "MODA 81.50" in logged
