"""Box quality of the shipped person-box model against annotated per-view boxes.

    python bench/person_boxes.py [--terrace DIR] [--multiviewx DIR] [--stride 1]
                                 [--threads 1] [--write-card] [--out bench/results]

Sites: EPFL Terrace dev (360x288, 4 cameras, annotations in the same frame numbering;
the boxes are loose POM rectangles, wider and taller than the person) and the MultiviewX
sample (1920x1080, 6 cameras, ``annotation_offset=1``; some people near the cameras stand
outside the annotated area and have no box, so they count as false positives here).

Per site and mode (``whole``: the frame resized to 300x300; ``tiles CxR``: overlapping
tiles, each resized to 300x300, merged with the whole-image run), recall and precision
at IoU >= 0.3 and >= 0.5 and score thresholds 0.2 / 0.3 / 0.5. Matching is greedy by
descending score, one detection per annotated box, per image. Annotated boxes are clipped
to the image; boxes fully outside it are dropped. Time: median wall ms per image at the
site's resolution (resize + network + decoding, ``--threads`` onnxruntime threads).

Writes ``OUT/person_boxes.md`` and ``.json``; ``--write-card`` also stores the figures in
``models/person-boxes.json`` under ``"measured"``.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from dchm.datasets import Dataset  # noqa: E402
from dchm.geometry import ground_points  # noqa: E402
from dchm.person_boxes import load_person_boxes  # noqa: E402

SCORES = (0.2, 0.3, 0.5)
IOUS = (0.3, 0.5)
#: score threshold of the diagnostics (the runtime's default)
DIAG_SCORE = 0.3


def iou_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    lo = np.maximum(a[:, None, :2], b[None, :, :2])
    hi = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.clip(hi - lo, 0, None).prod(axis=2)
    area = lambda z: (z[:, 2] - z[:, 0]) * (z[:, 3] - z[:, 1])  # noqa: E731
    return inter / np.maximum(area(a)[:, None] + area(b)[None, :] - inter, 1e-9)


def match_count(det: np.ndarray, gt: np.ndarray, thr: float) -> int:
    """Greedy one-to-one matches of score-sorted ``det`` to ``gt`` at IoU >= thr."""
    if len(det) == 0 or len(gt) == 0:
        return 0
    m = iou_matrix(det, gt)
    used = np.zeros(len(gt), bool)
    n = 0
    for i in range(len(det)):
        row = np.where(used, -1.0, m[i])
        j = int(np.argmax(row))
        if row[j] >= thr:
            used[j] = True
            n += 1
    return n


def diagnose(boxes: np.ndarray, gt: np.ndarray, cam, ground) -> dict[str, int]:
    """Why precision and recall are what they are (IoU >= 0.3, not one-to-one):

    ``stray``: boxes overlapping no annotated box; ``stray_outside``: of those, boxes whose
    bottom centre lands on the ground outside the annotated area (+0.5 m) or nowhere (so
    likely unannotated people, not false alarms); ``occluded`` / ``open``: annotated boxes
    with more than 30 % of their area behind a nearer annotated box (lower bottom edge) or
    not, and ``*_found``: those overlapped by a box.
    """
    m = iou_matrix(boxes, gt) if len(boxes) and len(gt) else np.zeros((len(boxes), len(gt)))
    stray = boxes[(m.max(axis=1) if len(gt) else np.zeros(len(boxes))) < 0.3]
    out = {"stray": len(stray), "stray_outside": 0}
    if len(stray):
        uv = np.stack([(stray[:, 0] + stray[:, 2]) / 2, stray[:, 3]], 1).astype(np.float64)
        pts, d = ground_points(uv, cam)
        out["stray_outside"] = int((~(np.isfinite(d) & ground.contains(pts[:, :2],
                                                                       margin=0.5))).sum())
    occluded = np.zeros(len(gt), bool)
    if len(gt):
        area = (gt[:, 2] - gt[:, 0]) * (gt[:, 3] - gt[:, 1])
        lo = np.maximum(gt[:, None, :2], gt[None, :, :2])
        hi = np.minimum(gt[:, None, 2:], gt[None, :, 2:])
        inter = np.clip(hi - lo, 0, None).prod(axis=2)
        np.fill_diagonal(inter, 0)
        nearer = gt[None, :, 3] > gt[:, None, 3]
        occluded = ((inter * nearer) / area[:, None]).max(axis=1) > 0.3
    found = m.max(axis=0) >= 0.3 if len(boxes) else np.zeros(len(gt), bool)
    out.update(occluded=int(occluded.sum()), occluded_found=int((found & occluded).sum()),
               open=int((~occluded).sum()), open_found=int((found & ~occluded).sum()))
    return out


def gt_boxes(ds: Dataset, frame: int, cam: str, shape: tuple[int, int]) -> np.ndarray:
    H, W = shape
    b = ds.ground_truth(frame).boxes[cam]
    b = b[~np.isnan(b).any(axis=1)].copy()
    b[:, [0, 2]] = np.clip(b[:, [0, 2]], 0, W)
    b[:, [1, 3]] = np.clip(b[:, [1, 3]], 0, H)
    return b[(b[:, 2] - b[:, 0] >= 2) & (b[:, 3] - b[:, 1] >= 2)].astype(np.float32)


def run_site(name: str, ds: Dataset, det, modes: dict, stride: int) -> dict:
    frames = ds.annotated_frames[::stride]
    cams = ds.calibration.names
    counts = {m: {"gt": 0, **{f"det@{s}": 0 for s in SCORES},
                  **{f"tp@{s}@{t}": 0 for s in SCORES for t in IOUS}} for m in modes}
    times: dict[str, list[float]] = {m: [] for m in modes}
    diag: dict[str, dict[str, int]] = {m: {} for m in modes}
    gt_heights: list[float] = []
    shape = None
    for f in frames:
        fs = ds.load_frame(f)
        for c in cams:
            img = fs.images[c]
            shape = img.shape[:2]
            gt = gt_boxes(ds, f, c, shape)
            gt_heights += (gt[:, 3] - gt[:, 1]).tolist()
            for m, fn in modes.items():
                t0 = time.perf_counter()
                boxes, scores = fn(img)
                times[m].append(time.perf_counter() - t0)
                k = counts[m]
                k["gt"] += len(gt)
                d = diagnose(boxes[scores >= DIAG_SCORE], gt, ds.calibration.camera(c),
                             ds.calibration.ground)
                for key, v in d.items():
                    diag[m][key] = diag[m].get(key, 0) + v
                for s in SCORES:
                    keep = scores >= s
                    k[f"det@{s}"] += int(keep.sum())
                    for t in IOUS:
                        k[f"tp@{s}@{t}"] += match_count(boxes[keep], gt, t)
    out = {"site": name, "frames": len(frames), "images": len(frames) * len(cams),
           "resolution": f"{shape[1]}x{shape[0]}" if shape else None,
           "gt_boxes": counts[next(iter(modes))]["gt"],
           "gt_box_height_px_median": float(np.median(gt_heights)) if gt_heights else None,
           "modes": {}}
    for m in modes:
        k = counts[m]
        rows = {}
        for s in SCORES:
            for t in IOUS:
                tp = k[f"tp@{s}@{t}"]
                rows[f"score>={s} IoU>={t}"] = {
                    "recall": tp / max(k["gt"], 1),
                    "precision": tp / max(k[f"det@{s}"], 1),
                    "detections": k[f"det@{s}"], "matched": tp}
        ts = np.asarray(times[m]) * 1000
        out["modes"][m] = {"ms_per_image_median": float(np.median(ts)),
                           "ms_per_image_p90": float(np.percentile(ts, 90)),
                           "metrics": rows, f"diagnostics@score>={DIAG_SCORE}": diag[m]}
    return out


def upscaled(det, image: np.ndarray, factor: int, thr: float):
    """Detect on the image upscaled ``factor`` times (bicubic), boxes back in its pixels.
    The network input is 300x300 whatever the frame, so this only changes the resampling."""
    import cv2

    big = cv2.resize(image, None, fx=factor, fy=factor, interpolation=cv2.INTER_CUBIC)
    boxes, scores = det.detect(big, score_threshold=thr)
    return boxes / factor, scores


def table(results: list[dict]) -> str:
    lines = ["| site | mode | score >= | recall IoU.3 | precision IoU.3 | recall IoU.5 | "
             "precision IoU.5 | boxes/img | ms/img (p50) |",
             "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for r in results:
        for m, v in r["modes"].items():
            for s in SCORES:
                a = v["metrics"][f"score>={s} IoU>=0.3"]
                b = v["metrics"][f"score>={s} IoU>=0.5"]
                lines.append(f"| {r['site']} {r['resolution']} | {m} | {s} | "
                             f"{100 * a['recall']:.1f} | {100 * a['precision']:.1f} | "
                             f"{100 * b['recall']:.1f} | {100 * b['precision']:.1f} | "
                             f"{a['detections'] / r['images']:.2f} | "
                             f"{v['ms_per_image_median']:.0f} |")
    lines += ["", f"Diagnostics at score >= {DIAG_SCORE} (IoU >= 0.3, not one-to-one): "
              "boxes on no annotated box (of which standing outside the annotated area), "
              "and recall of annotated boxes that are open / >30 % behind a nearer one.", "",
              "| site | mode | stray boxes | of which outside area | recall open | "
              "recall occluded |", "| --- | --- | ---: | ---: | ---: | ---: |"]
    for r in results:
        for m, v in r["modes"].items():
            d = v[f"diagnostics@score>={DIAG_SCORE}"]
            lines.append(f"| {r['site']} | {m} | {d['stray']} | {d['stray_outside']} | "
                         f"{100 * d['open_found'] / max(d['open'], 1):.1f} ({d['open']}) | "
                         f"{100 * d['occluded_found'] / max(d['occluded'], 1):.1f} "
                         f"({d['occluded']}) |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    shared = REPO.parent / "shared" / "data"
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--terrace", type=Path, default=shared / "terrace-dev")
    ap.add_argument("--multiviewx", type=Path, default=shared / "multiviewx-sample")
    ap.add_argument("--stride", type=int, default=1, help="every n-th annotated Terrace frame")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", type=Path, default=REPO / "bench" / "results")
    ap.add_argument("--write-card", action="store_true")
    args = ap.parse_args(argv)

    det = load_person_boxes(REPO / "models", threads=args.threads, score_threshold=min(SCORES))
    lo = min(SCORES)
    sites = []
    if args.terrace.is_dir():
        modes = {"whole": lambda im: det.detect(im, score_threshold=lo),
                 "upscaled 2x": lambda im: upscaled(det, im, 2, lo),
                 "whole + tiles 2x2": lambda im: det.detect_tiled(im, grid=(2, 2),
                                                                  score_threshold=lo)}
        sites.append(("terrace", Dataset.open(args.terrace), modes, args.stride))
    if args.multiviewx.is_dir():
        modes = {"whole": lambda im: det.detect(im, score_threshold=lo),
                 "whole + tiles 2x2": lambda im: det.detect_tiled(im, grid=(2, 2),
                                                                  score_threshold=lo),
                 "whole + tiles 3x2": lambda im: det.detect_tiled(im, grid=(3, 2),
                                                                  score_threshold=lo),
                 "whole + tiles 4x3": lambda im: det.detect_tiled(im, grid=(4, 3),
                                                                  score_threshold=lo)}
        sites.append(("multiviewx", Dataset.open(args.multiviewx, annotation_offset=1), modes, 1))
    results = []
    for name, ds, modes, stride in sites:
        t0 = time.perf_counter()
        results.append(run_site(name, ds, det, modes, stride))
        print(f"{name}: {results[-1]['images']} images in {time.perf_counter() - t0:.0f} s",
              file=sys.stderr)
    md = table(results)
    print(md)
    meta = {"model": det.name, "model_sha256": det.card.get("sha256"),
            "threads": args.threads, "machine": f"{platform.machine()}, "
            f"{platform.processor() or 'cpu'}, shared CPU (timings under load)",
            "command": "python bench/person_boxes.py " + " ".join(argv if argv is not None
                                                                 else sys.argv[1:]),
            "protocol": "greedy one-to-one matching by descending score per image; annotated "
                        "boxes clipped to the image", "sites": results}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "person_boxes.md").write_text(md + "\n")
    (args.out / "person_boxes.json").write_text(json.dumps(meta, indent=1) + "\n")
    if args.write_card:
        card_path = det.path.with_suffix(".json")
        card = json.loads(card_path.read_text())
        card["measured"] = meta
        card_path.write_text(json.dumps(card, indent=1) + "\n")
        print(f"wrote measurements into {card_path}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
