"""``dchm run``: stream per-camera videos or URLs of a site through the detector and tracker.

    dchm run --dataset SITE --video C1=a.mkv --video C2=b.mkv ... [--out PRED.txt]
    dchm run --calibration cal.json --sources sources.json [--scene ID] [--tracks T.txt]
    dchm run --dataset SITE --sources S.json --serve 8000      # + the live page
    dchm run --dataset SITE --sources S.json --save-video run.mp4 --tracks-mot mot.txt

The site (calibration, background frames) comes from a dataset folder (its
``calibration.json`` and ``background/`` folder; without the folder the background is
learned online from the first frame set, as ``dchm replay``'s default ``auto`` does)
or from ``--calibration`` (the background model is then learned online). The stream runs in
this process, through the same code as the service's ``POST /scenes/{id}/streams``; a
progress line on stderr says frame sets done, skipped, people, tracks, latency and any
camera that is not live.

**Frame numbers.** With ``--dataset`` and video files, a video's frame *k* is the dataset's
*k*-th frame (``Dataset.frames``, e.g. Wildtrack's 0, 5, 10, ...; counted from
``--first-frame`` for videos of a part of the dataset; past its end the frames go on at the
dataset's step), so the outputs are in the dataset's numbers and, where the
dataset has annotations, the run prints MODA / MODP (:func:`dchm.evaluation.evaluate_mod`,
0.5 m) and MOTA / MOTP / ID switches (:func:`dchm.track_metrics.evaluate_mot`, 1 m) over
the annotated frames it processed. Otherwise (``--frame-numbers stream``, live URLs) a
video's frame index, or the frame-set count of time-synced sources.

**Outputs.** ``--out``: ``frame x y`` rows (metres), as ``dchm replay``'s predictions;
``--tracks``: ``frame track_id x y`` rows; ``--tracks-mot``: MOT Challenge text;
``--tracks-jsonl``: one JSON object per frame set (:mod:`dchm.track_files`); ``--events``:
every answer as one JSON line (with its ``frame``); ``--save-video``: the tiles and the map
per frame set, H.264 by FFmpeg (:mod:`service.annotated_video`). ``--serve [HOST:]PORT``
serves the service with this stream while it runs and prints the live page's address (files
are then read at their frame rate, as cameras would deliver them).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import numpy as np

    from dchm.datasets import Dataset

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
    p.add_argument("--out", default=None, help="predictions file: frame x y (metres)")
    p.add_argument("--tracks", default=None, help="tracks file: frame track x y")
    p.add_argument("--tracks-mot", default=None, metavar="PATH",
                   help="tracks as MOT Challenge text: frame,id,-1,-1,-1,-1,conf,x,y,-1")
    p.add_argument("--tracks-jsonl", default=None, metavar="PATH",
                   help="tracks as JSON lines, one object per frame set")
    p.add_argument("--events", default=None, help="every answer as a JSON line")
    p.add_argument("--frame-numbers", choices=["auto", "dataset", "stream"], default="auto",
                   help="dataset = a video's k-th frame is the dataset's k-th frame (the "
                        "default with --dataset and video files; scores the run where the "
                        "dataset has annotations); stream = the video's frame index")
    p.add_argument("--first-frame", type=int, default=None, metavar="FRAME",
                   help="dataset frame numbers: the dataset frame the videos start at "
                        "(default: the dataset's first), for videos of a part of it")
    p.add_argument("--save-video", default=None, metavar="OUT.mp4",
                   help="write the camera tiles and the map per frame set (needs ffmpeg)")
    p.add_argument("--video-fps", type=float, default=None,
                   help="--save-video frame rate (default: the cameras', else 2)")
    p.add_argument("--serve", default=None, metavar="[HOST:]PORT",
                   help="also serve the service with this stream and print the live page's "
                        "address (port 0: a free one); files are read at their frame rate")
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


def parse_serve(value: str) -> tuple[str, int]:
    """``--serve`` ``PORT`` or ``HOST:PORT`` -> (host, port); ``ValueError`` otherwise."""
    host, _, port = value.rpartition(":")
    try:
        n = int(port)
        if not 0 <= n <= 65535:
            raise ValueError
    except ValueError:
        raise ValueError(f"--serve {value!r}: expected PORT or HOST:PORT") from None
    return host or "127.0.0.1", n


class FrameNumbers:
    """A stream answer's frame number: the dataset's frame (``frames``: the dataset's frame
    list; a video's frame *k* is ``frames[k]``, and past the end the frames go on at the
    dataset's median step), else the video's frame index or, without one, the frame-set
    count."""

    def __init__(self, frames: list[int] | None) -> None:
        self.frames = frames
        steps = [b - a for a, b in zip(frames, frames[1:], strict=False)] if frames else []
        self.step = sorted(steps)[len(steps) // 2] if steps else 1

    def __call__(self, event: dict) -> int:
        k = event["index"]
        if k is None:
            return int(event["frame_set"])
        if self.frames is None:
            return int(k)
        if k < len(self.frames):
            return self.frames[k]
        return self.frames[-1] + (k - len(self.frames) + 1) * self.step


def score_lines(ds: Dataset, frames_done: list[int],
                det_rows: list[tuple[float, float, float]], track_rows: np.ndarray
                ) -> list[str]:
    """MODA and MOTA lines over the annotated frames of ``frames_done`` (none without).

    det_rows: ``(frame, x, y)`` per detection, metres; track_rows: (N, 4+) ``[frame, id,
    x, y, ...]`` per reported track point."""
    import numpy as np

    from dchm.datasets import ground_truth_rows
    from dchm.evaluation import evaluate_mod
    from dchm.track_metrics import evaluate_mot

    annotated = set(ds.annotated_frames)
    scored = sorted(set(frames_done) & annotated)
    if not scored:
        return []
    pred = np.array(det_rows, np.float64).reshape(-1, 3)
    mod = evaluate_mod(ground_truth_rows(ds, scored), pred, frames=scored)
    gt_tracks = np.array([[f, pid, x, y] for f in scored for g in (ds.ground_truth(f),)
                          for pid, (x, y) in zip(g.person_ids, g.positions, strict=True)],
                         np.float64).reshape(-1, 4)
    mot = evaluate_mot(gt_tracks, np.asarray(track_rows)[:, :4], frames=scored)
    head = f"{len(scored)} of {len(annotated)} annotated frames"
    return [f"score ({head}): {mod.summary()}", f"tracks ({head}): {mot.summary()}"]


def run(args: argparse.Namespace) -> int:
    import logging
    from contextlib import ExitStack
    from pathlib import Path

    from dchm.calibration import Calibration
    from dchm.datasets import Dataset
    from dchm.track_files import track_points, write_mot, write_track_jsonl, write_track_rows
    from service.core.config import Settings, find_shipped_model
    from service.replay import default_scene_id, scene_backgrounds
    from service.runtime import Runtime, load_model
    from service.state import SceneState, valid_scene_id
    from service.streams import StreamManager, StreamOptions, StreamSettings, is_url

    sources = parse_sources(args.video, args.sources)
    serve = parse_serve(args.serve) if args.serve is not None else None
    ds = None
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
    files = all(not is_url(s) for s in sources.values())
    numbering = args.frame_numbers if args.frame_numbers != "auto" else (
        "dataset" if ds is not None and files else "stream")
    if numbering == "dataset" and ds is None:
        raise ValueError("--frame-numbers dataset needs --dataset")
    frames = None
    if numbering == "dataset" and ds is not None:
        first = ds.frames[0] if args.first_frame is None else args.first_frame
        if first not in ds.frames:
            raise ValueError(f"--first-frame {first}: not a frame of {ds.root} (frames "
                             f"{ds.frames[0]}..{ds.frames[-1]})")
        frames = ds.frames[ds.frames.index(first):]
    number = FrameNumbers(frames)
    model = None
    if args.depth in (None, "onnx"):
        path = find_shipped_model()
        model = load_model(path) if path is not None else None
        if args.depth == "onnx" and model is None:
            raise ValueError("--depth onnx: no shipped ONNX depth model")
    settings = Settings(no_model=model is None, **(
        {"host": serve[0], "port": serve[1]} if serve else {}))
    runtime = Runtime(settings, model=model)
    depth = runtime.resolve_depth(args.depth)
    from dchm.configfile import load_config_arg

    config = load_config_arg(args.config)
    runtime.register(SceneState(scene_id=scene_id, calibration=cal, backgrounds=backgrounds,
                                segmenter="background", depth=depth,  # type: ignore[arg-type]
                                method="dchm", config=config))
    realtime = args.realtime or serve is not None  # a page to watch: the cameras' pace
    policy = args.policy or ("all" if files and not realtime else "newest")
    options = StreamOptions(sync=args.sync, tolerance_s=args.tolerance, late_s=args.late,
                            policy=policy,
                            realtime=realtime if files else None, loop=args.loop,
                            max_frame_sets=args.max_frame_sets,
                            tracker=load_config_arg(args.tracker, "--tracker"))
    rows: list[tuple[float, float, float]] = []
    records: list[dict] = []
    state: dict = {"people": 0, "tracks": 0, "video_error": None}
    with ExitStack() as stack:
        events_fh = stack.enter_context(open(args.events, "w")) if args.events else None
        if serve is not None:
            from service.main import create_app
            from service.server import serve_in_thread

            app = create_app(settings, runtime)
            url = stack.enter_context(serve_in_thread(settings, app=app))
            manager = app.state.streams
        else:
            manager = StreamManager(runtime, StreamSettings(max_streams=1))
        video = None
        if args.save_video:
            from service.annotated_video import AnnotatedVideo

            video = AnnotatedVideo(args.save_video, cal, args.video_fps or _fps(sources))

        def on_event(ev: dict) -> None:
            if ev.get("type") != "frameset" or ev.get("scene") != scene_id:
                return
            frame = number(ev)
            dets = ev["detections"]
            rows.extend((frame, d["x"], d["y"]) for d in dets)
            records.append({"frame": frame, "frame_set": ev["frame_set"],
                            "timestamp": ev["timestamp"], "tracks": [
                                {**{k: t[k] for k in ("id", "x", "y", "vx", "vy", "bridged",
                                                      "age", "how", "association")},
                                 "confidence": dets[t["detection"]]["confidence"]
                                 if t["detection"] >= 0 else 0.0} for t in ev["tracks"]]})
            state["people"], state["tracks"] = len(dets), len(ev["tracks"])
            if events_fh:
                events_fh.write(json.dumps({**ev, "frame": frame}) + "\n")
            if video is not None and state["video_error"] is None:
                session = manager.get(scene_id)
                try:
                    video.add({**ev, "frame": frame},
                              {c: session.frame_image(c, ev["frame_set"]) for c in cal.names})
                except ValueError as exc:  # VideoError: stop adding, report at the end
                    state["video_error"] = str(exc)

        manager.listeners.append(on_event)
        if not args.verbose:
            logging.getLogger("service.streams").setLevel(logging.ERROR)
        t0 = time.monotonic()
        tty = sys.stderr.isatty()
        every = 0.5 if tty else 5.0  # a log file gets a line every 5 s, a terminal a live one
        next_line = t0 + every
        try:
            session = manager.start(scene_id, sources, options, allow_any_file=True)
            if serve is not None:
                print(f"live page: {url}/scenes/{scene_id}/view"
                      + ("?token=<DCHM_AUTH_TOKEN>" if settings.auth_token else ""),
                      flush=True)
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
        st = session.status()
        if video is not None and state["video_error"] is None:
            try:
                video.close()
            except ValueError as exc:
                state["video_error"] = str(exc)
    if not args.no_progress and tty:
        print(file=sys.stderr)
    print(_progress(st, state["people"], state["tracks"]) + f" ({st['state']})")
    points = track_points(records)
    if args.out:
        Path(args.out).write_text("".join(f"{f} {x:.4f} {y:.4f}\n" for f, x, y in rows))
        print(f"predictions: {args.out}")
    for path, write in ((args.tracks, write_track_rows), (args.tracks_mot, write_mot)):
        if path:
            write(path, points)
            print(f"tracks: {path}")
    if args.tracks_jsonl:
        write_track_jsonl(args.tracks_jsonl, records)
        print(f"tracks: {args.tracks_jsonl}")
    if video is not None and state["video_error"] is None:
        print(f"video: {args.save_video} ({video.frames} frame sets)")
    if ds is not None and numbering == "dataset":
        for line in score_lines(ds, [r["frame"] for r in records], rows, points):
            print(line)
    if state["video_error"]:
        print(f"dchm run: video: {state['video_error']}", file=sys.stderr)
        return 1
    if st["state"] == "failed":
        print(f"dchm run: stream failed: {st['error']}", file=sys.stderr)
        return 1
    return 0


def _fps(sources: dict[str, str]) -> float:
    """The first video file's frame rate (OpenCV), else 2 frame sets a second."""
    import cv2

    from service.streams import is_url

    for src in sources.values():
        if not is_url(src):
            cap = cv2.VideoCapture(src)
            fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
            cap.release()
            if 0 < fps < 1000:
                return fps
    return 2.0
