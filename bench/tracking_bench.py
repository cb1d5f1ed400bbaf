"""Track metrics (MOTA, IDF1, ID switches; py-motmetrics) of the ground-plane tracker.

    python bench/tracking_bench.py [--frames 40] [--people 12] [--seed 20261215]
                                   [--terrace ../shared/data/terrace-dev] [--terrace-frames N]
                                   [--threshold 1.0] [--skip-synthetic] [--skip-terrace]
                                   [--appearance-weight 1.0] [--reid-s 5.0]
                                   [--reid-max-distance 0.4] [--no-appearance]

Two sites, each run through the detector with its defaults (the service's replay path,
``service.replay.LocalBackend``, the shipped ONNX model when there is one, background
segmentation from the dataset's background/ folder or the per-camera consensus of its frames:
``service.replay.batch_background``, named so, since the replay's default became online),
then :class:`dchm.tracking.Tracker` with its default :class:`~dchm.tracking.TrackerConfig`:

* a synthetic scene (4 cameras; the generator knows every identity: ``personID``), also
  written as 4 lossless videos and streamed through ``dchm run`` (the stream path, with
  its own tracker): the bench says whether every frame set's detections equal the
  replay's, and prints the stream's track metrics;
* ``../shared/data/terrace-dev`` (real footage, 4 cameras, annotations carry ``personID``),
  skipped with a message when the folder is absent. Its ``personID`` persists only over the
  frames that are multiples of 25 (the bench prints the check): every annotated frame is
  tracked, and those frames are scored.

Rows per site: the tracker on the detector's output (bridging on, the default, and off),
and the tracker on the ground-truth positions (the tracker alone, no detector errors).
With appearance (unless ``--no-appearance``), two more rows: the tracker on the detections
with :mod:`dchm.appearance` descriptors of the detector's own masks (the colours of each
detection's mask pixels in the views that gave it) in the assignment
(``--appearance-weight``), and that plus the lost-track pool (``--reid-s``,
``--reid-max-distance``). ms/set: the tracker's time per frame set (descriptors excluded).
A hypothesis matches a person within ``--threshold`` metres (default 1.0 m, the usual
ground-plane tracking threshold; MOD detection metrics use 0.5 m, also printed).
"""

from __future__ import annotations

import argparse
import logging
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from dchm.datasets import Dataset  # noqa: E402
from dchm.tracking import TrackerConfig, TrackUpdate, track_sequence  # noqa: E402

log = logging.getLogger("bench.tracking")
TERRACE = REPO.parent / "shared" / "data" / "terrace-dev"
METRICS = ["mota", "motp", "idf1", "num_switches", "precision", "recall", "mostly_tracked",
           "mostly_lost", "num_unique_objects"]


def mot_summary(ds: Dataset, frames: list[int], ups: list[TrackUpdate],
                threshold: float) -> dict[str, float]:
    """motmetrics over ``frames``: GT = the dataset's annotated people (personID) and
    hypotheses = the tracker's reported (confirmed, bridged included) tracks."""
    import motmetrics as mm

    acc = mm.MOTAccumulator(auto_id=True)
    for f, up in zip(frames, ups, strict=True):
        gt = ds.ground_truth(f)
        hyp = np.array([[t.x, t.y] for t in up.tracks]).reshape(-1, 2)
        d = mm.distances.norm2squared_matrix(gt.positions, hyp, max_d2=threshold ** 2)
        acc.update(gt.person_ids.tolist(), [t.id for t in up.tracks], np.sqrt(d))
    s = mm.metrics.create().compute(acc, metrics=METRICS, name="run")
    return {k: float(s[k].iloc[0]) for k in METRICS}


def _describing_backend(model: object) -> object:
    """A :class:`service.replay.LocalBackend` that also keeps, per frame, the appearance
    descriptors (:func:`dchm.appearance.descriptors_for`) of its detections, in their order,
    from the masks the detector segmented: ``backend.descriptors[frame]`` (N, D)."""
    from dchm.appearance import descriptors_for
    from service.detection import detect_parts
    from service.forms import Parts
    from service.replay import LocalBackend, frame_files

    class Describing(LocalBackend):
        def __init__(self, model: object) -> None:
            super().__init__(model)
            self.descriptors: dict[int, np.ndarray] = {}
            self.describe_s = 0.0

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
            self.descriptors[frame] = descriptors_for(res.detections, res.masks, images)
            self.describe_s += time.perf_counter() - t1
            return [d.to_dict() for d in res.detections], {**res.timings_ms, "total": total}

    return Describing(model)


def detect_frames(ds: Dataset, frames: list[int], scene_id: str,
                  descriptors: list[np.ndarray] | None = None
                  ) -> tuple[list[np.ndarray], float]:
    """The detector's defaults through the replay path; per frame (N, 2) positions.
    ``descriptors``, when given, receives per frame the (N, D) appearance descriptors."""
    from service.core.config import find_shipped_model
    from service.replay import LocalBackend, ReplayOptions, batch_background, replay
    from service.runtime import load_model

    path = find_shipped_model()
    model = load_model(path) if path is not None else None
    backend = _describing_backend(model) if descriptors is not None else LocalBackend(model)
    everything = ds.split("all")
    # Replay the prefix of the dataset's frames that holds the wanted ones.
    opts = ReplayOptions(split="all", scene_id=scene_id, progress=False,
                         background=batch_background(ds),
                         max_frames=everything.index(frames[-1]) + 1)
    t0 = time.perf_counter()
    res = replay(ds, backend, opts)  # type: ignore[arg-type]
    secs = time.perf_counter() - t0
    if descriptors is not None:
        got = backend.descriptors  # type: ignore[attr-defined]
        descriptors += [got.get(f, np.zeros((0, 192), np.float32)) for f in frames]
        ms = 1000 * backend.describe_s / len(frames)  # type: ignore[attr-defined]
        print(f"  appearance descriptors: {ms:.1f} ms per frame set")
    pred = res.predictions
    if res.failed:
        log.warning("%d frames failed: %s", len(res.failed), res.failed[:3])
    if res.metrics is not None:
        print(f"  detector ({'ONNX ' + model.name if model else 'cardboard'} depth): "
              f"{res.metrics.summary()}")
    return [pred[pred[:, 0] == f, 1:3] for f in frames], secs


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


def run_site(name: str, ds: Dataset, frames: list[int], times: list[float],
             threshold: float, score: list[int] | None = None,
             appearance: TrackerConfig | None = None) -> list[np.ndarray]:
    """Track over ``frames``; score (motmetrics) on ``score`` (default all of them).
    ``appearance``: the appearance settings of the two appearance rows (``None``: none)."""
    print(f"\n## {name}: {len(frames)} frame sets, cameras {ds.calibration.names}")
    descs: list[np.ndarray] | None = [] if appearance is not None else None
    dets, secs = detect_frames(ds, frames, scene_id=name, descriptors=descs)
    print(f"  detection: {secs:.1f} s for {len(frames)} frame sets")
    gts = [ds.ground_truth(f).positions for f in frames]
    rows: list[tuple[str, list[np.ndarray], TrackerConfig, list[np.ndarray] | None]] = [
        ("tracker on detections (defaults)", dets, TrackerConfig(), None),
        ("tracker on detections, no bridging", dets, TrackerConfig(bridge=0), None),
        ("tracker on GT positions (tracker alone)", gts, TrackerConfig(), None),
    ]
    if appearance is not None:
        w = appearance.appearance_weight
        rows += [
            (f"tracker on detections + appearance (weight {w:g})", dets,
             replace(appearance, reid_s=0.0), descs),
            (f"tracker on detections + appearance (weight {w:g}) + re-id "
             f"({appearance.reid_s:g} s, distance {appearance.reid_max_distance:g})", dets,
             appearance, descs),
        ]
    print(f"  defaults: {TrackerConfig().to_dict()}")
    keep = [i for i, f in enumerate(frames) if score is None or f in set(score)]
    if score is not None:
        print(f"  scored on {len(keep)} of the {len(frames)} tracked frame sets")
    header = ("  | run | thr | MOTA | IDF1 | ID sw | MOTP (m) | precision | recall | MT | ML "
              "| GT ids | ms/set |")
    print(header)
    print("  |" + " --- |" * 12)
    for label, pos, cfg, d in rows:
        t0 = time.perf_counter()
        ups = track_sequence(pos, times, cfg, d)
        ms = 1000 * (time.perf_counter() - t0) / max(len(pos), 1)
        for thr in sorted({threshold, 0.5}, reverse=True):
            m = mot_summary(ds, [frames[i] for i in keep], [ups[i] for i in keep], thr)
            print(f"  | {label} | {thr:.1f} m | {100 * m['mota']:.1f} | {100 * m['idf1']:.1f} "
                  f"| {int(m['num_switches'])} | {m['motp']:.3f} | {100 * m['precision']:.1f} "
                  f"| {100 * m['recall']:.1f} | {int(m['mostly_tracked'])} "
                  f"| {int(m['mostly_lost'])} | {int(m['num_unique_objects'])} | {ms:.2f} |")
    return dets


def stream_site(ds: Dataset, frames: list[int], replay_dets: list[np.ndarray],
                threshold: float, fps: float) -> None:
    """The same site as lossless videos through ``dchm run`` (the stream path, its own
    tracker): are the detections those of the replay, and what are its track metrics?"""
    import json
    from types import SimpleNamespace

    from dchm.cli import main as dchm
    from dchm.simulation import write_videos

    videos = write_videos(ds.root, fps=fps)
    events = ds.root / "events.jsonl"
    argv = ["run", "--dataset", str(ds.root), "--events", str(events), "--no-progress"]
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
    print(f"\n  dchm run over the 4 videos: {len(evs)} frame sets in {secs:.1f} s; detections "
          f"equal to the replay's in every frame set: {same}")
    ups = [SimpleNamespace(tracks=[SimpleNamespace(**t) for t in by_index[f]["tracks"]])
           for f in frames]
    for thr in sorted({threshold, 0.5}, reverse=True):
        m = mot_summary(ds, frames, ups, thr)  # type: ignore[arg-type]
        print(f"  | stream's own tracker (dchm run) | {thr:.1f} m | {100 * m['mota']:.1f} "
              f"| {100 * m['idf1']:.1f} | {int(m['num_switches'])} | {m['motp']:.3f} "
              f"| {100 * m['precision']:.1f} | {100 * m['recall']:.1f} "
              f"| {int(m['mostly_tracked'])} | {int(m['mostly_lost'])} "
              f"| {int(m['num_unique_objects'])} |")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=40, help="synthetic frame sets (0.5 s apart)")
    ap.add_argument("--people", type=int, default=12)
    ap.add_argument("--seed", type=int, default=20261215)
    ap.add_argument("--size", default="480x270", help="synthetic image size WxH")
    ap.add_argument("--terrace", default=str(TERRACE))
    ap.add_argument("--terrace-frames", type=int, default=None,
                    help="first N annotated frames of terrace-dev (default all)")
    ap.add_argument("--threshold", type=float, default=1.0, help="match distance, metres")
    ap.add_argument("--skip-synthetic", action="store_true")
    ap.add_argument("--skip-terrace", action="store_true")
    ap.add_argument("--skip-stream", action="store_true",
                    help="do not stream the synthetic site's videos through `dchm run`")
    ap.add_argument("--appearance-weight", type=float, default=1.0,
                    help="appearance rows: metres of cost per unit of appearance distance")
    ap.add_argument("--reid-s", type=float, default=5.0,
                    help="appearance + re-id row: seconds a dropped track may come back")
    ap.add_argument("--reid-max-distance", type=float, default=0.4,
                    help="appearance + re-id row: largest appearance distance of a comeback")
    ap.add_argument("--no-appearance", action="store_true",
                    help="leave out the appearance rows (no descriptors computed)")
    args = ap.parse_args(argv)
    appearance = None if args.no_appearance else TrackerConfig(
        appearance_weight=args.appearance_weight, reid_s=args.reid_s,
        reid_max_distance=args.reid_max_distance)
    logging.basicConfig(level=logging.WARNING)
    try:
        import motmetrics  # noqa: F401
    except ImportError:
        raise SystemExit("tracking_bench: needs motmetrics (pip install -e '.[dev]')") from None

    if not args.skip_synthetic:
        from dchm.simulation import SceneConfig, write_scene

        w, h = (int(v) for v in args.size.lower().split("x"))
        cfg = SceneConfig(cameras=4, people=args.people, frames=args.frames, seed=args.seed,
                          width=w, height=h)
        with tempfile.TemporaryDirectory(prefix="dchm-trackbench-") as tmp:
            write_scene(tmp, cfg)
            ds = Dataset.open(tmp)
            frames = ds.annotated_frames
            times = [f * cfg.frame_interval for f in frames]
            dets = run_site(f"synthetic-{args.seed}", ds, frames, times, args.threshold,
                            appearance=appearance)
            if not args.skip_stream:
                stream_site(ds, frames, dets, args.threshold, fps=1.0 / cfg.frame_interval)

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
                     appearance=appearance)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
