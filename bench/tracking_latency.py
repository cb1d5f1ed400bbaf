"""What tracking adds per frame set: appearance descriptors + the tracker, at 30 people.

    python bench/tracking_latency.py [--people 30] [--cameras 4] [--frames 8] [--rounds 5]
                                     [--size 960x540] [--against TREE]

A synthetic site (``dchm simulate``'s generator, Wildtrack layout, ``--people`` walking) is
run through :class:`dchm.Detector` (background from the scene's empty frames, the shipped
depth model when there is one) once, keeping each frame set's detections, masks and
images. Then, ``--rounds`` times over those frame sets, it times what a stream does after
the detector: :meth:`dchm.tracking.Tracker.describe` (one block per camera) and
:meth:`dchm.tracking.Tracker.update` with the default :class:`~dchm.tracking.TrackerConfig`,
beside the position-only tracker. Prints the median ms per frame set of each, the
detector's own median time for scale, and whether descriptors + tracker stay within the
10 ms budget. Timings are this machine's; compare them as ratios to the detector's.

``--against TREE`` (a checkout of another commit, e.g. a ``git worktree``): the same
frame sets are also described and tracked by that tree's ``dchm.tracking`` and
``dchm.appearance`` (imported as a separate package), rounds interleaved with this tree's,
and the bench prints both medians and candidate / baseline ratios: what to read on a
machine whose speed drifts from minute to minute.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

BUDGET_MS = 10.0


def load_tree(tree: Path, name: str = "dchm_baseline"):  # type: ignore[no-untyped-def]
    """Another checkout's ``dchm`` package as ``name`` (its relative imports stay inside it);
    returns its ``tracking`` module."""
    import importlib
    import importlib.util

    pkg = Path(tree) / "dchm"
    if not (pkg / "tracking.py").is_file():
        raise SystemExit(f"--against {tree}: no dchm/tracking.py there")
    spec = importlib.util.spec_from_file_location(name, pkg / "__init__.py",
                                                  submodule_search_locations=[str(pkg)])
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return importlib.import_module(f"{name}.tracking")


def time_tracking(tracking, sets, names, config=None):  # type: ignore[no-untyped-def]
    """One round over ``sets`` with ``tracking``'s Tracker (``config``, default its
    defaults): per frame set (descriptor ms, tracker ms)."""
    tracker = tracking.Tracker(config if config is not None else tracking.TrackerConfig())
    out = []
    for i, (res, images) in enumerate(sets):
        pos = np.array([[d.x, d.y] for d in res.detections]).reshape(-1, 2)
        t0 = time.perf_counter()
        desc = tracker.describe(res.detections, res.masks, images, names)
        t1 = time.perf_counter()
        tracker.update(pos, 0.5 * i, desc)
        t2 = time.perf_counter()
        out.append(((t1 - t0) * 1000.0, (t2 - t1) * 1000.0))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--people", type=int, default=30)
    ap.add_argument("--cameras", type=int, default=4)
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--size", default="960x540", help="image size WxH")
    ap.add_argument("--against", type=Path, default=None,
                    help="another checkout: time its tracker beside this one, as ratios")
    args = ap.parse_args(argv)
    base = load_tree(args.against) if args.against is not None else None

    from dchm import Detector
    from dchm import tracking as mine
    from dchm.datasets import Dataset
    from dchm.simulation import SceneConfig, write_scene
    from dchm.tracking import TrackerConfig

    w, h = (int(v) for v in args.size.lower().split("x"))
    cfg = SceneConfig(cameras=args.cameras, people=args.people, frames=args.frames,
                      width=w, height=h, seed=20261218)
    with tempfile.TemporaryDirectory(prefix="dchm-tracklat-") as tmp:
        write_scene(tmp, cfg)
        ds = Dataset.open(tmp)
        det = Detector(ds.calibration)
        bgs = ds.backgrounds()
        det.segmenter.fit({c: [bgs[c]] for c in ds.calibration.names})
        sets, det_ms = [], []
        for f in ds.frames:
            images = ds.load_frame(f).images
            t0 = time.perf_counter()
            res = det.detect(images)
            det_ms.append((time.perf_counter() - t0) * 1000.0)
            sets.append((res, images))
    names = list(ds.calibration.names)
    people = np.mean([len(r.detections) for r, _ in sets])
    desc_ms, track_ms, plain_ms = [], [], []
    for _ in range(args.rounds):
        for d, t in time_tracking(mine, sets, names):
            desc_ms.append(d)
            track_ms.append(t)
        # position only: describe() gives None at once, so its time is the tracker's
        plain_ms += [t for _, t in time_tracking(mine, sets, names,
                                                  TrackerConfig.position_only())]
    if base is not None:
        runs: dict[str, list[tuple[float, float]]] = {"baseline": [], "candidate": []}
        for _ in range(args.rounds):
            runs["baseline"] += time_tracking(base, sets, names)
            runs["candidate"] += time_tracking(mine, sets, names)
        med = {k: np.median(np.array(v), axis=0) for k, v in runs.items()}
        print(f"against {args.against}: median ms / frame set, rounds interleaved")
        print("| tree | descriptors | tracker | total |\n| --- | ---: | ---: | ---: |")
        for k in ("baseline", "candidate"):
            print(f"| {k} | {med[k][0]:.2f} | {med[k][1]:.2f} | {med[k].sum():.2f} |")
        b, c = med["baseline"], med["candidate"]
        print(f"candidate / baseline: descriptors {c[0] / b[0]:.3f}, tracker "
              f"{c[1] / b[1]:.3f}, total {c.sum() / b.sum():.3f}")
    d, t, p = (float(np.median(v)) for v in (desc_ms, track_ms, plain_ms))
    total = d + t
    print(f"site: {args.cameras} cameras {w}x{h}, {args.people} people walking, "
          f"{people:.1f} detections per frame set, {len(sets)} frame sets x {args.rounds} rounds")
    print("| step | median ms / frame set |\n| --- | ---: |")
    print(f"| detector (Detector.detect, for scale) | {np.median(det_ms):.1f} |")
    print(f"| appearance descriptors (Tracker.describe, per camera) | {d:.2f} |")
    print(f"| tracker, defaults (appearance) | {t:.2f} |")
    print(f"| tracker, position only | {p:.2f} |")
    print(f"| tracking total (descriptors + tracker) | {total:.2f} |")
    print(f"tracking adds {total:.2f} ms per frame set ({100 * total / np.median(det_ms):.1f} % "
          f"of the detector): {'within' if total <= BUDGET_MS else 'OVER'} the "
          f"{BUDGET_MS:g} ms budget")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
