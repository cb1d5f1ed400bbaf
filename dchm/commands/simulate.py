"""``dchm simulate``: write a synthetic MultiviewX-like scene with exact ground truth."""

from __future__ import annotations

import argparse

HELP = ("generate a synthetic multi-camera scene (images, GT depth, masks, annotations, "
        "backgrounds, gt.txt)")

_DEFAULT_CAMERAS = {"wildtrack": 7, "multiviewx": 6}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, metavar="DIR", help="output folder")
    parser.add_argument("--layout", choices=sorted(_DEFAULT_CAMERAS), default="wildtrack",
                        help="site: wildtrack (12 x 36 m, 7 cameras) or multiviewx "
                             "(25 x 16 m, 6 cameras); default wildtrack")
    parser.add_argument("--cameras", type=int, default=None,
                        help="number of cameras (default 7 for wildtrack, 6 for multiviewx)")
    parser.add_argument("--people", type=int, default=30, help="number of people (default 30)")
    parser.add_argument("--frames", type=int, default=10, help="frame sets (default 10)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--width", type=int, default=960, help="image width (default 960)")
    parser.add_argument("--height", type=int, default=540, help="image height (default 540)")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace the generator's files in a non-empty --out")
    real = parser.add_argument_group("realism switches (all off by default)")
    real.add_argument("--shadows", action="store_true", help="cast sun shadows of people")
    real.add_argument("--exposure-jitter", type=float, default=0.0, metavar="J",
                      help="per-camera per-frame gain in [1-J, 1+J]")
    real.add_argument("--noise", type=float, default=0.0, metavar="SIGMA",
                      help="Gaussian sensor noise, 8-bit grey levels")
    real.add_argument("--jpeg", type=int, default=None, metavar="QUALITY",
                      help="write frames as JPEG at this quality (1..100)")
    real.add_argument("--low-cameras", action="store_true", help="cameras 1.8 to 2.2 m high")
    real.add_argument("--groups", action="store_true",
                      help="people walk in dense clusters of 2 to 5")
    parser.add_argument("--video", action="store_true",
                        help="also write one lossless video per camera, DIR/videos/C<k>.mkv "
                             "(FFV1, 1 / frame-interval fps), for `dchm run --video`")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from ..simulation import SceneConfig, write_scene

    config = SceneConfig(
        layout=args.layout,
        cameras=args.cameras if args.cameras is not None else _DEFAULT_CAMERAS[args.layout],
        people=args.people,
        frames=args.frames,
        seed=args.seed,
        width=args.width,
        height=args.height,
        shadows=args.shadows,
        exposure_jitter=args.exposure_jitter,
        noise_sigma=args.noise,
        jpeg_quality=args.jpeg,
        low_cameras=args.low_cameras,
        groups=args.groups,
    )
    summary = write_scene(args.out, config, overwrite=args.overwrite,
                          progress=not args.no_progress)
    print(summary.text())
    if args.video:
        from ..simulation import write_videos

        paths = write_videos(args.out, fps=1.0 / config.frame_interval)
        print("videos: " + " ".join(f"{k}={v}" for k, v in paths.items()))
    return 0

