"""Diagnosis pictures of the worst frames (``dchm replay --plots``) and the real-footage
bench's tables (bench/real_bench.py), on a tiny synthetic scene made here; the shared real
sites where ``../shared/data`` is present."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from dchm.cli import main
from dchm.datasets import Dataset
from dchm.imageio import read_image
from dchm.plotting import MASK_COLOUR
from dchm.simulation import SceneConfig, write_scene
from service.core.config import Settings
from service.main import create_app
from service.replay import HttpBackend, LocalBackend, ReplayOptions, gt_views, replay

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
sys.path.insert(0, str(REPO / "bench"))

import real_bench  # noqa: E402

W, H = 240, 135


def _far_points(ds: Dataset, frame: int, n: int) -> np.ndarray:
    """``n`` ground points inside the area, more than 1.5 m from every person of ``frame``
    and from each other (phantom GT people nobody stands at)."""
    (x0, x1), (y0, y1) = ds.calibration.ground.x_range, ds.calibration.ground.y_range
    taken = [p for p in ds.ground_truth(frame).positions]
    out = []
    for x in np.linspace(x0 + 0.5, x1 - 0.5, 25):
        for y in np.linspace(y0 + 0.5, y1 - 0.5, 25):
            if all(np.hypot(x - a, y - b) > 1.5 for a, b in taken):
                out.append((x, y))
                taken.append(np.array([x, y]))
                if len(out) == n:
                    return np.array(out)
    raise AssertionError("no free ground for phantom people")


def _add_phantoms(ds: Dataset, frame: int, n: int, views: int) -> None:
    """Annotate ``n`` people where nobody stands in ``frame``, boxed in ``views`` views."""
    path = ds.annotation_path(frame)
    ann = json.loads(path.read_text())
    pos = ds.grid.to_pos(_far_points(ds, frame, n))
    for k, p in enumerate(np.atleast_1d(pos)):
        boxes = [{"viewNum": v, "xmin": 10, "ymin": 10, "xmax": 30, "ymax": 60} if v < views
                 else {"viewNum": v, "xmin": -1, "ymin": -1, "xmax": -1, "ymax": -1}
                 for v in range(len(ds.calibration.names))]
        ann.append({"personID": 900 + k, "positionID": int(p), "views": boxes})
    path.write_text(json.dumps(ann))


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Dataset:
    """4 cameras, 4 people, frames 0-3 (test split 2-3). Frame 1 has one phantom GT person
    annotated in no view (a miss 'unseen'), frame 3 two boxed in 2 views ('missed'); with
    the given masks and oracle depth everything else is found."""
    root = tmp_path_factory.mktemp("realbench") / "scene"
    write_scene(root, SceneConfig(cameras=4, people=4, frames=4, width=W, height=H, seed=0))
    pj = root / "positions.json"
    pj.write_text(json.dumps({**json.loads(pj.read_text()), "test_frames": [2, 3]}))
    ds = Dataset.open(root)
    _add_phantoms(ds, 1, 1, views=0)
    _add_phantoms(ds, 3, 2, views=2)
    return Dataset.open(root)


def _mask_pixels(path: Path) -> int:
    return int(np.all(read_image(path) == np.array(MASK_COLOUR, np.uint8), axis=2).sum())


def test_gt_views_counts_the_boxed_views(scene: Dataset) -> None:
    v = gt_views(scene, [1, 3])
    assert list(v[1][-1:]) == [0] and list(v[3][-2:]) == [2, 2]
    assert (v[1][:-1] >= 1).all() and len(v[3]) == len(scene.ground_truth(3))


def test_cli_replay_plots_diagnose_the_worst_frames(scene: Dataset, tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    plots = tmp_path / "plots"
    rc = main(["replay", "--dataset", str(scene.root), "--local", "--out", str(tmp_path / "p.txt"),
               "--split", "all", "--segmenter", "given", "--depth", "oracle",
               "--plots", str(plots), "--no-progress"])
    assert rc == 0
    text = capsys.readouterr().out
    assert ("errors by cause: FP: ghost 0 duplicate 0 offset 0 outside 0 | "
            "FN: missed 2 merged 0 offset 0 unseen 1") in text
    # the frames with errors, worst first; the perfect frames 0 and 2 get none
    assert sorted(p.name for p in plots.glob("diag_*.png")) == ["diag_00001.png",
                                                               "diag_00003.png"]
    lines = [ln for ln in text.splitlines() if "diag_" in ln]
    assert lines == [f"plot: {plots / 'diag_00003.png'}", f"plot: {plots / 'diag_00001.png'}"]
    # the masks the detector segmented are drawn on the camera tiles
    assert _mask_pixels(plots / "diag_00003.png") > 100
    assert (plots / "bev_all.png").is_file()


def test_worst_frame_keeps_its_masks_locally_and_http_draws_without(scene: Dataset,
                                                                    tmp_path: Path) -> None:
    opts = ReplayOptions(split="all", segmenter="given", depth="oracle", progress=False,
                         plots=tmp_path / "local", diagnosis=1, plot_frames=0)
    local = replay(scene, LocalBackend(), opts)
    # frame 1 (1 miss) is seen before frame 3 (2 misses): only the worse one is drawn
    assert local.diagnosed == [3] and local.errors is not None
    assert local.errors.per_frame == [(0, 0, 0), (1, 0, 1), (2, 0, 0), (3, 0, 2)]
    assert _mask_pixels(tmp_path / "local" / "diag_00003.png") > 100
    with TestClient(create_app(Settings(no_model=True))) as client:
        http = replay(scene, HttpBackend(client), ReplayOptions(
            split="all", segmenter="given", depth="oracle", progress=False,
            plots=tmp_path / "http", diagnosis=1, plot_frames=0))
    assert http.diagnosed == [3] and np.allclose(http.predictions, local.predictions)
    assert _mask_pixels(tmp_path / "http" / "diag_00003.png") == 0
    assert not list((tmp_path / "http").glob("diag_00001.png"))


def test_bench_tables_json_and_pictures(scene: Dataset, tmp_path: Path,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    from dchm.config import DetectorConfig

    out, plots = tmp_path / "out", tmp_path / "plots"
    shipped = REPO / "models" / "dchm-depth.onnx"
    rc = real_bench.main(["--sites", f"terrace-dev={scene.root}", f"nowhere={tmp_path / 'no'}",
                          "--site-model", str(shipped), "--out", str(out),
                          "--plots-dir", str(plots), "--worst", "2"])
    assert rc == 0
    printed = capsys.readouterr().out
    md = (out / "real_bench.md").read_text()
    rec = json.loads((out / "real_bench.json").read_text())
    # the detector's run-time defaults, nothing fixed by the bench
    assert rec["detector_config"] == DetectorConfig().to_dict() and rec["config_overrides"] == {}
    site = rec["sites"]["terrace-dev"]
    assert list(site["all"]["rows"]) == ["footpoint", "cardboard", "shipped", "cold"]
    assert list(site["test"]["rows"]) == ["cardboard", "shipped", "cold", "site"]
    for sec, n in (("all", 4), ("test", 2)):
        for r in site[sec]["rows"].values():
            assert r["n_frames"] == n and len(r["per_frame"]) == n
            assert r["fp"] == sum(r["fp_causes"].values())
            assert r["fn"] == sum(r["fn_causes"].values())
            assert r["tp"] + r["fn"] == r["n_gt"]
            # the phantom people are misses of every row: each row has pictures
            assert r["worst_frames"] and len(r["pictures"]) == len(r["worst_frames"])
            for f, p in zip(r["worst_frames"], r["pictures"], strict=True):
                assert p.endswith(f"diag_{f:05d}.png")
            assert (plots / "terrace-dev" / sec / "cardboard").is_dir()
    # the same ONNX as "site" and "shipped": the same figures, a zero-width interval
    test = site["test"]
    assert test["rows"]["site"]["per_frame"] == test["rows"]["shipped"]["per_frame"]
    assert test["moda_intervals"]["site-shipped"] == [0.0, 0.0, 0.0]
    assert set(test["moda_intervals"]) == {"site-cardboard", "site-shipped",
                                           "shipped-cardboard"}
    assert "DCHM, site-trained ONNX - DCHM, shipped ONNX: **+0.00 [+0.00, +0.00]**" in md
    assert md.count("| method | MODA | MODP | precision | recall |") == 2
    assert "FP ghost" in md and "FN unseen" in md and "ms / frame set" in md
    assert rec["sites"]["nowhere"] == {"skipped": str(tmp_path / "no")}
    assert "nowhere: skipped" in printed
    moda = test["rows"]["cardboard"]["moda"]
    assert f"| DCHM, cardboard depth | {moda:.1f} |" in printed
    # the cold-start row: online background (nothing registered), the rest batch
    assert {k: r["background"] for k, r in test["rows"].items()} == {
        "cardboard": "dataset", "shipped": "dataset", "cold": "online", "site": "dataset"}
    assert "| DCHM, shipped ONNX, cold start (online) |" in md
    for sec, frames in (("all", [0, 1, 2, 3]), ("test", [2, 3])):
        cold = site[sec]["cold_start"]
        assert (cold["head"], cold["window"]) == (10, 30) and set(cold["rows"]) == {
            "cold", "shipped"}
        for k, r in cold["rows"].items():
            rows = site[sec]["rows"][k]
            assert r["frames"] == frames and len(r["per_frame_moda"]) == len(frames)
            # fewer than 10 frame sets: both figures are the section's MODA
            assert r["moda_first_10"] == pytest.approx(rows["moda"])
            assert r["moda_first_30"] == pytest.approx(rows["moda"])
            assert r["per_frame_moda"] == pytest.approx(
                real_bench.per_frame_moda(rows["per_frame"]).tolist())
        pic = out / f"cold_start_terrace-dev_{sec}.png"
        assert cold["picture"] == pic.name and read_image(pic).shape[1] == 800
        assert f"per-frame MODA picture: `{pic.name}`" in md
        c, b = cold["rows"]["cold"], cold["rows"]["shipped"]
        assert (f"- cold start (online background): first {len(frames)} frame sets MODA "
                f"**{c['moda_first_10']:.1f}**, first {len(frames)} **{c['moda_first_30']:.1f}**"
                f"; batch background `dataset`: first {len(frames)} frame sets MODA "
                f"**{b['moda_first_10']:.1f}**") in md
    # sections without a cold row have no cold-start record
    assert rec["sites"]["nowhere"] == {"skipped": str(tmp_path / "no")}


def test_per_frame_moda_and_the_first_frame_sets() -> None:
    # [frame, TP, FP, FN, GT, 0, 0], frames out of order on purpose
    rows = [[10, 3, 1, 1, 4, 0, 0],     # 1 - 2/4 = 50 %
            [0, 4, 0, 0, 4, 0, 0],      # 100 %
            [5, 0, 3, 2, 2, 0, 0],      # 1 - 5/2 = -150 %
            [15, 0, 1, 0, 0, 0, 0]]     # no GT: undefined
    m = real_bench.per_frame_moda(rows)
    assert m[:3].tolist() == pytest.approx([50.0, 100.0, -150.0]) and np.isnan(m[3])
    # in frame order: frames 0, 5 -> 1 - 5/6; 0, 5, 10 -> 1 - 7/10; all: 1 - 8/10
    assert real_bench.moda_first(rows, 2) == pytest.approx(100 * (1 - 5 / 6))
    assert real_bench.moda_first(rows, 3) == pytest.approx(30.0)
    assert real_bench.moda_first(rows, 30) == pytest.approx(20.0)
    assert np.isnan(real_bench.moda_first([[15, 0, 1, 0, 0, 0, 0]], 10))
    recs = {"shipped": {"label": "batch", "background": "dataset", "per_frame": rows},
            "cold": {"label": "cold", "background": "online", "per_frame": rows[:2]}}
    s = real_bench.cold_start_summary(recs, head=2, window=3)
    assert s["rows"]["shipped"]["frames"] == [0, 5, 10]
    assert s["rows"]["shipped"]["per_frame_moda"] == pytest.approx([100.0, -150.0, 50.0])
    assert s["rows"]["shipped"]["moda_first_2"] == pytest.approx(100 * (1 - 5 / 6))
    assert s["rows"]["shipped"]["moda_first_3"] == pytest.approx(30.0)
    assert s["rows"]["cold"]["frames"] == [0, 10]
    assert s["rows"]["cold"]["moda_first_3"] == pytest.approx(100 * (1 - 2 / 8))
    # NaN (no GT) is null in the JSON record
    s = real_bench.cold_start_summary({"cold": {**recs["cold"], "per_frame": rows[3:]}})
    assert s["rows"]["cold"]["per_frame_moda"] == [None]
    assert s["rows"]["cold"]["moda_first_10"] is None
    assert json.loads(json.dumps(s)) == s


def test_cold_start_site_is_the_preset_written_once_with_shipped_and_cold(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from dchm.simulation import preset_config

    root = tmp_path / "cold"
    real_bench.ensure_preset_scene(root, "cold-start-tiny")
    meta = json.loads((root / "scene.json").read_text())
    assert meta["config"] == json.loads(json.dumps(preset_config("cold-start-tiny").to_dict()))
    assert (root / "background").is_dir() and len(list((root / "videos").glob("*.mkv"))) == 4
    stamp = (root / "scene.json").stat().st_mtime_ns
    real_bench.ensure_preset_scene(root, "cold-start-tiny")   # cached: not rewritten
    assert (root / "scene.json").stat().st_mtime_ns == stamp

    calls: list[tuple[str, str, str]] = []

    def fake_row(ds: Dataset, split: str, row: real_bench.Row, *a: object) -> dict:
        calls.append((split, row.key, row.background))
        pf = [[f, 6, 0, 0, 6, 0, 0] if row.background == "batch" else [f, 3, 0, 3, 6, 0, 0]
              for f in ds.annotated_frames]
        return {"label": row.label, "per_frame": pf, "wall_s": 0.0,
                "background": "dataset" if row.background == "batch" else row.background,
                "moda": 0.0, "modp": 0.0, "precision": 0.0, "recall": 0.0, "fp": 0, "fn": 0,
                "fp_causes": dict.fromkeys(real_bench.FP_CAUSES, 0),
                "fn_causes": dict.fromkeys(real_bench.FN_CAUSES, 0), "ms_detector": 0.0,
                "n_frames": len(pf), "frames_replayed": len(pf), "worst_frames": []}

    monkeypatch.setattr(real_bench, "run_row", fake_row)
    out = tmp_path / "out"
    assert real_bench.main(["--sites", f"cold-start={root}", "--cold-start-preset",
                            "cold-start-tiny", "--out", str(out)]) == 0
    assert (root / "scene.json").stat().st_mtime_ns == stamp
    assert calls == [("all", "shipped", "batch"), ("all", "cold", "online")]
    cold = json.loads((out / "real_bench.json").read_text())["sites"]["cold-start"]["all"]
    rows = cold["cold_start"]["rows"]
    assert rows["shipped"]["moda_first_10"] == 100.0 and rows["cold"]["moda_first_10"] == 50.0
    assert rows["cold"]["frames"] == list(range(12))
    assert (out / "cold_start_cold-start_all.png").is_file()
    md = (out / "real_bench.md").read_text()
    assert ("- cold start (online background): first 10 frame sets MODA **50.0**, first 12 "
            "**50.0**; batch background `dataset`: first 10 frame sets MODA **100.0**, "
            "first 12 **100.0**") in md


def test_bench_refuses_a_site_model_without_its_card(tmp_path: Path) -> None:
    lone = tmp_path / "site.onnx"
    shutil.copy(REPO / "models" / "dchm-depth.onnx", lone)
    with pytest.raises(SystemExit, match="card site.json"):
        real_bench.main(["--sites", "nowhere=/nonexistent", "--site-model", str(lone),
                         "--out", str(tmp_path)])


def _shared(name: str) -> Path:
    p = SHARED / name
    if not p.is_dir():
        pytest.skip(f"shared real data not found at {p}: the real-site checks need it")
    return p


def test_bench_default_sites_are_the_shared_real_data() -> None:
    sites = {s.name: s for s in real_bench.resolve_sites(
        ["terrace-dev", "multiviewx", "synthetic", "cold-start"], Path("syn"), Path("cs"))}
    assert sites["cold-start"].cold_start and sites["cold-start"].root == Path("cs")
    assert real_bench.resolve_sites(["cold-start"], Path("syn"))[0].root == (
        REPO / "out" / "scene-cold-start")
    assert sites["terrace-dev"].root == SHARED / "terrace-dev" and sites["terrace-dev"].test_section
    assert sites["multiviewx"].root == SHARED / "multiviewx-sample"
    assert sites["multiviewx"].annotation_offset == 1
    assert sites["synthetic"].synthetic and sites["synthetic"].root == Path("syn")


def test_gt_views_on_the_real_sites() -> None:
    mvx = Dataset.open(_shared("multiviewx-sample"), annotation_offset=1)
    ann = json.loads((mvx.root / "annotations_positions" / "00001.json").read_text())
    want = [sum(v["xmin"] != -1 for v in p["views"]) for p in ann]
    assert gt_views(mvx, [0])[0].tolist() == want   # image 0000 goes with 00001.json
    terrace = Dataset.open(_shared("terrace-dev"))
    test = [f for f in terrace.split("test") if f in set(terrace.annotated_frames)]
    assert len(test) == 60
    v = gt_views(terrace, test[:3])
    assert all(len(v[f]) == len(terrace.ground_truth(f)) for f in test[:3])
    assert all(((v[f] >= 0) & (v[f] <= 4)).all() for f in test[:3])
