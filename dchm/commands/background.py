"""``dchm background``: background frames of a site from a recording with people in it."""

from __future__ import annotations

import argparse

HELP = ("build each camera's empty-site frame from a dataset's footage (no empty frames "
        "needed) and write DIR/<camera>.png, the background_<camera> parts of PUT "
        "/scenes/{id} or a dataset's background/ folder")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--dataset", required=True, metavar="DIR",
                   help="dataset folder (calibration + Image_subsets/<camera>/ frames)")
    p.add_argument("--out", required=True, metavar="DIR",
                   help="folder to write <camera>.png into (created; DATASET/background "
                        "makes them the dataset's own)")
    p.add_argument("--frames", type=int, default=25, metavar="N",
                   help="evenly spaced frames per camera to take the background from "
                        "(default 25; more is slower and steadier)")
    p.add_argument("--split", choices=["train", "test", "all"], default="all",
                   help="which of the dataset's frames to take them from (default all)")
    p.add_argument("--config", default=None, metavar="FILE|JSON",
                   help="DetectorConfig overrides: a .json / .yaml file or inline JSON (the "
                   "scene's: segmentation.bg_seed_tolerance, fusion.max_side)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from ..backgrounds import backgrounds_from_footage, write_backgrounds
    from ..configfile import load_config_arg
    from ..datasets import Dataset

    if args.frames < 1:
        raise ValueError(f"--frames: expected at least 1, got {args.frames}")
    config = load_config_arg(args.config)
    ds = Dataset.open(args.dataset)
    frames = ds.split(args.split)
    with tqdm(total=len(ds.calibration.names), desc="background", unit="camera",
              disable=args.no_progress) as bar:
        bgs = backgrounds_from_footage(ds, frames=frames, max_frames=args.frames,
                                       config=config, progress=lambda _name: bar.update(1))
    paths = write_backgrounds(bgs, args.out)
    used = min(args.frames, len(frames))
    print(f"{len(paths)} backgrounds from {used} frames of {ds.root} ({args.split}) -> "
          f"{args.out}: " + " ".join(p.name for p in paths.values()))
    return 0
