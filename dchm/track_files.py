"""Track files: the ground-plane tracks of a run as plain rows, MOT Challenge text and JSON
lines.

A track point is ``(frame, id, x, y, confidence, bridged)``: the frame number (the
dataset's frame where the run knows it), the track id, the position in metres, the
confidence of the detection assigned to it this frame set (0 when ``bridged``: missed, at
its predicted position).

* rows (``write_track_rows``): ``frame id x y`` per line (what ``dchm run --tracks``
  always wrote);
* MOT Challenge (``write_mot``): ``frame,id,-1,-1,-1,-1,conf,x,y,-1`` per line, the MOT15
  3D form (no image box; world x, y in metres in columns 8 and 9, z unknown), read by
  py-motmetrics and the MOT tool kits; frame numbers as given, not shifted;
* JSON lines (``write_track_jsonl``): one object per frame set, ``{"frame", "frame_set",
  "timestamp", "tracks": [{"id", "x", "y", "vx", "vy", "bridged", "age", "how",
  "association", "confidence"}]}`` (``age``: frame sets since the track was born; ``how``
  and ``association``: how sure its association was, :class:`dchm.tracking.TrackedPoint`).
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["track_points", "write_track_rows", "write_mot", "read_mot", "write_track_jsonl"]


def track_points(records: Iterable[Mapping[str, Any]]) -> np.ndarray:
    """(N, 6) float64 ``[frame, id, x, y, confidence, bridged]`` of frame-set records
    (``{"frame", "tracks": [{"id", "x", "y", "bridged", "confidence"}]}``)."""
    rows = [[r["frame"], t["id"], t["x"], t["y"], t.get("confidence", 0.0),
             float(bool(t.get("bridged")))] for r in records for t in r["tracks"]]
    return np.array(rows, np.float64).reshape(-1, 6)


def write_track_rows(path: str | Path, points: np.ndarray) -> None:
    """``frame id x y`` lines (metres, 4 decimals)."""
    Path(path).write_text("".join(f"{int(p[0])} {int(p[1])} {p[2]:.4f} {p[3]:.4f}\n"
                                  for p in points))


def write_mot(path: str | Path, points: np.ndarray) -> None:
    """MOT Challenge lines ``frame,id,-1,-1,-1,-1,conf,x,y,-1`` (see the module notes)."""
    Path(path).write_text("".join(
        f"{int(p[0])},{int(p[1])},-1,-1,-1,-1,{p[4]:.4f},{p[2]:.4f},{p[3]:.4f},-1\n"
        for p in points))


def read_mot(path: str | Path) -> np.ndarray:
    """(N, 5) ``[frame, id, x, y, conf]`` of a file :func:`write_mot` wrote (or any MOT15
    3D file); raises ``ValueError`` naming the file for a line that is not 10 numbers."""
    p = Path(path)
    text = p.read_text()
    if not text.strip():
        return np.zeros((0, 5))
    try:
        a = np.loadtxt(p, delimiter=",", ndmin=2)
    except ValueError as exc:
        raise ValueError(f"{p}: not MOT Challenge text (10 comma-separated numbers per "
                         f"line): {exc}") from None
    if a.shape[1] != 10:
        raise ValueError(f"{p}: expected 10 columns per line, got {a.shape[1]}")
    return a[:, [0, 1, 7, 8, 6]]


def write_track_jsonl(path: str | Path, records: Sequence[Mapping[str, Any]]) -> None:
    """One JSON object per frame set (see the module notes)."""
    with open(path, "w") as fh:
        for r in records:
            fh.write(json.dumps({"frame": r["frame"], "frame_set": r["frame_set"],
                                 "timestamp": r["timestamp"], "tracks": r["tracks"]},
                                separators=(",", ":")) + "\n")
