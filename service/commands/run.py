"""``dchm run``: stream per-camera videos or URLs of a site through the detector and tracker.

    dchm run --dataset SITE --video C1=a.mkv --video C2=b.mkv ... [--out PRED.txt]
    dchm run --calibration cal.json --sources sources.json [--scene ID] [--tracks T.txt]

The site (calibration, background frames) comes from a dataset folder (its
``calibration.json`` and ``background/`` folder, else the per-camera consensus of its frames)
or from ``--calibration`` (the background model is then learned online). The stream runs in
this process, through the same code as the service's ``POST /scenes/{id}/streams``; a
progress line on stderr says frame sets done, skipped, people, tracks, latency and any
camera that is not live. ``--out`` writes ``index x y`` rows (the frame number of a video
file, metres), the same form as ``dchm replay``'s predictions; ``--tracks`` writes
``index track_id x y`` rows; ``--events`` writes every answer as one JSON line.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

HELP = ("stream per-camera video files or RTSP/HTTP URLs of a site through the detector and "
        "tracker (progress line; predictions, tracks and events files)")


def add_arguments(p: argparse.ArgumentParser) -> None:
    site = p.add_mutually_exclusive_group(required=True)
    site.add_argument("--dataset", help="site folder: calibration.json (+ background/ frames)")
    site.add_argument("--calibration", help="calibration JSON (background learned online)")
    p.add_argument("--scene", default=None, help="scene id (default: the folder / file name)")
    p.add_argument("--video", action="append", default=[], metavar="CAM=SOURCE",
                   help="one per camera: a video file or an rtsp:// / http:// URL")
    p.add_argument("--sources", default=None, metavar="JSON",
                   help='a JSON file {"C1": "a.mkv", "C2": "rtsp://...", ...} instead of '
                        "--video")
    p.add_argument("--policy", choices=["all", "newest"], default=None,
                   help="all = every frame set (files; the default for files), newest = the "
                        "newest complete set, skipping what the detector cannot keep up with "
                        "(the default for URLs)")
    p.add_argument("--sync", choices=["auto", "index", "time"], default="auto")
    p.add_argument("--tolerance", type=float, default=0.1,
                   help="time sync: largest spread of one set's frames, seconds (0.1)")
    p.add_argument("--late", type=float, default=0.5,
                   help="time sync: how long a set waits for a live camera's late frame, "
                        "seconds (0.5)")
    p.add_argument("--realtime", action="store_true",
                   help="read files at their frame rate (as a live camera would deliver)")
    p.add_argument("--loop", action="store_true", help="start files again at their end")
    p.add_argument("--max-frame-sets", type=int, default=None)
    p.add_argument("--duration", type=float, default=None, help="stop after SECONDS")
    p.add_argument("--depth", choices=["onnx", "cardboard"], default=None,
                   help="default: onnx with the shipped model, else cardboard")
    p.add_argument("--config", default=None, metavar="FILE|JSON",
                   help="DetectorConfig overrides: a .json / .yaml file or inline JSON")
    p.add_argument("--tracker", default=None, metavar="FILE|JSON",
                   help="TrackerConfig overrides: a .json / .yaml file or inline JSON")
    p.add_argument("--out", default=None, help="predictions file: index x y (metres)")
    p.add_argument("--tracks", default=None, help="tracks file: index track x y")
    p.add_argument("--events", default=None, help="every answer as a JSON line")
    p.add_argument("--no-progress", action="store_true")


def parse_sources(pairs: list[str], path: str | None) -> dict[str, str]:
    """``--video CAM=SRC`` pairs and/or a ``--sources`` JSON file -> camera -> source."""
    out: dict[str, str] = {}
    if path:
        with open(path) as fh:
            data = json.load(fh)
        if not isinstance(data, dict) or not all(isinstance(v, str) for v in data.values()):
            raise ValueError(f"--sources {path}: expected a JSON object camera -> source")
        out.update(data)
    for pair in pairs:
        cam, sep, src = pair.partition("=")
        if not sep or not cam or not src:
            raise ValueError(f"--video {pair!r}: expected CAM=SOURCE")
        out[cam] = src
    if not out:
        raise ValueError("give the cameras' sources with --video CAM=SOURCE or --sources")
    return out


def _progress(st: dict, people: int, tracks: int) -> str:
    lat = st["latency_ms"]
    down = " ".join(f"{c}:{st['cameras'][c]['state']}" for c in st["cameras_down"])
    p50 = f"{lat['p50']:.0f}" if lat["p50"] is not None else "-"
    p95 = f"{lat['p95']:.0f}" if lat["p95"] is not None else "-"
    return (f"run {st['scene']}: {st['frame_sets']} frame sets, {st['skipped']} skipped, "
            f"{people} people, {tracks} tracks, latency p50 {p50} / p95 {p95} ms"
            + (f", down {down}" if down else ""))


def run(args: argparse.Namespace) -> int:
    import logging
    from pathlib import Path

    from dchm.calibration import Calibration
    from dchm.datasets import Dataset
    from service.core.config import Settings, find_shipped_model
    from service.replay import default_scene_id, scene_backgrounds
    from service.runtime import Runtime, load_model
    from service.state import SceneState, valid_scene_id
    from service.streams import StreamManager, StreamOptions, StreamSettings, is_url

    sources = parse_sources(args.video, args.sources)
    if args.dataset:
        ds = Dataset.open(args.dataset)
        cal = ds.calibration
        backgrounds = scene_backgrounds(ds, "auto")
        scene_id = args.scene or default_scene_id(ds)
    else:
        cal = Calibration.load(args.calibration)
        backgrounds = None
        scene_id = args.scene or Path(args.calibration).stem
    if not valid_scene_id(scene_id):
        raise ValueError(f"--scene {scene_id!r}: use 1-64 of letters, digits, _ and -")
    model = None
    if args.depth in (None, "onnx"):
        path = find_shipped_model()
        model = load_model(path) if path is not None else None
        if args.depth == "onnx" and model is None:
            raise ValueError("--depth onnx: no shipped ONNX depth model")
    runtime = Runtime(Settings(no_model=model is None), model=model)
    depth = runtime.resolve_depth(args.depth)
    from dchm.configfile import load_config_arg

    config = load_config_arg(args.config)
    runtime.register(SceneState(scene_id=scene_id, calibration=cal, backgrounds=backgrounds,
                                segmenter="background", depth=depth,  # type: ignore[arg-type]
                                method="dchm", config=config))
    files = all(not is_url(s) for s in sources.values())
    policy = args.policy or ("all" if files and not args.realtime else "newest")
    options = StreamOptions(sync=args.sync, tolerance_s=args.tolerance, late_s=args.late,
                            policy=policy,
                            realtime=args.realtime if files else None, loop=args.loop,
                            max_frame_sets=args.max_frame_sets,
                            tracker=load_config_arg(args.tracker, "--tracker"))
    manager = StreamManager(runtime, StreamSettings(max_streams=1))
    rows: list[str] = []
    track_rows: list[str] = []
    events_fh = open(args.events, "w") if args.events else None  # noqa: SIM115
    state = {"people": 0, "tracks": 0}

    def on_event(ev: dict) -> None:
        if ev.get("type") != "frameset":
            return
        key = ev["index"] if ev["index"] is not None else ev["frame_set"]
        rows.extend(f"{key} {d['x']:.4f} {d['y']:.4f}" for d in ev["detections"])
        track_rows.extend(f"{key} {t['id']} {t['x']:.4f} {t['y']:.4f}" for t in ev["tracks"])
        state["people"], state["tracks"] = len(ev["detections"]), len(ev["tracks"])
        if events_fh:
            events_fh.write(json.dumps(ev) + "\n")

    manager.listeners.append(on_event)
    if not args.verbose:
        logging.getLogger("service.streams").setLevel(logging.ERROR)
    t0 = time.monotonic()
    tty = sys.stderr.isatty()
    every = 0.5 if tty else 5.0  # a log file gets a line every 5 s, a terminal a live one
    next_line = t0 + every
    try:
        session = manager.start(scene_id, sources, options, allow_any_file=True)
        while session.running:
            session.join(0.25)
            now = time.monotonic()
            if args.duration is not None and now - t0 >= args.duration:
                break
            if not args.no_progress and now >= next_line:
                next_line = now + every
                line = _progress(session.status(), state["people"], state["tracks"])
                print(("\r" + line) if tty else line, file=sys.stderr,
                      end="" if tty else "\n", flush=True)
    finally:
        manager.stop_all()
        if events_fh:
            events_fh.close()
    st = session.status()
    if not args.no_progress and tty:
        print(file=sys.stderr)
    print(_progress(st, state["people"], state["tracks"]) + f" ({st['state']})")
    if args.out:
        Path(args.out).write_text("".join(r + "\n" for r in rows))
        print(f"predictions: {args.out}")
    if args.tracks:
        Path(args.tracks).write_text("".join(r + "\n" for r in track_rows))
        print(f"tracks: {args.tracks}")
    if st["state"] == "failed":
        print(f"dchm run: stream failed: {st['error']}", file=sys.stderr)
        return 1
    return 0
