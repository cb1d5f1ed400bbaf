"""Training benchmark: label-free training on a synthetic site, per-loop figures.

    python bench/train_bench.py [--out-dir /tmp/dchm_train_bench] [--loops 3] [--quick]
    python bench/train_bench.py --out-dir DIR --reevaluate   # re-score DIR's trained loops

Generates a site (6 cameras, 20 people, 10 training frames + 30 test frames, seed 20261213,
used nowhere else), then prints per loop, for

* ``superpixel``: the full method (superpixel GS -> filtering -> fine-tuning -> compensation);
* ``pixel-wise``: the ablation without superpixels;
* ``untrained``: the randomly initialised network, one row per initialisation seed (no loop;
  test-split figures only): their spread is how much MODA moves without any learning;
* ``cardboard``: the cardboard depth baseline on the same masks (test-split figures only);

the valid pseudo-depth fraction, the pseudo-depth AbsRel against ground truth, the mean
cross-view misalignment of one person's points (metres, test split), test-split MODA with
the service's localisation (``dchm.pipeline.Detector``, background-subtraction masks), and
the timings: seconds per frame of GS optimisation and per loop, on this machine.
Ground truth is used for the figures only, never for training.

MODA is the detector's with the service's defaults, which include the consistency gate
(``dchm.consistency``: per mask, cardboard depth where the other views confirm it better
than the network's); ``noGate`` is the same network with the gate off, so that the network
alone and the gate's share can be told apart. ``--reevaluate`` re-scores the loops already
trained in ``--out-dir`` (``*.work/loop{k}.onnx``, training figures from their
``log.json``) with the current detector, without training again.

The closing checks compare on the same test frames, with a 95 % paired bootstrap interval
over test frames (the same resampled frames for both sides), for misalignment (mean over
view pairs) and MODA.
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
import warnings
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
            f"noGate {_f(rec.get('moda_nogate'), '.2f')}  "
            f"GS {_f(rec.get('gs_seconds_per_frame'), '.1f')} s/frame  "
            f"loop {_f(rec.get('loop_seconds'), '.0f')} s")


def _same_scene(site: Path, want: dict) -> bool:
    """True when ``site`` already holds a generated scene with these settings."""
    try:
        have = json.loads((site / "scene.json").read_text())["config"]
    except (OSError, ValueError, KeyError):
        return False
    return all(have.get(k) == v for k, v in want.items())


def _totals(rows: np.ndarray) -> tuple[float, float]:
    """(MODA %, misalignment m) of per-frame rows [frame, TP, FP, FN, GT, mis_sum, pairs]."""
    tp, fp, fn, gt, ms, mp = rows[:, 1:7].sum(0)
    moda = 100.0 * (1.0 - (fn + fp) / gt) if gt else float("nan")
    return moda, (ms / mp if mp else float("nan"))


def paired_ci(a: dict, b: dict, n_boot: int = 2000, seed: int = 0) -> dict[str, tuple]:
    """Differences a - b of MODA and misalignment with 95 % paired bootstrap intervals.

    a, b: records with ``per_frame`` rows over the same frames. Returns
    ``{"moda": (diff, lo, hi), "misalignment_m": (diff, lo, hi)}``.
    """
    ra = np.asarray(a["per_frame"], float)
    rb = np.asarray(b["per_frame"], float)
    if ra.shape != rb.shape or not np.array_equal(ra[:, 0], rb[:, 0]):
        raise ValueError("paired_ci: the two records are not over the same frames")
    rng = np.random.default_rng(seed)
    full = np.subtract(_totals(ra), _totals(rb))
    boots = np.array([np.subtract(_totals(ra[i]), _totals(rb[i]))
                      for i in rng.integers(0, len(ra), (n_boot, len(ra)))])
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN: no pairs anywhere
        lo, hi = np.nanpercentile(boots, [2.5, 97.5], axis=0)
    return {"moda": (full[0], lo[0], hi[0]), "misalignment_m": (full[1], lo[1], hi[1])}


def _ci(t: tuple, fmt: str) -> str:
    return f"{t[0]:+{fmt}} [{t[1]:+{fmt}}, {t[2]:+{fmt}}]"


def evaluate_provider(site: Path, test: tuple[int, int], depth, point_step: int,
                      *, gate_off: bool = True) -> dict:
    """Test-split misalignment, depth AbsRel and MODA of a depth provider, same masks.

    With ``gate_off``, also ``moda_nogate`` / ``per_frame_nogate``: MODA with the
    detector's consistency gate switched off.
    """
    from dchm.config import DepthConfig, DetectorConfig
    from dchm.datasets import Dataset
    from training.loop import evaluate_depth, evaluate_moda, fit_segmenter

    ds = Dataset.open(site, split=list(test))
    seg = fit_segmenter(ds, ds.split("train"))
    out = evaluate_depth(ds, ds.split("test"), depth, seg, point_step=point_step)
    if gate_off:
        off = DetectorConfig(depth=DepthConfig(consistency_gate=False))
        r = evaluate_moda(ds, ds.split("test"), depth, seg, detector_config=off)
        out["moda_nogate"] = r["moda"]
        out["per_frame_nogate"] = [row + out["per_frame"][i][5:]
                                   for i, row in enumerate(r["per_frame"])]
    return out


def _nogate(rec: dict) -> dict:
    """The record's gate-off MODA as a record paired_ci reads."""
    return {"per_frame": rec["per_frame_nogate"]}


TRAINING_FIELDS = ("loop", "frames", "device", "valid_fraction", "pseudo_absrel",
                   "gs_seconds_per_frame", "seed_gate_switched", "finetune_lr", "finetune",
                   "finetune_seconds", "compensation_added", "compensation_seconds",
                   "loop_seconds")


def report(results: dict[str, list[dict]]) -> None:
    """The closing checks: loop-over-loop trends and paired intervals against baselines."""
    sp = results.get("superpixel", [])
    if not sp:
        return
    v = [r["valid_fraction"] for r in sp]
    m = [r.get("misalignment_m") for r in sp]
    grows = all(b >= a for a, b in zip(v, v[1:], strict=False))
    print(f"# valid fraction grows loop over loop: {grows} {[round(x, 3) for x in v]}")
    falls = all(x is not None for x in m) and all(
        b <= a for a, b in zip(m, m[1:], strict=False))
    print(f"# misalignment falls loop over loop: {falls} "
          f"{[None if x is None else round(x, 3) for x in m]}")
    cb = results["cardboard"][0]
    un = [r.get("moda") for r in results["untrained"]]
    print(f"# trained MODA {_f(sp[-1].get('moda'), '.2f')} vs cardboard "
          f"{_f(cb.get('moda'), '.2f')}: beats cardboard = "
          f"{sp[-1].get('moda', -1e9) > cb.get('moda', 1e9)}; untrained "
          f"{[round(x, 2) for x in un]}")
    if not (sp[-1].get("per_frame") and cb.get("per_frame")):
        return
    vs_cb = paired_ci(sp[-1], cb)
    vs_first = paired_ci(sp[-1], sp[0])
    vs_un = paired_ci(sp[-1], results["untrained"][0])
    print(f"# last loop - cardboard: MODA {_ci(vs_cb['moda'], '.2f')}, misalignment "
          f"{_ci(vs_cb['misalignment_m'], '.3f')} m (95 % paired bootstrap over frames)")
    print(f"# last loop - untrained s0: MODA {_ci(vs_un['moda'], '.2f')}, misalignment "
          f"{_ci(vs_un['misalignment_m'], '.3f')} m")
    print(f"# last loop - loop 1: MODA {_ci(vs_first['moda'], '.2f')}, misalignment "
          f"{_ci(vs_first['misalignment_m'], '.3f')} m")
    if sp[-1].get("per_frame_nogate"):
        ng = _nogate(sp[-1])
        print(f"# last loop, gate off - cardboard: MODA {_ci(paired_ci(ng, cb)['moda'], '.2f')}")
        print(f"# last loop, gate on - gate off: MODA "
              f"{_ci(paired_ci(sp[-1], ng)['moda'], '.2f')} "
              f"({sp[-1].get('gate_switched', 0)} masks switched to cardboard)")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out-dir", type=Path, default=Path("/tmp/dchm_train_bench"))
    ap.add_argument("--loops", type=int, default=3)
    ap.add_argument("--seed", type=int, default=SEED,
                    help="site seed (training seeds follow it; default: the bench's site)")
    ap.add_argument("--cameras", type=int, default=6)
    ap.add_argument("--people", type=int, default=20)
    ap.add_argument("--train-frames", type=int, default=10)
    ap.add_argument("--test-frames", type=int, default=30)
    ap.add_argument("--width", type=int, default=480)
    ap.add_argument("--height", type=int, default=270)
    ap.add_argument("--iterations", type=int, default=25, help="GS iterations per frame")
    ap.add_argument("--processing-width", type=int, default=240)
    ap.add_argument("--epochs", type=int, default=None,
                    help="fine-tuning epochs per loop (default: FinetuneConfig)")
    ap.add_argument("--loop-lr-decay", type=float, default=None,
                    help="learning-rate factor per loop (default: TrainConfig)")
    ap.add_argument("--seed-gate-margin", type=float, default=None,
                    help="consistency-gate margin of the GS seeds (default: TrainConfig, off)")
    ap.add_argument("--untrained-seeds", type=int, default=3,
                    help="random initialisations of the untrained network to evaluate")
    ap.add_argument("--device", default=None)
    ap.add_argument("--skip-ablation", action="store_true")
    ap.add_argument("--only-ablation", action="store_true",
                    help="train only the pixel-wise ablation (baselines are still evaluated)")
    ap.add_argument("--reevaluate", action="store_true",
                    help="re-score the loops already trained in --out-dir; no training")
    ap.add_argument("--quick", action="store_true",
                    help="a smoke run: 3 cameras, 6 people, 3 + 1 frames, 1 loop")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    if args.quick:
        args.cameras, args.people, args.train_frames, args.test_frames = 3, 6, 3, 1
        args.loops, args.iterations, args.epochs = 1, 20, 2
        args.untrained_seeds = 1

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
                     width=args.width, height=args.height, seed=args.seed)
    if args.reevaluate and not _same_scene(site, scene_cfg):
        print(f"--reevaluate: {site} holds no scene of these settings (train first)",
              file=sys.stderr)
        return 2
    if not _same_scene(site, scene_cfg):
        shutil.rmtree(site, ignore_errors=True)  # a scene of other settings: start over
        write_scene(site, SceneConfig(**scene_cfg))
    print(f"# site {site}: {args.cameras} cameras, {args.people} people, {args.train_frames} "
          f"train + {args.test_frames} test frames, {args.width}x{args.height}, seed {args.seed} "
          f"({time.perf_counter() - t0:.0f} s)")
    print(f"# machine: {platform.processor() or platform.machine()}, torch "
          f"{torch.__version__}, {torch.get_num_threads()} threads, device {dev}")
    base = TrainConfig(seed=args.seed % 1000, frames=args.train_frames)
    base = dataclasses.replace(
        base,
        gs=dataclasses.replace(base.gs, iterations=args.iterations,
                               processing_width=args.processing_width),
        finetune=(base.finetune if args.epochs is None
                  else dataclasses.replace(base.finetune, epochs=args.epochs)),
    )
    if args.loop_lr_decay is not None:
        base = dataclasses.replace(base, loop_lr_decay=args.loop_lr_decay)
    if args.seed_gate_margin is not None:
        base = dataclasses.replace(base, seed_gate_margin=args.seed_gate_margin)
    print(f"# fine-tuning: {base.finetune.epochs} epochs per loop, lr {base.finetune.lr:g}, "
          f"loop_lr_decay {base.loop_lr_decay:g}, seed gate margin {base.seed_gate_margin}")
    results: dict[str, list[dict]] = {}

    # Untrained network (several initialisations; the first is the one training starts
    # from) and cardboard baseline: test-split figures only.
    results["untrained"] = []
    for i in range(args.untrained_seeds):
        torch.manual_seed(base.seed + i)
        untrained = out / f"untrained{i}.onnx"
        export_onnx(DepthNet(base.net), untrained, {"training": {"loops": 0, "seed": i}})
        results["untrained"].append(dict(evaluate_provider(site, test, OnnxDepth(untrained),
                                                           base.metric_point_step), loop=f"s{i}"))
        print(row("untrained", results["untrained"][-1]), flush=True)
    results["cardboard"] = [evaluate_provider(site, test, CardboardDepth(),
                                              base.metric_point_step, gate_off=False)]
    print(row("cardboard", results["cardboard"][0]), flush=True)

    variants = [] if args.only_ablation else [("superpixel", base)]
    if not args.skip_ablation:
        variants.append(("pixel-wise", dataclasses.replace(base, superpixels=False)))
    for name, cfg in variants:
        results[name] = []
        work = out / f"{name}.work"

        def scored(rec: dict, name: str = name, work: Path = work) -> dict:
            """The training record with test figures of the current detector (gate on and
            off) of that loop's exported network."""
            ev = evaluate_provider(site, test, OnnxDepth(work / f"loop{rec['loop']}.onnx"),
                                   base.metric_point_step)
            full = {k: rec[k] for k in TRAINING_FIELDS if k in rec}
            full.update(ev)
            results[name].append(full)
            print(row(name, full), flush=True)
            return full

        if args.reevaluate:
            try:
                recs = json.loads((work / "log.json").read_text())["loops"]
            except (OSError, ValueError, KeyError) as exc:
                print(f"{name:<11} skipped: {work / 'log.json'}: {exc}")
                continue
            for rec in recs:
                scored(rec)
            continue
        t_run = time.perf_counter()
        try:
            train(site, out / f"{name}.onnx", cfg, loops=args.loops, resume=False, device=dev,
                  work_dir=work, progress=False, test_frames=test, evaluate=False,
                  command=f"bench/train_bench.py ({name})", on_loop=scored)
        except ValueError as exc:
            print(f"{name:<11} skipped: {exc}")
            continue
        print(f"# {name}: {time.perf_counter() - t_run:.0f} s total")

    report(results)
    (out / "results.json").write_text(json.dumps(results, indent=1, default=str))
    print(f"# wrote {out / 'results.json'} ({time.perf_counter() - t0:.0f} s in all)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
