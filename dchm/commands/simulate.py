"""``dchm simulate``: write a synthetic MultiviewX-like scene with exact ground truth."""

from __future__ import annotations

import argparse
from typing import Any

HELP = ("generate a synthetic multi-camera scene (images, GT depth, masks, annotations, "
        "backgrounds, gt.txt); --preset cold-start writes the cold-start bench scene")

_DEFAULT_CAMERAS = {"wildtrack": 7, "multiviewx": 6, "courtyard": 4}
#: Preset names of ``--preset`` (``dchm.simulation.PRESETS``; listed here so ``--help``
#: needs no numpy import).
_PRESETS = ("cold-start", "cold-start-tiny", "crossing", "crossing-tiny")
#: Flag destination -> SceneConfig field, for the flags that take a value.
_VALUE_FIELDS = {"layout": "layout", "cameras": "cameras", "people": "people",
                 "frames": "frames", "seed": "seed", "width": "width", "height": "height",
                 "exposure_jitter": "exposure_jitter", "noise": "noise_sigma",
                 "jpeg": "jpeg_quality", "pause_fraction": "pause_fraction",
                 "light_drift": "light_drift"}
#: Switch destination -> SceneConfig field (set only when the switch is given).
_SWITCH_FIELDS = {"shadows": "shadows", "low_cameras": "low_cameras", "groups": "groups"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, metavar="DIR", help="output folder")
    parser.add_argument("--preset", choices=_PRESETS, default=None,
                        help="start from a named scene, the other flags override it: "
                             "cold-start = 4 cameras, 12 people in view from frame 0, a third "
                             "standing still for most of the 40 frame sets, light drifting "
                             "+25%%, noise 2, exposure jitter 0.03, 480 x 270; "
                             "cold-start-tiny = the same recipe at 6 people, 12 frames, "
                             "240 x 136; crossing = the tracking bench scene: a courtyard "
                             "(8 x 10 m), 4 cameras, 8 people who cross and pause, 60 frame "
                             "sets 0.4 s apart; crossing-tiny = 5 people, 16 frames "
                             "(docs/simulation.md)")
    parser.add_argument("--layout", choices=sorted(_DEFAULT_CAMERAS), default=None,
                        help="site: wildtrack (12 x 36 m, 7 cameras), multiviewx "
                             "(25 x 16 m, 6 cameras) or courtyard (8 x 10 m, 4 cameras); "
                             "default wildtrack")
    parser.add_argument("--cameras", type=int, default=None,
                        help="number of cameras (default 7 for wildtrack, 6 for multiviewx, 4 for "
                             "courtyard)")
    parser.add_argument("--people", type=int, default=None,
                        help="number of people (default 30)")
    parser.add_argument("--frames", type=int, default=None, help="frame sets (default 10)")
    parser.add_argument("--seed", type=int, default=None, help="random seed (default 0)")
    parser.add_argument("--width", type=int, default=None, help="image width (default 960)")
    parser.add_argument("--height", type=int, default=None,
                        help="image height (default 540)")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace the generator's files in a non-empty --out")
    real = parser.add_argument_group("realism switches (all off by default; a --preset sets "
                                     "some)")
    real.add_argument("--shadows", action="store_true", help="cast sun shadows of people")
    real.add_argument("--exposure-jitter", type=float, default=None, metavar="J",
                      help="per-camera per-frame gain in [1-J, 1+J]")
    real.add_argument("--noise", type=float, default=None, metavar="SIGMA",
                      help="Gaussian sensor noise, 8-bit grey levels")
    real.add_argument("--jpeg", type=int, default=None, metavar="QUALITY",
                      help="write frames as JPEG at this quality (1..100)")
    real.add_argument("--low-cameras", action="store_true", help="cameras 1.8 to 2.2 m high")
    real.add_argument("--groups", action="store_true",
                      help="people walk in dense clusters of 2 to 5")
    real.add_argument("--pause-fraction", type=float, default=None, metavar="F",
                      help="fraction of people (0..1) who stand still once, for 6 to 20 "
                           "frame sets starting at frame 0 to 4 (the preset's spans with "
                           "--preset)")
    real.add_argument("--light-drift", type=float, default=None, metavar="D",
                      help="scene brightness runs smoothly from 1 to 1+D over the frames "
                           "(-1 < D <= 1), slightly warmer as it brightens")
    parser.add_argument("--video", action="store_true",
                        help="also write one lossless video per camera, DIR/videos/C<k>.mkv "
                             "(FFV1, 1 / frame-interval fps), for `dchm run --video`")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def _overrides(args: argparse.Namespace) -> dict[str, Any]:
    """The SceneConfig fields the command line sets explicitly."""
    out = {field: getattr(args, dest) for dest, field in _VALUE_FIELDS.items()
           if getattr(args, dest) is not None}
    out.update({field: True for dest, field in _SWITCH_FIELDS.items() if getattr(args, dest)})
    return out


def scene_config(args: argparse.Namespace) -> Any:
    """The SceneConfig the command line asks for: the preset (or the defaults, with a
    layout's own camera count) overridden by every flag given."""
    from ..simulation import SceneConfig, preset_config

    fields = _overrides(args)
    if args.preset is not None:
        return preset_config(args.preset, **fields)
    fields.setdefault("cameras", _DEFAULT_CAMERAS[fields.get("layout", "wildtrack")])
    return SceneConfig(**fields)


def run(args: argparse.Namespace) -> int:
    from ..simulation import write_scene

    config = scene_config(args)
    summary = write_scene(args.out, config, overwrite=args.overwrite,
                          progress=not args.no_progress)
    print(summary.text())
    if args.video:
        from ..simulation import write_videos

        paths = write_videos(args.out, fps=1.0 / config.frame_interval)
        print("videos: " + " ".join(f"{k}={v}" for k, v in paths.items()))
    return 0
