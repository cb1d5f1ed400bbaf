"""``dchm train``: label-free training of the depth network on a dataset folder."""

from __future__ import annotations

import argparse
import shlex
import sys

HELP = ("train the depth network label-free (GS pseudo-depth -> filtering -> fine-tuning -> "
        "compensation, --loops times) and export ONNX + model card")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--dataset", required=True, metavar="DIR", help="dataset folder")
    p.add_argument("--out", required=True, metavar="MODEL.onnx",
                   help="output ONNX file (its model card MODEL.json is written beside it)")
    p.add_argument("--loops", type=int, default=3, help="training loops (paper: 3)")
    p.add_argument("--work", metavar="DIR", default=None,
                   help="checkpoints and logs (default MODEL.work/ beside --out)")
    p.add_argument("--frames", type=int, default=0,
                   help="use at most N training-split frames (0 = all)")
    p.add_argument("--eval-frames", type=int, default=0,
                   help="score at most N test-split frames per loop (0 = all)")
    p.add_argument("--epochs", type=int, default=None, help="fine-tuning epochs per loop")
    p.add_argument("--loop-lr-decay", type=float, default=None, metavar="F",
                   help="loop k fine-tunes at lr * F**(k-1) (default 1: no decay)")
    p.add_argument("--seed-gate-margin", type=float, default=None, metavar="F",
                   help="pass the network depth that seeds GS through the consistency "
                        "gate with this margin (default: off)")
    p.add_argument("--iterations", type=int, default=None, help="GS iterations per frame")
    p.add_argument("--processing-width", type=int, default=None,
                   help="GS processing width in pixels")
    p.add_argument("--input-size", type=int, nargs=2, default=None, metavar=("H", "W"),
                   help="network input size (each divisible by 8)")
    p.add_argument("--device", default=None, help="cpu | cuda | cuda:N (default: CUDA if any)")
    p.add_argument("--seed", type=int, default=0, help="random seed")
    p.add_argument("--backbone", default=None, metavar="CKPT",
                   help="start from a user checkpoint (DepthNet state_dict or TorchScript)")
    p.add_argument("--no-superpixels", action="store_true",
                   help="pixel-wise GS ablation (no superpixel initialisation)")
    p.add_argument("--no-compensation", action="store_true", help="skip detection compensation")
    p.add_argument("--paper-first-loop", action="store_true",
                   help="loop 1 GS samples whole rays (the paper) instead of starting from "
                        "the untrained network's (cardboard prior) depth")
    p.add_argument("--no-eval", action="store_true", help="skip the per-loop test-split metrics")
    p.add_argument("--resume", action=argparse.BooleanOptionalAction, default=True,
                   help="continue from the last checkpoint in the work folder (default on)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    try:
        import torch  # noqa: F401
    except ImportError:
        print("dchm train: torch is not installed; install the training extra: "
              "pip install -e '.[training]'", file=sys.stderr)
        return 2
    import dataclasses

    from training.config import TrainConfig
    from training.loop import train

    cfg = TrainConfig(frames=args.frames, eval_frames=args.eval_frames, seed=args.seed,
                      superpixels=not args.no_superpixels,
                      compensation=not args.no_compensation, backbone=args.backbone,
                      init_from_network_first_loop=not args.paper_first_loop)
    if args.loop_lr_decay is not None:
        cfg = dataclasses.replace(cfg, loop_lr_decay=args.loop_lr_decay)
    if args.seed_gate_margin is not None:
        cfg = dataclasses.replace(cfg, seed_gate_margin=args.seed_gate_margin)
    if args.epochs is not None:
        cfg = dataclasses.replace(cfg, finetune=dataclasses.replace(cfg.finetune,
                                                                    epochs=args.epochs))
    gs_changes = {}
    if args.iterations is not None:
        gs_changes["iterations"] = args.iterations
    if args.processing_width is not None:
        gs_changes["processing_width"] = args.processing_width
    if gs_changes:
        cfg = dataclasses.replace(cfg, gs=dataclasses.replace(cfg.gs, **gs_changes))
    if args.input_size is not None:
        h, w = args.input_size
        cfg = dataclasses.replace(cfg, net=dataclasses.replace(cfg.net, input_height=h,
                                                               input_width=w))
    command = "dchm train " + " ".join(shlex.quote(a) for a in sys.argv[2:]) \
        if len(sys.argv) > 1 and sys.argv[1] == "train" else None
    rep = train(args.dataset, args.out, cfg, loops=args.loops, resume=args.resume,
                device=args.device, work_dir=args.work, progress=not args.no_progress,
                command=command or _command(args), evaluate=not args.no_eval)
    for r in rep.loops:
        moda = r.get("moda")
        absrel = r.get("pseudo_absrel")
        mis = r.get("misalignment_m")
        print(f"loop {r['loop']}: valid pseudo-depth {r['valid_fraction']:.3f}  "
              f"AbsRel {'n/a' if absrel is None else f'{absrel:.3f}'}  "
              f"misalignment {'n/a' if mis is None else f'{mis:.3f}'} m  "
              f"MODA {'n/a' if moda is None else f'{moda:.2f}'}  "
              f"(+{r.get('compensation_added', 0)} masks, {r['loop_seconds']:.1f} s)")
    print(f"wrote {rep.model_path} and {rep.card_path}")
    return 0


def _command(args: argparse.Namespace) -> str:
    parts = ["dchm", "train", "--dataset", str(args.dataset), "--out", str(args.out),
             "--loops", str(args.loops), "--seed", str(args.seed)]
    for flag, val in (("--frames", args.frames), ("--eval-frames", args.eval_frames),
                      ("--epochs", args.epochs), ("--loop-lr-decay", args.loop_lr_decay),
                      ("--seed-gate-margin", args.seed_gate_margin),
                      ("--iterations", args.iterations),
                      ("--processing-width", args.processing_width), ("--device", args.device),
                      ("--work", args.work), ("--backbone", args.backbone)):
        if val:
            parts += [flag, str(val)]
    if args.input_size:
        parts += ["--input-size", *map(str, args.input_size)]
    for flag, on in (("--no-superpixels", args.no_superpixels),
                     ("--no-compensation", args.no_compensation), ("--no-eval", args.no_eval)):
        if on:
            parts.append(flag)
    return " ".join(shlex.quote(p) for p in parts)
