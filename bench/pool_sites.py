"""Pool the training bench over several sites: one paired interval over all test frames.

    python bench/train_bench.py --out-dir A --seed 20261213 ...
    python bench/train_bench.py --out-dir B --seed 20261214 --skip-ablation ...
    python bench/pool_sites.py A B [--run superpixel]

Reads each ``DIR/results.json`` and prints, for the last loop of ``--run`` against
cardboard depth and against the first untrained initialisation, the MODA and misalignment
differences over the pooled test frames with a 95 % paired bootstrap interval (frames of
different sites are kept apart; each site contributes all of its test frames). When every
site also holds the gate-off MODA (``per_frame_nogate``), ``last-noGate`` is the same loop
without the detector's consistency gate, and the gate's own share is printed too.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from train_bench import _ci, _totals, paired_ci  # noqa: E402


def pooled(dirs: list[Path], run: str) -> dict[str, dict]:
    """Per-frame rows of the last ``run`` loop, cardboard and untrained, over all sites."""
    rows: dict[str, list[np.ndarray]] = {"last": [], "cardboard": [], "untrained": [],
                                         "last-noGate": []}
    for i, d in enumerate(dirs):
        res = json.loads((d / "results.json").read_text())
        if not res.get(run):
            raise SystemExit(f"pool_sites: {d / 'results.json'} has no {run!r} run")
        last = res[run][-1]
        pairs = [("last", last["per_frame"]), ("cardboard", res["cardboard"][0]["per_frame"]),
                 ("untrained", res["untrained"][0]["per_frame"])]
        if last.get("per_frame_nogate"):
            pairs.append(("last-noGate", last["per_frame_nogate"]))
        for key, per in pairs:
            r = np.asarray(per, float)
            r[:, 0] += 1_000_000 * i  # frame numbers of different sites stay distinct
            rows[key].append(r)
    if len(rows["last-noGate"]) != len(dirs):  # not every site has it: leave it out
        del rows["last-noGate"]
    return {k: {"per_frame": np.concatenate(v)} for k, v in rows.items()}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dirs", type=Path, nargs="+", help="train_bench.py --out-dir folders")
    ap.add_argument("--run", default="superpixel", help="superpixel | pixel-wise")
    args = ap.parse_args(argv)
    p = pooled(args.dirs, args.run)
    n = len(p["last"]["per_frame"])
    for key in p:
        moda, mis = _totals(p[key]["per_frame"])
        print(f"{key:<11} MODA {moda:6.2f}  misalignment {mis:.3f} m  ({n} frames, "
              f"{int(p[key]['per_frame'][:, 4].sum())} people, {len(args.dirs)} sites)")
    for base in ("cardboard", "untrained"):
        c = paired_ci(p["last"], p[base])
        print(f"# last {args.run} loop - {base}: MODA {_ci(c['moda'], '.2f')}, misalignment "
              f"{_ci(c['misalignment_m'], '.3f')} m (95 % paired bootstrap over frames)")
    if "last-noGate" in p:
        for a, b in (("last-noGate", "cardboard"), ("last", "last-noGate")):
            c = paired_ci(p[a], p[b])
            print(f"# {a} - {b}: MODA {_ci(c['moda'], '.2f')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
