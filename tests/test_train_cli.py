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
                "gs_seconds_per_frame", "loop_seconds"):
        assert key in rec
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


def test_bad_loop_lr_decay_is_one_line_exit_2(tmp_path, scene, capsys):
    rc = main(["train", "--dataset", str(scene), "--out", str(tmp_path / "m.onnx"),
               "--loop-lr-decay", "0", "--no-progress"])
    assert rc == 2
    err = capsys.readouterr().err.strip()
    assert "loop_lr_decay" in err and "\n" not in err
