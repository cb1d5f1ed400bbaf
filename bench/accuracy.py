"""Accuracy table: DCHM localisation vs the foot-point baseline, on a held-out synthetic
scene and on the MultiviewX sample.

    python bench/accuracy.py [--frames 20] [--seed 20261213] [--onnx models/X.onnx]
                             [--out bench/results] [--realism] [--groups]

Synthetic scene (7 cameras, 30 people, seed 20261213; the shipped model never trained on it):
rows = foot-point baseline, cardboard depth, ONNX depth (when a model exists), oracle depth;
each with background segmentation (fitted on the scene's empty ``background/`` frames) and
with given (ground-truth) masks. Columns = MODA, MODP, precision, recall (0.5 m, MVDet
protocol) plus the mean detector time per frame set. Then the same rows (background
segmentation only; there are no GT masks or depth) on the MultiviewX sample, with the
background = per-camera consensus of its 10 frames (as ``dchm replay`` seeds it) and
``annotation_offset=1``.

The table is printed as markdown and written to ``OUT/accuracy.md`` (+ ``accuracy.json``).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def _display_path(path: Path) -> str:
    """A path as recorded in results: relative to the repository when inside it."""
    p = Path(path).resolve()
    return str(p.relative_to(REPO)) if p.is_relative_to(REPO) else p.name
sys.path.insert(0, str(REPO))

from dchm.config import DetectorConfig  # noqa: E402
from dchm.datasets import Dataset  # noqa: E402
from dchm.depth import CardboardDepth, OnnxDepth  # noqa: E402
from dchm.evaluation import evaluate_mod  # noqa: E402
from dchm.pipeline import Detector  # noqa: E402
from dchm.segmentation import BackgroundSegmenter  # noqa: E402

log = logging.getLogger("bench.accuracy")

DEPTHS = ("footpoint", "cardboard", "onnx", "oracle")
SEGS = ("background", "given")
LABEL = {"footpoint": "foot-point baseline", "cardboard": "DCHM, cardboard depth",
         "onnx": "DCHM, ONNX depth", "oracle": "DCHM, oracle depth"}


def find_model(arg: str | None) -> Path | None:
    """The ONNX depth model to bench: ``--onnx``, else the newest ``models/*.onnx`` with a
    card beside it, else None."""
    if arg:
        p = Path(arg)
        if not p.is_file():
            raise SystemExit(f"accuracy: --onnx {p} does not exist")
        return p
    from dchm.models import is_depth_card

    cands = [p for p in (REPO / "models").glob("*.onnx")
             if p.with_suffix(".json").is_file() and is_depth_card(p.with_suffix(".json"))]
    return max(cands, key=lambda p: p.stat().st_mtime) if cands else None


#: The ``--realism`` switches of the generator: cast shadows, exposure jitter, sensor noise,
#: JPEG artefacts.
REALISM = {"shadows": True, "exposure_jitter": 0.15, "noise_sigma": 3.0, "jpeg_quality": 85}
#: The ``--groups`` switch: people walk in dense clusters (merged blobs in every view).
GROUPS = {"groups": True}
_EXTRA_KEYS = (*REALISM, *GROUPS)


def cached_scene_config(root: Path) -> dict:
    """The generator config recorded in ``root/scene.json`` ({} when absent or unreadable)."""
    try:
        return json.loads((root / "scene.json").read_text()).get("config", {})
    except (OSError, json.JSONDecodeError):
        return {}


def ensure_scene(root: Path, frames: int, seed: int, width: int, height: int,
                 extra: dict | None = None) -> Path:
    """Generate the bench scene unless ``root`` already holds one with these settings."""
    from dchm.simulation import SceneConfig, write_scene

    cfg = SceneConfig(cameras=7, people=30, frames=frames, width=width, height=height,
                      seed=seed, **(extra or {}))
    meta = root / "scene.json"
    if meta.is_file():
        old = cached_scene_config(root)
        want = cfg.to_dict()
        if all(old.get(k) == want[k] for k in ("cameras", "people", "frames", "width",
                                                "height", "seed", *_EXTRA_KEYS)):
            return root
    log.info("generating the bench scene in %s (seed %d, %d frames)", root, seed, frames)
    write_scene(root, cfg, overwrite=True)
    return root


def make_detectors(ds: Dataset, backgrounds: dict[str, np.ndarray], model: Path | None,
                   config: DetectorConfig, rows: list[tuple[str, str]]
                   ) -> dict[tuple[str, str], Detector]:
    seg = BackgroundSegmenter(config.segmentation).fit(backgrounds)
    onnx = OnnxDepth(model, config.depth) if model is not None else None
    dets = {}
    for depth, segk in rows:
        cfg = config.replace(method="footpoint" if depth == "footpoint" else "dchm")
        provider = onnx if depth == "onnx" else CardboardDepth(cfg.depth)
        dets[(depth, segk)] = Detector(ds.calibration, cfg, segmenter=seg, depth=provider)
    return dets


def run_rows(ds: Dataset, frames: list[int], dets: dict[tuple[str, str], Detector]
             ) -> dict[tuple[str, str], dict]:
    preds: dict[tuple[str, str], list[list[float]]] = {k: [] for k in dets}
    times: dict[tuple[str, str], list[float]] = {k: [] for k in dets}
    gt: list[list[float]] = []
    for i, f in enumerate(frames):
        fs = ds.load_frame(f)
        gt += [[f, x, y] for x, y in ds.ground_truth(f).positions]
        for (depth, segk), det in dets.items():
            masks = fs.masks if segk == "given" else None
            depths = fs.depths if depth == "oracle" else None
            res = det.detect(fs.images, masks=masks, depths=depths)
            preds[(depth, segk)] += [[f, d.x, d.y] for d in res.detections]
            times[(depth, segk)].append(res.timings_ms["total"])
        log.info("frame %d (%d/%d) done", f, i + 1, len(frames))
    gt_rows = np.array(gt, np.float64).reshape(-1, 3)
    out = {}
    for k in dets:
        r = evaluate_mod(gt_rows, np.array(preds[k], np.float64).reshape(-1, 3), frames=frames)
        out[k] = {**r.as_dict(), "ms_per_frame": float(np.mean(times[k]))}
    return out


def table(title: str, results: dict[tuple[str, str], dict]) -> str:
    lines = [f"**{title}**", "",
             "| method | segmentation | MODA | MODP | precision | recall | ms / frame set |",
             "| --- | --- | ---: | ---: | ---: | ---: | ---: |"]
    for depth in DEPTHS:
        for segk in SEGS:
            r = results.get((depth, segk))
            if r is None:
                continue
            lines.append(f"| {LABEL[depth]} | {segk} | {r['moda']:.1f} | {r['modp']:.1f} | "
                         f"{r['precision']:.1f} | {r['recall']:.1f} | {r['ms_per_frame']:.0f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=20, help="synthetic frame sets (>= 20)")
    ap.add_argument("--seed", type=int, default=20261213, help="held-out scene seed")
    ap.add_argument("--width", type=int, default=960)
    ap.add_argument("--height", type=int, default=540)
    ap.add_argument("--onnx", default=None, help="ONNX depth model (default: newest in models/)")
    ap.add_argument("--out", default=str(REPO / "bench" / "results"))
    ap.add_argument("--scene", default=None,
                    help="scene folder (default out/scene-SEED in the repo, git-ignored)")
    ap.add_argument("--multiviewx", default=str(REPO.parent / "shared" / "data" /
                                                "multiviewx-sample"))
    ap.add_argument("--skip-multiviewx", action="store_true")
    ap.add_argument("--realism", action="store_true",
                    help="also bench the same scene with shadows, exposure jitter, noise, JPEG")
    ap.add_argument("--groups", action="store_true",
                    help="also bench the same seed with people walking in dense groups")
    ap.add_argument("--config", default=None, help="DetectorConfig overrides: a .json / "
                    ".yaml file or inline JSON")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    from dchm.configfile import load_config_arg

    config = DetectorConfig.from_dict(load_config_arg(args.config) or None)
    model = find_model(args.onnx)
    depths = [d for d in DEPTHS if d != "onnx" or model is not None]
    t0 = time.perf_counter()

    scene = ensure_scene(Path(args.scene) if args.scene else REPO / "out" / f"scene-{args.seed}",
                         args.frames, args.seed, args.width, args.height)
    ds = Dataset.open(scene)
    bgs = ds.backgrounds()
    if bgs is None:
        raise SystemExit(f"accuracy: {scene} has no background/ folder")
    rows = [(d, s) for d in depths for s in SEGS]
    syn = run_rows(ds, ds.frames, make_detectors(ds, bgs, model, config, rows))
    parts = [table(f"Synthetic scene, seed {args.seed}: 7 cameras, 30 people, "
                   f"{len(ds.frames)} frame sets, {args.width}x{args.height}", syn)]
    record: dict = {"synthetic": {f"{d}/{s}": v for (d, s), v in syn.items()},
                    "seed": args.seed, "model": _display_path(model) if model else None,
                    "config": config.to_dict()}

    extras = [("realism", REALISM, "The same scene with cast shadows, exposure jitter 15 %, "
               "sensor noise 3 grey levels and JPEG q85")] if args.realism else []
    if args.groups:
        extras.append(("groups", GROUPS, f"Seed {args.seed} with people walking in dense "
                       "groups of 2-5, 0.6 m apart"))
    for key, extra, title in extras:
        xscene = ensure_scene(REPO / "out" / f"scene-{args.seed}-{key}", args.frames,
                              args.seed, args.width, args.height, extra)
        xds = Dataset.open(xscene)
        xres = run_rows(xds, xds.frames, make_detectors(xds, xds.backgrounds() or {}, model,
                                                        config, rows))
        parts.append(table(title, xres))
        record[key] = {f"{d}/{s}": v for (d, s), v in xres.items()}

    mvx_path = Path(args.multiviewx)
    if not args.skip_multiviewx and mvx_path.is_dir():
        mds = Dataset.open(mvx_path, annotation_offset=1)
        frames = [f for f in mds.frames if _has_gt(mds, f)]
        from service.replay import footage_backgrounds

        stacks = footage_backgrounds(mds, mds.frames)   # as `dchm replay` seeds it
        mrows = [(d, "background") for d in depths if d != "oracle"]
        mvx = run_rows(mds, frames, make_detectors(mds, stacks, model, config, mrows))
        parts.append(table(f"MultiviewX sample: 6 cameras, {len(frames)} frame sets, "
                           "1920x1080, background = consensus of its frames", mvx))
        record["multiviewx"] = {f"{d}/{s}": v for (d, s), v in mvx.items()}

    text = "\n\n".join(parts) + "\n"
    print(text)
    (out / "accuracy.md").write_text(text)
    (out / "accuracy.json").write_text(json.dumps(record, indent=1))
    log.info("done in %.0f s; wrote %s", time.perf_counter() - t0, out / "accuracy.md")
    return 0


def _has_gt(ds: Dataset, frame: int) -> bool:
    try:
        ds.ground_truth(frame)
    except (ValueError, FileNotFoundError):
        return False
    return True


if __name__ == "__main__":
    raise SystemExit(main())
