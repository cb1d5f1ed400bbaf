"""``dchm train``: label-free training of the depth network on a dataset folder.

Settings come from :class:`training.config.TrainConfig`'s defaults, then ``--config FILE``
(a JSON object of its fields), then the flags given on the command line. The model card
records the command as parsed, every flag that differs from its default, so the recorded
command remakes the model.
"""

from __future__ import annotations

import argparse
import dataclasses
import shlex
import sys
from typing import Any

HELP = ("train the depth network label-free (GS pseudo-depth -> filtering -> fine-tuning -> "
        "compensation, --loops times) and export ONNX + model card")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--dataset", required=True, metavar="DIR", help="dataset folder")
    p.add_argument("--out", required=True, metavar="MODEL.onnx",
                   help="output ONNX file (its model card MODEL.json is written beside it)")
    p.add_argument("--config", default=None, metavar="FILE|JSON",
                   help="TrainConfig fields: a .json / .yaml file or inline JSON (nested "
                        'sections as objects, e.g. \'{"frames": 8, "gs": {"iterations": 20}}\'; '
                        "`dchm config --training` prints them all); flags given override it")
    p.add_argument("--loops", type=int, default=3, help="training loops (paper: 3)")
    p.add_argument("--work", metavar="DIR", default=None,
                   help="checkpoints and logs (default: beside the model folder, "
                        "models/site.onnx -> models.work/site/)")
    p.add_argument("--frames", type=int, default=None,
                   help="use at most N training-split frames, evenly spaced (0 = all; "
                        "default 16)")
    p.add_argument("--eval-frames", type=int, default=None,
                   help="score at most N test-split frames per loop (0 = all, the default)")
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
                   help="network input size (each divisible by 8; default: the cameras' "
                        "aspect within 160x288's pixels)")
    p.add_argument("--device", default=None, help="cpu | cuda | cuda:N (default: CUDA if any)")
    p.add_argument("--seed", type=int, default=None, help="random seed (default 0)")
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


def build_config(args: argparse.Namespace) -> Any:
    """TrainConfig: defaults <- ``--config FILE`` <- the flags given."""
    from training.config import TrainConfig, train_config_from_dict

    cfg = TrainConfig()
    if args.config is not None:
        from dchm.configfile import load_config_arg

        cfg = train_config_from_dict(load_config_arg(args.config), where=f"--config {args.config}")
    top: dict[str, Any] = {}
    for name, val in (("frames", args.frames), ("eval_frames", args.eval_frames),
                      ("seed", args.seed), ("backbone", args.backbone),
                      ("loop_lr_decay", args.loop_lr_decay),
                      ("seed_gate_margin", args.seed_gate_margin)):
        if val is not None:
            top[name] = val
    if args.no_superpixels:
        top["superpixels"] = False
    if args.no_compensation:
        top["compensation"] = False
    if args.paper_first_loop:
        top["init_from_network_first_loop"] = False
    if args.epochs is not None:
        top["finetune"] = dataclasses.replace(cfg.finetune, epochs=args.epochs)
    gs_changes = {k: v for k, v in (("iterations", args.iterations),
                                    ("processing_width", args.processing_width))
                  if v is not None}
    if gs_changes:
        top["gs"] = dataclasses.replace(cfg.gs, **gs_changes)
    if args.input_size is not None:
        h, w = args.input_size
        top["net"] = dataclasses.replace(cfg.net, input_height=h, input_width=w)
        top["auto_input_size"] = False
    return dataclasses.replace(cfg, **top) if top else cfg


def recorded_command(args: argparse.Namespace) -> str:
    """``dchm train`` with every argument that differs from its default, in the parser's
    order (so flags such as ``--paper-first-loop`` and ``--no-resume`` are never lost)."""
    parser = argparse.ArgumentParser(add_help=False)
    add_arguments(parser)
    parts = ["dchm", "train"]
    for act in parser._actions:
        val = getattr(args, act.dest, act.default)
        if val == act.default or not act.option_strings:
            continue
        flag = act.option_strings[0]
        if isinstance(act, argparse.BooleanOptionalAction):
            parts.append(flag if val else f"--no-{flag[2:]}")
        elif isinstance(act, argparse._StoreTrueAction):
            parts.append(flag)
        elif isinstance(val, (list, tuple)):
            parts += [flag, *map(str, val)]
        else:
            parts += [flag, str(val)]
    return " ".join(shlex.quote(p) for p in parts)


def _fmt(v: Any, spec: str) -> str:
    return "n/a" if v is None else format(v, spec)


def _known(r: dict[str, Any], key: str, label: str, spec: str, unit: str = "") -> str:
    """``"  label value unit"``, or nothing where the site cannot give the figure (a real
    site has no GT depth for AbsRel, no GT masks for the misalignment)."""
    v = r.get(key)
    return "" if v is None else f"  {label} {format(v, spec)}{unit}"


def loop_line(r: dict[str, Any]) -> str:
    """One loop's printed figures: label-free first, then the logged evaluation, then time.
    Figures the site cannot give (no GT depth, no GT masks, no annotations) are left out."""
    skipped = r.get("frames_skipped", 0)
    why = ", ".join(f"{k} {v}" for k, v in sorted(r.get("frames_skipped_by_reason",
                                                         {}).items()))
    return (f"loop {r['loop']}: valid pseudo-depth {r['valid_fraction']:.3f}  "
            f"Gaussians/frame {r.get('gaussians_initial_per_frame', 0):.0f}->"
            f"{r.get('gaussians_final_per_frame', 0):.0f}  "
            f"skipped {skipped}/{r['frames']}{f' ({why})' if why else ''}  "
            f"agreement {_fmt(r.get('agreement_network'), '.3f')} "
            f"(cardboard {_fmt(r.get('agreement_cardboard'), '.3f')})"
            f"{_known(r, 'pseudo_absrel', 'AbsRel', '.3f')}"
            f"{_known(r, 'misalignment_m', 'misalignment', '.3f', ' m')}"
            f"{_known(r, 'moda', 'MODA', '.2f')}{_known(r, 'modp', 'MODP', '.2f')}  "
            f"(+{r.get('compensation_added', 0)} masks)\n"
            f"  time: {r['loop_seconds']:.1f} s = GS {r.get('pseudo_depth_seconds', 0):.1f} s "
            f"({r['gs_seconds_per_frame']:.2f} s/frame) + fine-tune "
            f"{r.get('finetune_seconds', 0):.1f} s + compensation "
            f"{r.get('compensation_seconds', 0):.1f} s + evaluation "
            f"{r.get('eval_seconds', 0):.1f} s")


def run(args: argparse.Namespace) -> int:
    try:
        import torch  # noqa: F401
    except ImportError:
        print("dchm train: torch is not installed; install the training extra: "
              "pip install -e '.[training]'", file=sys.stderr)
        return 2
    from training.loop import train

    cfg = build_config(args)

    def on_loop(r: dict[str, Any]) -> None:
        print(loop_line(r), flush=True)

    rep = train(args.dataset, args.out, cfg, loops=args.loops, resume=args.resume,
                device=args.device, work_dir=args.work, progress=not args.no_progress,
                command=recorded_command(args), evaluate=not args.no_eval, on_loop=on_loop)
    for r in rep.loops[: rep.resumed_from]:  # loops taken from the checkpoint
        print("(resumed) " + loop_line(r))
    print(f"total {rep.seconds:.1f} s (setup {rep.setup_seconds:.1f} s) for "
          f"{len(rep.loops) - rep.resumed_from} loop(s)"
          f"{f' after resuming at loop {rep.resumed_from}' if rep.resumed_from else ''}")
    print(f"wrote {rep.model_path} and {rep.card_path}")
    return 0
