"""Track metrics of the ground-plane tracker: MOTA, IDF1, ID switches, fragmentations (py-
motmetrics) and HOTA / DetA / AssA (:func:`dchm.track_metrics.evaluate_hota`, TrackEval's
definition), per site, with and without appearance, and a picture of the worst switches.

    python bench/tracking_bench.py [--crossing-seeds 1-8] [--terrace ../shared/data/terrace-dev]
                                   [--terrace-frames N] [--threshold 1.0] [--skip-crossing]
                                   [--skip-terrace] [--skip-stream] [--out bench/results]
                                   [--frame-steps 3]
                                   [--config JSON]

Sites, each run through the detector with its defaults (the service's replay path,
``service.replay.LocalBackend``, the shipped ONNX model when there is one, the batch
background: the dataset's background/ folder or the per-camera consensus of its frames,
``service.replay.batch_background``), then :class:`dchm.tracking.Tracker`:

* synthetic crossing scenes (``dchm simulate --preset crossing``: a courtyard, 4 cameras,
  8 people who cross and pause, 60 frame sets 0.4 s apart; the generator knows every
  identity), one per seed, also tracked at every ``--frame-steps``-th frame set (a lower
  frame rate: 3 = 1.2 s apart, what a live site at ~1 fps gives); the first is also
  written as 4 lossless videos and streamed through ``dchm run`` (the stream path, its
  own tracker and descriptors): the bench says whether its detections and track ids
  equal the replay's;
* ``../shared/data/terrace-dev`` (real footage, 4 cameras, annotations carry ``personID``),
  skipped with a message when the folder is absent. Its ``personID`` persists only over the
  frames that are multiples of 25 (the bench prints the check): every annotated frame is
  tracked, and those frames are scored.

Rows per site: the tracker's defaults (appearance from the detector's own masks: one colour
histogram block per camera and height band, :mod:`dchm.appearance`), the same position
only (:meth:`TrackerConfig.position_only`), and the tracker on the ground-truth positions
(the tracker alone, no detector errors). ``--config`` overrides the defaults row (inline
JSON of TrackerConfig fields). ms/set: the tracker's time per frame set; the descriptors'
time is printed apart. A hypothesis matches a person within ``--threshold`` metres (1.0 m,
the usual ground-plane tracking threshold). ``--out`` receives ``tracking_switches_<site>.png``:
for the defaults row's worst ID switches (those of the people tracked longest before), the
two people's tiles in the view that sees them best, before and after.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from dchm.datasets import Dataset  # noqa: E402
from dchm.tracking import Tracker, TrackerConfig, TrackUpdate, track_sequence  # noqa: E402

log = logging.getLogger("bench.tracking")
TERRACE = REPO.parent / "shared" / "data" / "terrace-dev"
METRICS = ["mota", "motp", "idf1", "num_switches", "num_fragmentations", "precision",
           "recall", "mostly_tracked", "mostly_lost", "num_unique_objects"]


def mot_summary(ds: Dataset, frames: list[int], ups: list[TrackUpdate],
                threshold: float, events: list | None = None) -> dict[str, float]:
    """motmetrics and HOTA over ``frames``: GT = the dataset's annotated people (personID),
    hypotheses = the tracker's reported (confirmed, bridged included) tracks. ``events``,
    when given, receives motmetrics' event table."""
    import motmetrics as mm

    from dchm.track_metrics import evaluate_hota

    acc = mm.MOTAccumulator(auto_id=True)
    g_rows, h_rows = [], []
    for f, up in zip(frames, ups, strict=True):
        gt = ds.ground_truth(f)
        hyp = np.array([[t.x, t.y] for t in up.tracks]).reshape(-1, 2)
        d = mm.distances.norm2squared_matrix(gt.positions, hyp, max_d2=threshold ** 2)
        acc.update(gt.person_ids.tolist(), [t.id for t in up.tracks], np.sqrt(d))
        g_rows += [[f, int(p), *xy] for p, xy in zip(gt.person_ids, gt.positions, strict=True)]
        h_rows += [[f, t.id, t.x, t.y] for t in up.tracks]
    s = mm.metrics.create().compute(acc, metrics=METRICS, name="run")
    out = {k: float(s[k].iloc[0]) for k in METRICS}
    h = evaluate_hota(np.array(g_rows).reshape(-1, 4), np.array(h_rows).reshape(-1, 4),
                      frames, threshold)
    out.update(hota=h.hota, deta=h.deta, assa=h.assa)
    if events is not None:
        events.append(acc.mot_events)
    return out


def _describing_backend(model: object, tracker: Tracker) -> object:
    """A :class:`service.replay.LocalBackend` that also keeps, per frame, the appearance
    descriptors (:meth:`Tracker.describe`: as ``tracker``'s settings want them, one block
    per camera) of its detections, in their order, from the masks the detector segmented."""
    from service.detection import detect_parts
    from service.forms import Parts
    from service.replay import LocalBackend, frame_files

    class Describing(LocalBackend):
        def __init__(self, model: object) -> None:
            super().__init__(model)
            self.descriptors: dict[int, np.ndarray | None] = {}
            self.describe_s = 0.0
            self.people = 0

        def detect(self, scene_id, ds, frame, options):  # type: ignore[no-untyped-def]
            self.last_masks = None
            t0 = time.perf_counter()
            parts = Parts(fields={"scene": scene_id, "frame_set": str(frame)},
                          files={n: d for n, (_, d, _) in frame_files(ds, frame, options)})
            res = detect_parts(self.runtime, parts)
            total = (time.perf_counter() - t0) * 1000.0
            self.last_masks = dict(res.masks) or None
            images = ds.load_frame(frame).images
            t1 = time.perf_counter()  # the descriptors alone, not reading the images
            self.descriptors[frame] = tracker.describe(res.detections, res.masks, images,
                                                       ds.calibration.names)
            self.describe_s += time.perf_counter() - t1
            self.people += len(res.detections)
            return [d.to_dict() for d in res.detections], {**res.timings_ms, "total": total}

    return Describing(model)


def detect_frames(ds: Dataset, frames: list[int], scene_id: str, config: TrackerConfig
                  ) -> tuple[list[np.ndarray], list[np.ndarray | None], float]:
    """The detector's defaults through the replay path: per frame the (N, 2) positions and
    the (N, D) appearance descriptors ``config`` wants (``None`` when it uses none), and the
    seconds it took."""
    from service.core.config import find_shipped_model
    from service.replay import ReplayOptions, batch_background, replay
    from service.runtime import load_model

    path = find_shipped_model()
    model = load_model(path) if path is not None else None
    backend = _describing_backend(model, Tracker(config))
    everything = ds.split("all")
    # Replay the prefix of the dataset's frames that holds the wanted ones.
    opts = ReplayOptions(split="all", scene_id=scene_id, progress=False,
                         background=batch_background(ds),
                         max_frames=everything.index(frames[-1]) + 1)
    t0 = time.perf_counter()
    res = replay(ds, backend, opts)  # type: ignore[arg-type]
    secs = time.perf_counter() - t0
    got = backend.descriptors  # type: ignore[attr-defined]
    descs = [got.get(f) for f in frames]
    ms = 1000 * backend.describe_s / len(frames)  # type: ignore[attr-defined]
    print(f"  appearance descriptors: {ms:.1f} ms per frame set "
          f"({backend.people / len(frames):.1f} people per set)")  # type: ignore[attr-defined]
    pred = res.predictions
    if res.failed:
        log.warning("%d frames failed: %s", len(res.failed), res.failed[:3])
    if res.metrics is not None:
        print(f"  detector ({'ONNX ' + model.name if model else 'cardboard'} depth): "
              f"{res.metrics.summary()}")
    return [pred[pred[:, 0] == f, 1:3] for f in frames], descs, secs


def id_jumps(ds: Dataset, frames: list[int], speed: float = 3.0) -> tuple[int, int]:
    """(same-personID steps between consecutive ``frames``, how many of them imply a speed
    above ``speed`` m/s at 25 fps): a check that the annotations' identities persist."""
    steps = jumps = 0
    for a, b in zip(frames, frames[1:], strict=False):
        ga, gb = ds.ground_truth(a), ds.ground_truth(b)
        where = {int(p): i for i, p in enumerate(gb.person_ids)}
        for i, p in enumerate(ga.person_ids):
            j = where.get(int(p))
            if j is not None:
                steps += 1
                d = float(np.linalg.norm(ga.positions[i] - gb.positions[j]))
                jumps += d > speed * (b - a) / 25.0 + 0.25  # + one grid cell
    return steps, jumps


def _tile(ds: Dataset, frame: int, xy: np.ndarray, size: int = 96) -> tuple[np.ndarray, str]:
    """A crop of the view that sees ground point ``xy`` largest (a 1.8 m person), scaled to
    ``size`` pixels high, and that view's name."""
    import cv2

    images = ds.load_frame(frame).images
    best = None
    for cam in ds.calibration.cameras:
        foot, z = cam.project(np.array([[xy[0], xy[1], 0.0]]))
        head, zh = cam.project(np.array([[xy[0], xy[1], 1.8]]))
        if z[0] <= 0 or zh[0] <= 0:
            continue
        u, v = foot[0]
        tall = float(np.hypot(*(foot[0] - head[0])))
        if not (0 <= u < cam.width and 0 <= v < cam.height * 1.1) or tall < 8:
            continue
        if best is None or tall > best[0]:
            best = (tall, cam, foot[0], head[0])
    if best is None:
        return np.zeros((size, size // 2, 3), np.uint8), "-"
    tall, cam, foot, head = best
    img = images[cam.name]
    h, w = img.shape[:2]
    sx, sy = w / cam.width, h / cam.height
    half = 0.3 * tall
    x0, x1 = int((min(foot[0], head[0]) - half) * sx), int((max(foot[0], head[0]) + half) * sx)
    y0, y1 = int((min(foot[1], head[1]) - 0.1 * tall) * sy), int((max(foot[1], head[1])
                                                                  + 0.1 * tall) * sy)
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
    if x1 - x0 < 2 or y1 - y0 < 2:
        return np.zeros((size, size // 2, 3), np.uint8), cam.name
    crop = img[y0:y1, x0:x1]
    width = max(int(round(crop.shape[1] * size / crop.shape[0])), 1)
    return cv2.resize(np.ascontiguousarray(crop), (width, size)), cam.name


def switch_picture(ds: Dataset, frames: list[int], events: object, out: Path, name: str,
                   worst: int = 4) -> int:
    """Draw the worst ID switches of a run: per switch one row, the person who switched
    (at the previous scored frame and at the switch) and the person who held their new id
    last (then, and at the switch; blank when the id was new). "Worst" = the switches of the
    people with the longest run of one id before.
    Returns how many were drawn (0: no switch, nothing written)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ev = events  # motmetrics' table: (FrameId, Event) -> Type, OId, HId, D
    rows = []
    last: dict[int, tuple[int, int]] = {}  # person -> (track, frames in a row with it)
    held: dict[int, tuple[int, int]] = {}  # track -> (person, frame index) who last held it
    for (fi, _), r in ev.iterrows():  # type: ignore[attr-defined]
        if r.Type not in ("MATCH", "SWITCH"):
            continue
        o, h, fi = int(r.OId), int(r.HId), int(fi)
        prev = last.get(o)
        if r.Type == "SWITCH" and prev is not None and fi > 0:
            other = held.get(h)
            rows.append((prev[1], fi, o, prev[0], h,
                         None if other is None or other[0] == o else other))
        last[o] = (h, prev[1] + 1 if prev is not None and prev[0] == h else 1)
        held[h] = (o, fi)
    if not rows:
        return 0
    rows.sort(key=lambda r: -r[0])
    rows = rows[:worst]
    fig, axes = plt.subplots(len(rows), 4, figsize=(8, 2.3 * len(rows)), squeeze=False)
    for ax_row, (_run, fi, o, h_old, h_new, other) in zip(axes, rows, strict=True):
        before, after = frames[fi - 1], frames[fi]
        who, when = other if other is not None else (None, fi)
        for k, (person, f, label) in enumerate([
                (o, before, f"person {o} @ {before}: track {h_old}"),
                (o, after, f"person {o} @ {after}: track {h_new}"),
                (who, frames[when], f"person {who} @ {frames[when]}: track {h_new}"),
                (who, after, f"person {who} @ {after}")]):
            ax = ax_row[k]
            ax.axis("off")
            if person is None:
                ax.set_title("(no one else held this id)", fontsize=7)
                continue
            gt = ds.ground_truth(f)
            where = np.flatnonzero(gt.person_ids == person)
            if not where.size:
                ax.set_title(f"person {person} absent @ {f}", fontsize=7)
                continue
            tile, cam = _tile(ds, f, gt.positions[where[0]])
            ax.imshow(tile)
            ax.set_title(f"{label} ({cam})", fontsize=7)
    fig.suptitle(f"{name}: worst ID switches (defaults row; kept {rows[0][0]} "
                 "scored frames before)", fontsize=9)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return len(rows)


def run_site(name: str, ds: Dataset, frames: list[int], times: list[float],
             threshold: float, score: list[int] | None = None,
             config: TrackerConfig | None = None, out: Path | None = None
             ) -> tuple[list[np.ndarray], list[np.ndarray | None], dict[str, dict[str, float]]]:
    """Track over ``frames``; score on ``score`` (default all of them). Returns the
    detections, their descriptors and each row's metrics."""
    print(f"\n## {name}: {len(frames)} frame sets, cameras {ds.calibration.names}")
    cfg = config or TrackerConfig()
    dets, descs, secs = detect_frames(ds, frames, scene_id=name, config=cfg)
    print(f"  detection: {secs:.1f} s for {len(frames)} frame sets")
    gts = [ds.ground_truth(f).positions for f in frames]
    rows: list[tuple[str, list[np.ndarray], TrackerConfig,
                     list[np.ndarray | None] | None]] = [
        ("defaults (appearance)", dets, cfg, descs),
        ("position only", dets, TrackerConfig.position_only(), None),
        ("tracker alone (GT positions)", gts, cfg, None),
    ]
    keep = [i for i, f in enumerate(frames) if score is None or f in set(score)]
    if score is not None:
        print(f"  scored on {len(keep)} of the {len(frames)} tracked frame sets")
    print("  | run | MOTA | IDF1 | ID sw | frag | HOTA | DetA | AssA | MOTP (m) | precision "
          "| recall | MT | ML | GT ids | ms/set |")
    print("  |" + " --- |" * 15)
    results: dict[str, dict[str, float]] = {}
    for label, pos, c, d in rows:
        t0 = time.perf_counter()
        ups = track_sequence(pos, times, c, d)
        ms = 1000 * (time.perf_counter() - t0) / max(len(pos), 1)
        events: list = []
        m = mot_summary(ds, [frames[i] for i in keep], [ups[i] for i in keep], threshold,
                        events)
        results[label] = m
        print(f"  | {label} | {100 * m['mota']:.1f} | {100 * m['idf1']:.1f} "
              f"| {int(m['num_switches'])} | {int(m['num_fragmentations'])} "
              f"| {m['hota']:.1f} | {m['deta']:.1f} | {m['assa']:.1f} | {m['motp']:.3f} "
              f"| {100 * m['precision']:.1f} | {100 * m['recall']:.1f} "
              f"| {int(m['mostly_tracked'])} | {int(m['mostly_lost'])} "
              f"| {int(m['num_unique_objects'])} | {ms:.2f} |")
        if out is not None and label.startswith("defaults"):
            pic = out / f"tracking_switches_{name}.png"
            n = switch_picture(ds, [frames[i] for i in keep], events[0], pic, name)
            print(f"  worst switches: {pic if n else 'none'}" + (f" ({n} drawn)" if n else ""))
    return dets, descs, results


def stream_site(ds: Dataset, frames: list[int], replay_dets: list[np.ndarray],
                replay_descs: list[np.ndarray | None], times: list[float], threshold: float,
                fps: float, config: TrackerConfig) -> None:
    """The site as lossless videos through ``dchm run`` (the stream path, its own tracker
    and descriptors): are its detections and track ids those of the replay's?"""
    from types import SimpleNamespace

    from dchm.cli import main as dchm
    from dchm.simulation import write_videos

    videos = write_videos(ds.root, fps=fps)
    events = ds.root / "events.jsonl"
    argv = ["run", "--dataset", str(ds.root), "--events", str(events), "--no-progress",
            "--tracker", json.dumps(config.to_dict())]
    for cam, path in videos.items():
        argv += ["--video", f"{cam}={path}"]
    t0 = time.perf_counter()
    rc = dchm(argv)
    secs = time.perf_counter() - t0
    evs = [json.loads(line) for line in events.read_text().splitlines()]
    by_index = {e["index"]: e for e in evs}
    same = rc == 0 and all(
        f in by_index and np.allclose(
            np.array([[d["x"], d["y"]] for d in by_index[f]["detections"]]).reshape(-1, 2),
            replay_dets[i], atol=1e-4)
        for i, f in enumerate(frames))
    ref = track_sequence(replay_dets, times, config, replay_descs)
    same_ids = rc == 0 and all(
        f in by_index and [t["id"] for t in by_index[f]["tracks"]] == [t.id for t in ref[i].tracks]
        for i, f in enumerate(frames))
    ms = [e["timings_ms"].get("appearance", 0.0) + e["timings_ms"].get("track", 0.0)
          for e in evs]
    print(f"\n  dchm run over the 4 videos: {len(evs)} frame sets in {secs:.1f} s; detections "
          f"equal to the replay's in every frame set: {same}; track ids equal: {same_ids}; "
          f"descriptors + tracker {np.mean(ms):.1f} ms per frame set")
    ups = [SimpleNamespace(tracks=[SimpleNamespace(**t) for t in by_index[f]["tracks"]])
           for f in frames]
    m = mot_summary(ds, frames, ups, threshold)  # type: ignore[arg-type]
    print(f"  | stream's own tracker (dchm run) | {100 * m['mota']:.1f} "
          f"| {100 * m['idf1']:.1f} | {int(m['num_switches'])} | HOTA {m['hota']:.1f} |")


def _seeds(text: str) -> list[int]:
    out: list[int] = []
    for part in text.split(","):
        a, _, b = part.partition("-")
        out += list(range(int(a), int(b) + 1)) if b else [int(a)]
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--crossing-seeds", default="1-8",
                    help="seeds of the synthetic crossing scenes, e.g. 1-8 or 1,3")
    ap.add_argument("--terrace", default=str(TERRACE))
    ap.add_argument("--terrace-frames", type=int, default=None,
                    help="first N annotated frames of terrace-dev (default all)")
    ap.add_argument("--threshold", type=float, default=1.0, help="match distance, metres")
    ap.add_argument("--skip-crossing", action="store_true")
    ap.add_argument("--skip-terrace", action="store_true")
    ap.add_argument("--skip-stream", action="store_true",
                    help="do not stream the first crossing scene through `dchm run`")
    ap.add_argument("--out", default=str(REPO / "bench" / "results"),
                    help="folder for the worst-switch pictures")
    ap.add_argument("--frame-steps", default="3",
                    help="also track the crossing scenes at every k-th frame set (k=3: 1.2 s "
                         "apart, a live site at ~1 fps); comma-separated, '' = none")
    ap.add_argument("--config", default=None,
                    help="TrackerConfig overrides of the defaults row (inline JSON)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    try:
        import motmetrics  # noqa: F401
    except ImportError:
        raise SystemExit("tracking_bench: needs motmetrics (pip install -e '.[dev]')") from None
    config = TrackerConfig.from_dict(json.loads(args.config) if args.config else None)
    out = Path(args.out)
    steps = [int(v) for v in args.frame_steps.split(",") if v.strip()]
    print(f"defaults row: {config.to_dict()}")

    if not args.skip_crossing:
        from dchm.simulation import crossing_scene_config, write_scene

        per_seed = []
        for n, seed in enumerate(_seeds(args.crossing_seeds)):
            cfg = crossing_scene_config(seed=seed)
            with tempfile.TemporaryDirectory(prefix="dchm-trackbench-") as tmp:
                write_scene(tmp, cfg)
                ds = Dataset.open(tmp)
                frames = ds.annotated_frames
                times = [f * cfg.frame_interval for f in frames]
                dets, descs, res = run_site(f"crossing-{seed}", ds, frames, times,
                                            args.threshold, config=config,
                                            out=out if n == 0 else None)
                for step in steps:  # the same scene at a lower frame rate
                    keep = list(range(0, len(frames), step))
                    sub = [frames[i] for i in keep]
                    for label, c, d in (("defaults (appearance)", config, descs),
                                        ("position only", TrackerConfig.position_only(), None)):
                        ups = track_sequence([dets[i] for i in keep], [times[i] for i in keep],
                                             c, None if d is None else [d[i] for i in keep])
                        res[f"{label}, every {step} ({step * cfg.frame_interval:.1f} s)"] = \
                            mot_summary(ds, sub, ups, args.threshold)
                per_seed.append(res)
                if n == 0 and not args.skip_stream:
                    stream_site(ds, frames, dets, descs, times, args.threshold,
                                1.0 / cfg.frame_interval, config)
        print(f"\n## crossing scenes, mean over {len(per_seed)} seeds")
        print("  | run | MOTA | IDF1 | ID sw / scene | frag / scene | HOTA | AssA |")
        print("  |" + " --- |" * 7)
        for label in per_seed[0]:
            m = {k: float(np.mean([r[label][k] for r in per_seed])) for k in per_seed[0][label]}
            print(f"  | {label} | {100 * m['mota']:.1f} | {100 * m['idf1']:.1f} "
                  f"| {m['num_switches']:.1f} | {m['num_fragmentations']:.1f} "
                  f"| {m['hota']:.1f} | {m['assa']:.1f} |")

    if not args.skip_terrace:
        root = Path(args.terrace)
        if not root.is_dir():
            print(f"\n## terrace-dev: skipped, {root} not found (shared data absent)")
        else:
            ds = Dataset.open(root)
            frames = ds.annotated_frames
            if args.terrace_frames:
                frames = frames[: args.terrace_frames]
            times = [f / 25.0 for f in frames]  # a 25 fps video, frames in steps of 5 or 10
            # The personIDs of terrace-dev persist only across the frames that are multiples
            # of 25 (1 s apart); the frames between carry ids that jump from person to
            # person. Track every frame, score where the identities hold.
            score = [f for f in frames if f % 25 == 0]
            for label, sel in (("all annotated frames", frames), ("frames % 25 == 0", score)):
                steps, jumps = id_jumps(ds, sel)
                print(f"terrace-dev personID check, {label}: {jumps} of {steps} same-id steps "
                      "imply > 3 m/s")
            run_site("terrace-dev", ds, frames, times, args.threshold, score=score,
                     config=config, out=out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
