"""Training benchmark: label-free training on a synthetic site, per-loop figures.

    python bench/train_bench.py [--out-dir /tmp/dchm_train_bench] [--loops 3] [--quick]

Generates a site (6 cameras, 20 people, 10 training frames + 10 test frames, seed 20261213,
used nowhere else), then prints per loop, for

* ``superpixel``: the full method (superpixel GS -> filtering -> fine-tuning -> compensation);
* ``pixel-wise``: the ablation without superpixels;
* ``untrained``: the randomly initialised network (no loop; test-split figures only);
* ``cardboard``: the cardboard depth baseline on the same masks (test-split figures only);

the valid pseudo-depth fraction, the pseudo-depth AbsRel against ground truth, the mean
cross-view misalignment of one person's points (metres, test split), test-split MODA with
the service's localisation (``dchm.pipeline.Detector``, background-subtraction masks), and
the timings: seconds per frame of GS optimisation and per loop, on this machine.
Ground truth is used for the figures only, never for training.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import platform
import shutil
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

SEED = 20261213


def _f(v, fmt: str = ".3f") -> str:
    return "n/a" if v is None or (isinstance(v, float) and not np.isfinite(v)) else format(v, fmt)


def row(method: str, rec: dict) -> str:
    return (f"{method:<11} {rec.get('loop', '-')!s:>4}  valid {_f(rec.get('valid_fraction'))}  "
            f"AbsRel {_f(rec.get('pseudo_absrel'))}  "
            f"misalign {_f(rec.get('misalignment_m'))} m  "
            f"netAbsRel {_f(rec.get('depth_absrel'))}  "
            f"MODA {_f(rec.get('moda'), '.2f')}  "
            f"GS {_f(rec.get('gs_seconds_per_frame'), '.1f')} s/frame  "
            f"loop {_f(rec.get('loop_seconds'), '.0f')} s")


def _same_scene(site: Path, want: dict) -> bool:
    """True when ``site`` already holds a generated scene with these settings."""
    try:
        have = json.loads((site / "scene.json").read_text())["config"]
    except (OSError, ValueError, KeyError):
        return False
    return all(have.get(k) == v for k, v in want.items())


def evaluate_provider(site: Path, test: tuple[int, int], depth, point_step: int) -> dict:
    """Test-split misalignment, depth AbsRel and MODA of a depth provider, same masks."""
    from dchm.datasets import Dataset
    from training.loop import evaluate_depth, fit_segmenter

    ds = Dataset.open(site, split=list(test))
    seg = fit_segmenter(ds, ds.split("train"))
    return evaluate_depth(ds, ds.split("test"), depth, seg, point_step=point_step)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out-dir", type=Path, default=Path("/tmp/dchm_train_bench"))
    ap.add_argument("--loops", type=int, default=3)
    ap.add_argument("--cameras", type=int, default=6)
    ap.add_argument("--people", type=int, default=20)
    ap.add_argument("--train-frames", type=int, default=10)
    ap.add_argument("--test-frames", type=int, default=10)
    ap.add_argument("--width", type=int, default=480)
    ap.add_argument("--height", type=int, default=270)
    ap.add_argument("--iterations", type=int, default=25, help="GS iterations per frame")
    ap.add_argument("--processing-width", type=int, default=240)
    ap.add_argument("--epochs", type=int, default=None,
                    help="fine-tuning epochs per loop (default: FinetuneConfig)")
    ap.add_argument("--device", default=None)
    ap.add_argument("--skip-ablation", action="store_true")
    ap.add_argument("--quick", action="store_true",
                    help="a smoke run: 3 cameras, 6 people, 3 + 1 frames, 1 loop")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    if args.quick:
        args.cameras, args.people, args.train_frames, args.test_frames = 3, 6, 3, 1
        args.loops, args.iterations, args.epochs = 1, 20, 2

    import torch

    from dchm.depth import CardboardDepth, OnnxDepth
    from dchm.simulation import SceneConfig, write_scene
    from training.config import TrainConfig
    from training.depthnet import DepthNet
    from training.export import export_onnx
    from training.loop import resolve_device, train

    dev = resolve_device(args.device)
    out = args.out_dir
    site = out / "site"
    n_frames = args.train_frames + args.test_frames
    test = (args.train_frames, n_frames - 1)
    t0 = time.perf_counter()
    scene_cfg = dict(cameras=args.cameras, people=args.people, frames=n_frames,
                     width=args.width, height=args.height, seed=SEED)
    if not _same_scene(site, scene_cfg):
        shutil.rmtree(site, ignore_errors=True)  # a scene of other settings: start over
        write_scene(site, SceneConfig(**scene_cfg))
    print(f"# site {site}: {args.cameras} cameras, {args.people} people, {args.train_frames} "
          f"train + {args.test_frames} test frames, {args.width}x{args.height}, seed {SEED} "
          f"({time.perf_counter() - t0:.0f} s)")
    print(f"# machine: {platform.processor() or platform.machine()}, torch "
          f"{torch.__version__}, {torch.get_num_threads()} threads, device {dev}")
    base = TrainConfig(seed=SEED % 1000, frames=args.train_frames)
    base = dataclasses.replace(
        base,
        gs=dataclasses.replace(base.gs, iterations=args.iterations,
                               processing_width=args.processing_width),
        finetune=(base.finetune if args.epochs is None
                  else dataclasses.replace(base.finetune, epochs=args.epochs)),
    )
    results: dict[str, list[dict]] = {}

    # Untrained network and cardboard baseline: test-split figures only.
    torch.manual_seed(base.seed)
    untrained = out / "untrained.onnx"
    export_onnx(DepthNet(base.net), untrained, {"training": {"loops": 0}})
    results["untrained"] = [evaluate_provider(site, test, OnnxDepth(untrained),
                                              base.metric_point_step)]
    print(row("untrained", results["untrained"][0]), flush=True)
    results["cardboard"] = [evaluate_provider(site, test, CardboardDepth(),
                                              base.metric_point_step)]
    print(row("cardboard", results["cardboard"][0]), flush=True)

    variants = [("superpixel", base)]
    if not args.skip_ablation:
        variants.append(("pixel-wise", dataclasses.replace(base, superpixels=False)))
    for name, cfg in variants:
        results[name] = []
        t_run = time.perf_counter()
        try:
            train(site, out / f"{name}.onnx", cfg, loops=args.loops, resume=False, device=dev,
                  work_dir=out / f"{name}.work", progress=False, test_frames=test,
                  command=f"bench/train_bench.py ({name})",
                  on_loop=lambda r, n=name: (results[n].append(r), print(row(n, r),
                                                                          flush=True)))
        except ValueError as exc:
            print(f"{name:<11} skipped: {exc}")
            continue
        print(f"# {name}: {time.perf_counter() - t_run:.0f} s total")

    sp = results.get("superpixel", [])
    if sp:
        v = [r["valid_fraction"] for r in sp]
        m = [r.get("misalignment_m") for r in sp]
        grows = all(b >= a for a, b in zip(v, v[1:], strict=False))
        print(f"# valid fraction grows loop over loop: {grows} {[round(x, 3) for x in v]}")
        print(f"# misalignment falls: {m[0] is not None and m[-1] is not None and m[-1] <= m[0]}"
              f" {[None if x is None else round(x, 3) for x in m]}")
        cb = results["cardboard"][0].get("moda")
        print(f"# trained MODA {_f(sp[-1].get('moda'), '.2f')} vs cardboard {_f(cb, '.2f')}: "
              f"beats cardboard = {cb is not None and sp[-1].get('moda', -1e9) > cb}")
    (out / "results.json").write_text(json.dumps(results, indent=1, default=str))
    print(f"# wrote {out / 'results.json'} ({time.perf_counter() - t0:.0f} s in all)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
