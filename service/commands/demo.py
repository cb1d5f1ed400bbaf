"""``dchm demo``: synthetic scene -> service on loopback -> replay over HTTP -> metrics."""

from __future__ import annotations

import argparse

from service.choices import DEPTHS, METHODS

HELP = ("end-to-end demo: make a small synthetic scene, start the service on a free loopback "
        "port, replay the scene through HTTP, print the metrics and where the pictures are")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="dchm-demo", help="folder for the scene, predictions and "
                   "plots (default ./dchm-demo)")
    p.add_argument("--port", type=int, default=0, help="port (default 0 = a free one)")
    p.add_argument("--cameras", type=int, default=7)
    p.add_argument("--people", type=int, default=16)
    p.add_argument("--frames", type=int, default=6)
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=360)
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--segmenter", choices=["background", "given"], default="background")
    p.add_argument("--depth", choices=DEPTHS, default=None,
                   help="default: the shipped ONNX model if any, else cardboard")
    p.add_argument("--method", choices=METHODS, default="dchm")


def run(args: argparse.Namespace) -> int:
    import logging

    if not getattr(args, "verbose", False):  # one line per request is noise here
        logging.getLogger("httpx").setLevel(logging.WARNING)
        logging.getLogger("dchm.access").setLevel(logging.WARNING)  # the in-process server's
    import time
    from pathlib import Path

    import httpx

    from dchm.datasets import Dataset
    from dchm.simulation import SceneConfig, write_scene
    from service.commands.replay import report
    from service.core.config import Settings
    from service.replay import HttpBackend, ReplayOptions, replay
    from service.server import serve_in_thread

    out = Path(args.out)
    scene_dir = out / "scene"
    t0 = time.perf_counter()
    cfg = SceneConfig(cameras=args.cameras, people=args.people, frames=args.frames,
                      width=args.width, height=args.height, seed=args.seed)
    print(f"[1/3] synthetic scene: {args.cameras} cameras, {args.people} people, "
          f"{args.frames} frames at {args.width}x{args.height} -> {scene_dir}", flush=True)
    write_scene(scene_dir, cfg, overwrite=True)
    ds = Dataset.open(scene_dir)
    settings = Settings(host="127.0.0.1", port=args.port)
    with serve_in_thread(settings) as url:
        health = httpx.get(f"{url}/health").json()
        model = health["model"]["name"] if health.get("model") else "none"
        print(f"[2/3] service up at {url} (depth model: {model}, default depth "
              f"{health['depth_default']})", flush=True)
        opts = ReplayOptions(split="all", segmenter=args.segmenter, depth=args.depth,
                             method=args.method, scene_id="demo", plots=out / "plots")
        print("[3/3] replaying the scene through POST /detect", flush=True)
        with httpx.Client(base_url=url, timeout=120.0) as client:
            res = replay(ds, HttpBackend(client), opts, out=out / "predictions.txt")
    rc = report(res, str(out / "predictions.txt"))
    print(f"ground truth: {scene_dir / 'gt.txt'}; "
          f"evaluate again with: dchm evaluate --gt {scene_dir / 'gt.txt'} "
          f"--pred {out / 'predictions.txt'}")
    print(f"demo done in {time.perf_counter() - t0:.1f} s")
    return rc
