"""Side-by-side detector time of two checkouts, alternated so that a busy machine slows both.

    python bench/detect_ab.py BASELINE_CHECKOUT [CANDIDATE_CHECKOUT] [--rounds 2] [--frames 6]
                              [--config JSON]

Each round runs, in a fresh process per checkout, ``Detector.detect`` with the checkout's
default config and shipped ONNX model on the latency bench's scene (7 views at 1920x1080,
30 people, ``bench/latency.py`` writes it to ``/tmp/dchm-bench-latency/c7-p30``), and prints
the median time per frame set of each and their ratio. Use a worktree of the baseline
commit (``git worktree add /tmp/base <commit>``).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

CHILD = r"""
import sys, time, os, json
repo, scene, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
overrides = json.loads(sys.argv[4]) if len(sys.argv) > 4 else {}
sys.path.insert(0, repo)
import numpy as np
from dchm.config import DetectorConfig
from dchm.datasets import Dataset
from dchm.depth import OnnxDepth
from dchm.pipeline import Detector
ds = Dataset.open(scene)
cfg = DetectorConfig.from_dict(overrides) if overrides else DetectorConfig()
det = Detector(ds.calibration, cfg,
               depth=OnnxDepth(os.path.join(repo, "models", "dchm-depth.onnx"), cfg.depth))
bg = ds.backgrounds()
if bg:
    det.segmenter.fit(bg)
frames = [ds.load_frame(f).images for f in ds.frames]
det.detect(frames[0])
ts = []
for k in range(n):
    t = time.perf_counter()
    det.detect(frames[k % len(frames)])
    ts.append(time.perf_counter() - t)
print(1000.0 * float(np.median(ts)))
"""


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("baseline")
    ap.add_argument("candidate", nargs="?", default=str(Path(__file__).resolve().parents[1]))
    ap.add_argument("--scene", default="/tmp/dchm-bench-latency/c7-p30")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--frames", type=int, default=6)
    ap.add_argument("--config", default="",
                    help="DetectorConfig overrides (JSON) for the candidate only, e.g. "
                         "'{\"fusion\": {\"max_side\": 960}}': a setting's cost at one commit")
    a = ap.parse_args(argv)
    if not Path(a.scene).is_dir():
        print(f"detect_ab: no scene at {a.scene}: run python bench/latency.py once first",
              file=sys.stderr)
        return 2
    times: dict[str, list[float]] = {"baseline": [], "candidate": []}
    for r in range(a.rounds):
        for name, repo in (("baseline", a.baseline), ("candidate", a.candidate)):
            extra = [a.config] if (name == "candidate" and a.config) else []
            out = subprocess.run([sys.executable, "-c", CHILD, repo, a.scene, str(a.frames),
                                  *extra], capture_output=True, text=True, check=True)
            ms = float(out.stdout.strip().splitlines()[-1])
            times[name].append(ms)
            print(f"round {r + 1}: {name:9s} {ms:7.0f} ms / frame set ({repo})", flush=True)
    b, c = (sum(v) / len(v) for v in (times["baseline"], times["candidate"]))
    print(f"mean of the round medians: baseline {b:.0f} ms, candidate {c:.0f} ms, "
          f"candidate / baseline = {c / b:.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
