"""Site self-training on footage: frame picking, skipped GS frames, the label-free figures,
the input size, ``--config FILE`` and the recorded command (tiny synthetic scenes)."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("onnxruntime")

from dchm.cli import main  # noqa: E402

FAST = ["--iterations", "4", "--processing-width", "120", "--epochs", "1",
        "--input-size", "48", "80", "--no-progress"]


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    from dchm.simulation import SceneConfig, write_scene

    root = tmp_path_factory.mktemp("site")
    write_scene(root, SceneConfig(cameras=3, people=4, frames=4, width=160, height=90,
                                  seed=515))
    return root


def test_pick_frames_spreads_over_the_sequence():
    from training.loop import pick_frames

    assert pick_frames([5, 1, 3], 0) == [1, 3, 5]
    assert pick_frames(list(range(100)), 5) == [0, 25, 50, 74, 99]
    assert pick_frames([1, 2], 10) == [1, 2]


def test_auto_input_size_keeps_16_9_and_follows_the_site_aspect():
    from dchm.calibration import Calibration
    from training.config import NetConfig
    from training.loop import auto_input_size

    def calib(w, h):
        cam = {"name": "C1", "width": w, "height": h,
               "K": [[w, 0, w / 2], [0, w, h / 2], [0, 0, 1]], "dist": [0, 0, 0, 0, 0],
               "R": [[1, 0, 0], [0, 0, -1], [0, 1, 0]], "t": [0, 1.5, 5]}
        return Calibration.from_dict({"units": "m", "ground": {"x_range": [0, 5],
                                                              "y_range": [0, 5]},
                                      "cameras": [cam]})

    net = NetConfig()
    assert auto_input_size(calib(1920, 1080), net) == (160, 288)
    assert auto_input_size(calib(640, 360), net) == (160, 288)
    h, w = auto_input_size(calib(360, 288), net)  # Terrace
    assert (h, w) == (144, 176) and h % 8 == 0 and w % 8 == 0
    assert w <= 180 and h * w <= 160 * 288


def test_frames_without_gaussians_are_skipped_and_counted(scene):
    """Masks that give GS nothing to seed (every superpixel under the area floor): the
    frame is skipped with its reason, and no-foreground frames are skipped before GS."""
    from dchm.datasets import Dataset
    from training.config import GSConfig
    from training.pseudodepth import frame_pseudo_depth

    ds = Dataset.open(scene)
    fs = ds.load_frame(ds.frames[0])
    masks = {n: (m > 0).astype(np.int32) for n, m in fs.masks.items()}
    cfg = GSConfig(iterations=2, processing_width=120)
    ok = frame_pseudo_depth(fs.images, masks, ds.calibration, cfg)
    assert ok.skipped is None and ok.n_initial > 0 and set(ok.views) == set(masks)
    none = frame_pseudo_depth(fs.images, masks, ds.calibration,
                              GSConfig(iterations=2, processing_width=120,
                                       min_superpixel_area=10**6))
    assert none.skipped == "no_gaussians" and none.n_initial == 0 and not none.views
    empty = {n: np.zeros_like(m) for n, m in masks.items()}
    assert frame_pseudo_depth(fs.images, empty, ds.calibration, cfg).skipped == "no_foreground"


def test_training_skips_frames_and_reads_no_annotations(scene, tmp_path, monkeypatch, capsys):
    """Every frame skipped (no Gaussians) still trains to the end: the loop logs the skips,
    leaves the network unchanged and exports; with --no-eval no annotation is ever read."""
    from dchm.datasets import Dataset

    def forbidden(*a, **k):
        raise AssertionError("training read an annotation")

    monkeypatch.setattr(Dataset, "ground_truth", forbidden)
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps({"gs": {"min_superpixel_area": 10**6}, "frames": 2}))
    out = tmp_path / "m.onnx"
    rc = main(["train", "--dataset", str(scene), "--out", str(out), "--loops", "1",
               "--config", str(cfg), "--no-eval", "--no-resume", *FAST])
    assert rc == 0
    text = capsys.readouterr().out
    assert "skipped 2/2 (no_gaussians 2)" in text and "time:" in text and "(setup " in text
    rec = json.loads(out.with_suffix(".json").read_text())["metrics"]["per_loop"][0]
    assert rec["frames_skipped"] == 2 and rec["frames_skipped_by_reason"] == {"no_gaussians": 2}
    assert rec["training_views"] == 0 and rec["valid_fraction"] == 0.0


def test_label_free_figures_and_complete_command(scene, tmp_path):
    out = tmp_path / "m.onnx"
    rc = main(["train", "--dataset", str(scene), "--out", str(out), "--loops", "1",
               "--frames", "2", "--paper-first-loop", "--no-resume", "--seed", "5",
               "--eval-frames", "1", *FAST])
    assert rc == 0
    card = json.loads(out.with_suffix(".json").read_text())
    cmd = card["training"]["command"]
    for flag in ("--paper-first-loop", "--no-resume", "--frames 2", "--seed 5",
                 "--input-size 48 80", "--iterations 4", "--no-progress"):
        assert flag in cmd
    assert card["training"]["config"]["init_from_network_first_loop"] is False
    assert card["training"]["seconds"] > 0
    rec = card["metrics"]["per_loop"][0]
    assert rec["frames"] == 2 and rec["frames_skipped"] == 0
    assert rec["gaussians_initial_per_frame"] >= rec["gaussians_final_per_frame"] > 0
    assert 0.0 <= rec["agreement_network"] <= 1.0 and 0.0 <= rec["agreement_cardboard"] <= 1.0
    assert rec["n_frames"] == 1  # --eval-frames 1: the logged MODA is on one test frame
    assert rec["moda"] is not None


def test_depth_agreement_prefers_the_right_depth(scene):
    """Cross-view agreement (label-free) is higher for the true depth than for a depth
    pushed 40 % too far."""
    from dchm.datasets import Dataset
    from dchm.geometry import ground_depth_map
    from training.loop import depth_agreement

    ds = Dataset.open(scene)
    fs = ds.load_frame(ds.frames[0])
    ground = {c.name: ground_depth_map(c, ds.calibration.ground) for c in ds.calibration}
    true, _ = depth_agreement(fs.masks, fs.depths, ground, ds.calibration)
    far, board = depth_agreement(fs.masks, {n: d * 1.4 for n, d in fs.depths.items()},
                                 ground, ds.calibration)
    assert len(true) == len(far) == len(board) > 0
    assert np.mean(true) > np.mean(far) + 0.05


@pytest.mark.parametrize(("body", "needle"), [
    ({"frames": 2, "bogus": 1}, "'bogus'"),
    ({"gs": {"iterationz": 3}}, "gs: unknown key(s) 'iterationz'"),
    ({"frames": -1}, "frames"),
    ([1, 2], "expected a JSON object"),
])
def test_bad_config_file_is_one_line_exit_2(scene, tmp_path, capsys, body, needle):
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps(body))
    rc = main(["train", "--dataset", str(scene), "--out", str(tmp_path / "m.onnx"),
               "--config", str(cfg), "--no-progress"])
    assert rc == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("dchm train: error:") and needle in err and "\n" not in err


def test_config_file_then_flags(tmp_path):
    import argparse

    from training.commands.train import add_arguments, build_config

    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps({"frames": 7, "seed": 3, "gs": {"iterations": 9},
                               "finetune": {"epochs": 4}, "net": {"widths": [8, 16]}}))
    p = argparse.ArgumentParser()
    add_arguments(p)
    c = build_config(p.parse_args(["--dataset", "x", "--out", "m.onnx", "--config", str(cfg),
                                   "--seed", "11"]))
    assert (c.frames, c.seed, c.gs.iterations, c.finetune.epochs) == (7, 11, 9, 4)
    assert c.net.widths == (8, 16) and c.gs.processing_width == 240  # untouched default


def test_training_masks_are_the_detectors(scene):
    """The masks training uses are what the service's detector segments when the footage
    streams through it in order (same background model, same blob filtering)."""
    from dchm.datasets import Dataset
    from dchm.depth import CardboardDepth
    from dchm.pipeline import Detector
    from training.loop import detector_masks, fit_segmenter

    ds = Dataset.open(scene)
    frames = ds.split("train")
    got = detector_masks(ds, frames, frames[1:2], fit_segmenter(ds, frames))
    assert list(got) == [frames[1]]
    det = Detector(ds.calibration, segmenter=fit_segmenter(ds, frames), depth=CardboardDepth())
    for f in frames[:2]:
        want = det.detect(ds.load_frame(f).images).masks
    labs, fgs, feet = got[frames[1]]
    assert feet == {}  # clean synthetic footage: the box-feet stage stays off (auto)
    for n, lab in labs.items():
        cam = ds.calibration.camera(n)
        assert lab.shape == (cam.height, cam.width)
        assert np.array_equal(lab > 0, want[n] > 0) and lab.any()
        assert np.all(fgs[n][lab > 0])


def test_agreement_filter_drops_pseudo_depth_that_cardboard_beats(scene):
    """Pseudo-depth pushed 60 % too far loses to cardboard across views: a good part is
    dropped; the true depth is hardly touched (at most 10 %)."""
    from dchm.datasets import Dataset
    from dchm.geometry import ground_depth_map
    from training.loop import agreement_filter

    ds = Dataset.open(scene)
    fs = ds.load_frame(ds.frames[0])
    ground = {c.name: ground_depth_map(c, ds.calibration.ground) for c in ds.calibration}
    valid = {n: m > 0 for n, m in fs.masks.items()}
    total = sum(int(v.sum()) for v in valid.values())
    kept_true, drop_true = agreement_filter(fs.masks, fs.depths, valid, ground, ds.calibration)
    far = {n: d * 1.6 for n, d in fs.depths.items()}
    kept_far, drop_far = agreement_filter(fs.masks, far, valid, ground, ds.calibration)
    assert drop_far > drop_true
    assert drop_far >= 0.25 * total and drop_true <= 0.1 * total
    for n in valid:
        assert not np.any(kept_far[n] & ~valid[n])  # only ever removes pixels
