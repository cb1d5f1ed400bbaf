"""Frame-to-answer latency and memory of a stream whose cameras outpace the detector.

    python bench/stream_latency.py [--duration 300] [--fps 10] [--cameras 4] [--size 480x270]
                                   [--window 30] [--depth onnx|cardboard]

A synthetic site (``--cameras`` cameras, 12 people) is written as lossless videos at
``--fps`` frames per second and streamed in this process through the service's stream code
(:class:`service.streams.StreamManager`, the newest-set policy, files read at their frame
rate and looped, as live cameras would deliver them), with the detector's defaults (the
shipped ONNX model when there is one). The detector is slower than the cameras, so the
stream must skip frame sets; what this bench checks is that latency and memory stay flat.

Printed: frame sets answered and skipped; frame-to-answer latency p50 / p95 over the first
and the last ``--window`` seconds; the process's resident memory (VmRSS) after the first
window and at the end; and each camera's buffer depth at the end.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def rss_mib() -> float:
    """This process's resident memory, MiB (Linux ``/proc``)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=300.0, help="seconds of streaming")
    ap.add_argument("--fps", type=float, default=10.0, help="each camera's frame rate")
    ap.add_argument("--cameras", type=int, default=4)
    ap.add_argument("--size", default="480x270")
    ap.add_argument("--window", type=float, default=30.0, help="seconds per latency window")
    ap.add_argument("--depth", choices=["onnx", "cardboard"], default=None)
    args = ap.parse_args(argv)

    from dchm.datasets import Dataset
    from dchm.simulation import SceneConfig, write_scene, write_videos
    from service.core.config import Settings, find_shipped_model
    from service.runtime import Runtime, load_model
    from service.state import SceneState
    from service.streams import StreamManager, StreamOptions

    w, h = (int(v) for v in args.size.lower().split("x"))
    with tempfile.TemporaryDirectory(prefix="dchm-latency-") as tmp:
        write_scene(tmp, SceneConfig(cameras=args.cameras, people=12, frames=20, width=w,
                                     height=h, seed=20261216))
        videos = write_videos(tmp, fps=args.fps)
        ds = Dataset.open(tmp)
        path = find_shipped_model() if args.depth in (None, "onnx") else None
        model = load_model(path) if path is not None else None
        rt = Runtime(Settings(no_model=model is None), model=model)
        depth = rt.resolve_depth(args.depth)
        rt.register(SceneState(scene_id="bench", calibration=ds.calibration,
                               backgrounds=ds.backgrounds(), segmenter="background",
                               depth=depth, method="dchm"))  # type: ignore[arg-type]
        manager = StreamManager(rt)
        samples: list[tuple[float, float]] = []  # (seconds since start, latency ms)
        lock = threading.Lock()
        t0 = time.monotonic()

        def on_event(ev: dict) -> None:
            if ev.get("type") == "frameset":
                with lock:
                    samples.append((time.monotonic() - t0, ev["timings_ms"]["latency"]))

        manager.listeners.append(on_event)
        session = manager.start("bench", {k: str(v) for k, v in videos.items()},
                                StreamOptions(policy="newest", realtime=True, loop=True),
                                allow_any_file=True)
        print(f"stream: {args.cameras} cameras at {args.fps:g} fps, {w}x{h}, depth {depth}"
              f"{' (' + model.name + ')' if model and depth == 'onnx' else ''}, "
              f"{args.duration:g} s", flush=True)
        rss_first = None
        next_report = 60.0
        while time.monotonic() - t0 < args.duration:
            time.sleep(1.0)
            el = time.monotonic() - t0
            if rss_first is None and el >= args.window:
                rss_first = rss_mib()
            if el >= next_report:
                st = session.status()
                print(f"  {el:5.0f} s: {st['frame_sets']} frame sets, {st['skipped']} "
                      f"skipped, latency p50 {st['latency_ms']['p50']:.0f} ms, "
                      f"RSS {rss_mib():.0f} MiB", flush=True)
                next_report += 60.0
        st = session.status()
        rss_end = rss_mib()
        manager.stop_all()

    lat = np.array(samples)
    end = lat[:, 0].max() if len(lat) else 0.0
    first = lat[lat[:, 0] <= args.window, 1]
    last = lat[lat[:, 0] >= end - args.window, 1]
    read = sum(c["frames_read"] for c in st["cameras"].values())

    def pct(a: np.ndarray) -> str:
        if a.size == 0:
            return "no samples"
        return (f"p50 {np.percentile(a, 50):.0f} ms, p95 {np.percentile(a, 95):.0f} ms "
                f"({a.size} frame sets)")

    print(f"frame sets answered {st['frame_sets']} ({st['frame_sets'] / end:.2f} / s), "
          f"skipped {st['skipped']}; frames read {read} "
          f"({read / end / args.cameras:.2f} / s per camera)")
    print(f"latency, first {args.window:g} s: {pct(first)}")
    print(f"latency, last {args.window:g} s:  {pct(last)}")
    print(f"memory (VmRSS): {rss_first:.0f} MiB after {args.window:g} s, {rss_end:.0f} MiB "
          f"at {end:.0f} s")
    print("buffers at the end: " + ", ".join(f"{c} {s['buffered']}"
                                            for c, s in st["cameras"].items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
