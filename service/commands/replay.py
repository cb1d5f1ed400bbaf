"""``dchm replay``: a dataset folder through the service (or the same pipeline in process)."""

from __future__ import annotations

import argparse
import sys

from service.choices import DEPTHS, METHODS

HELP = ("post each frame set of a dataset split to the service (or run it in process with "
        "--local), write predictions 'frame x y' (m) and print MODA/MODP/precision/recall")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--dataset", required=True, help="dataset folder (Wildtrack/MultiviewX form "
                   "or a synthetic scene)")
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--url", help="base URL of a running service, e.g. http://127.0.0.1:8000")
    where.add_argument("--local", action="store_true", help="run the pipeline in this process")
    p.add_argument("--out", required=True, help="predictions file to write (frame x y, metres)")
    p.add_argument("--split", choices=["train", "test", "all"], default="test")
    p.add_argument("--annotation-offset", type=int, default=0,
                   help="annotation file k+offset belongs with image k (MultiviewX sample: 1)")
    p.add_argument("--segmenter", choices=["background", "given"], default="background",
                   help="'given' sends the dataset's masks/ (synthetic scenes)")
    p.add_argument("--depth", choices=DEPTHS, default=None,
                   help="default: the service's (onnx when a model is loaded, else cardboard); "
                        "'oracle' sends the dataset's depth/")
    p.add_argument("--method", choices=METHODS, default="dchm")
    p.add_argument("--background", choices=["auto", "dataset", "median", "online"],
                   default="auto", help="background frames to register: the dataset's "
                   "background/ folder; median = the per-camera consensus of its frames (the "
                   "colour most frames agree on, a batch background over the whole split); "
                   "online = none, learned from the first replayed frame set on, as a live "
                   "scene does; auto (default) = dataset if present, else online")
    p.add_argument("--config", default=None, metavar="FILE|JSON",
                   help="DetectorConfig overrides: a .json / .yaml file or inline JSON "
                        "(`dchm config` prints every setting)")
    p.add_argument("--model", default=None, help="ONNX depth model for --local (default: the "
                   "shipped one)")
    p.add_argument("--device", choices=["cpu", "cuda"], default=None,
                   help="where --local runs the ONNX models (default cpu, DCHM_DEVICE)")
    p.add_argument("--model-name", default=None,
                   help="register the scene with this depth model of the service's model "
                        "folder, by name (e.g. 'site' for models/site.onnx); default: the "
                        "service's default model")
    p.add_argument("--model-dir", default=None, help="model folder for --local with "
                   "--model-name (default: the shipped models)")
    p.add_argument("--token", default=None, help="bearer token of a service started with "
                   "DCHM_AUTH_TOKEN (default: $DCHM_TOKEN)")
    p.add_argument("--plots", default=None, help="folder for PNGs: bird's-eye views, and "
                   "for the worst annotated frames a diagnosis picture (camera tiles with the "
                   "detector's masks, projected detections and GT, beside the bird's-eye view)")
    p.add_argument("--worst", type=int, default=3, help="how many worst frames get a "
                   "diagnosis picture with --plots (default 3; 0 = none)")
    p.add_argument("--scene", default=None, help="scene id to register (default: folder name)")
    p.add_argument("--max-frames", type=int, default=None, help="replay at most N frames")
    p.add_argument("--timeout", type=float, default=120.0, help="HTTP timeout, seconds")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    import logging

    if not getattr(args, "verbose", False):  # one line per request is noise here
        logging.getLogger("httpx").setLevel(logging.WARNING)
    from pathlib import Path

    from dchm.configfile import load_config_arg
    from dchm.datasets import Dataset
    from service.replay import HttpBackend, LocalBackend, ReplayOptions, replay

    config = load_config_arg(args.config)
    ds = Dataset.open(args.dataset, annotation_offset=args.annotation_offset)
    opts = ReplayOptions(split=args.split, segmenter=args.segmenter, depth=args.depth,
                         method=args.method, background=args.background, scene_id=args.scene,
                         config=config, plots=Path(args.plots) if args.plots else None,
                         diagnosis=args.worst,
                         max_frames=args.max_frames, progress=not args.no_progress,
                         model_name=args.model_name)
    if args.local:
        from dchm.onnxrt import set_default_device
        from service.core.config import Settings, find_shipped_model

        if args.device:
            set_default_device(args.device)
        from service.runtime import load_model

        settings = Settings(no_model=True, model_dir=args.model_dir)
        path = (Path(args.model) if args.model
                else find_shipped_model(settings.resolved_model_dir()))
        model = (load_model(path) if path is not None and args.depth in (None, "onnx")
                 and args.model_name is None else None)
        if args.depth == "onnx" and model is None and args.model_name is None:
            raise ValueError("--depth onnx: no ONNX depth model (give --model or --model-name)")
        res = replay(ds, LocalBackend(model, settings), opts, out=args.out)
    else:
        import os

        import httpx

        token = args.token or os.environ.get("DCHM_TOKEN")
        headers = {"Authorization": f"Bearer {token}"} if token else None
        with httpx.Client(base_url=args.url.rstrip("/"), timeout=args.timeout,
                          headers=headers) as client:
            res = replay(ds, HttpBackend(client), opts, out=args.out)
    return report(res, args.out)


def report(res, out: str) -> int:  # res: ReplayResult
    """Print the replay's outcome; exit code 1 when frames failed, else 0."""
    import numpy as np

    n = len(res.frames)
    print(f"replayed {n} frames of scene {res.scene_id!r}: {len(res.predictions)} detections "
          f"-> {out}")
    if res.timings_ms:
        tot = np.array([t.get("total", t.get("client", 0.0)) for t in res.timings_ms])
        print(f"per frame set: p50 {np.percentile(tot, 50):.1f} ms, "
              f"p95 {np.percentile(tot, 95):.1f} ms (service total)")
    if res.metrics is not None:
        print(res.metrics.summary())
        if res.errors is not None:
            print(f"errors by cause: {res.errors.summary()}")
    else:
        print("no annotations for these frames: no metrics")
    for p in res.plots:
        print(f"plot: {p}")
    for f in res.failed:
        print(f"frame {f.frame} FAILED: {f.error}", file=sys.stderr)
    return 1 if res.failed else 0
