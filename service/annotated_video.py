"""An annotated video of a stream: per frame set, the camera tiles with each person's ground
point and track id beside a bird's-eye map with the tracks and their trails (what the live
page shows), encoded by FFmpeg (``dchm run --save-video OUT.mp4``).

The drawing follows the live page and the PNG plots: solid circle = a tracked person
(colour and number: track id), dashed = bridged (missed this frame set, drawn where
predicted), small grey = a detection not yet a track; the map has x to the right and y up.
Frames go to ``ffmpeg`` (on ``PATH``) as raw RGB on its standard input: H.264, yuv420p,
playable everywhere.
"""

from __future__ import annotations

import colorsys
import shutil
import subprocess
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from dchm.calibration import Calibration

__all__ = ["AnnotatedVideo", "VideoError", "track_colour", "compose_frame"]

#: Width of one camera tile in the video, pixels (tiles sit two to a row).
TILE_WIDTH = 480
#: Height of the title strip and the legend strip, pixels.
STRIP = 28
#: Frame sets of trail kept per track (as the live page).
TRAIL = 30
GREY = (187, 187, 187)
CAMERA = (51, 153, 255)


class VideoError(ValueError):
    """The video cannot be written (no ffmpeg, ffmpeg failed); the message says why."""


def track_colour(track_id: int | None) -> tuple[int, int, int]:
    """RGB 0-255 of a track id: the live page's ``hsl(id * 137.508, 85 %, 60 %)``."""
    if track_id is None:
        return GREY
    r, g, b = colorsys.hls_to_rgb(((track_id * 137.508) % 360) / 360.0, 0.6, 0.85)
    return int(r * 255), int(g * 255), int(b * 255)


def _circle(img: np.ndarray, c: tuple[float, float], r: int, colour: tuple[int, int, int],
            thickness: int, dashed: bool) -> None:
    centre = (int(round(c[0])), int(round(c[1])))
    if not dashed:
        cv2.circle(img, centre, r, colour, thickness, cv2.LINE_AA)
        return
    for a in range(0, 360, 40):  # 20 degrees drawn, 20 left out
        cv2.ellipse(img, centre, (r, r), 0, a, a + 20, colour, thickness, cv2.LINE_AA)


def _text(img: np.ndarray, text: str, org: tuple[float, float], colour: tuple[int, int, int],
          scale: float = 0.5, backdrop: bool = False) -> None:
    """Text kept inside the picture (shifted left / down near an edge); ``backdrop``: on a
    dark box, readable on any picture."""
    (w, h), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    x = int(min(max(2, org[0]), img.shape[1] - w - 2))
    y = int(min(max(h + 2, org[1]), img.shape[0] - 3))
    if backdrop:
        cv2.rectangle(img, (x - 3, y - h - 3), (x + w + 3, y + base + 1), (0, 0, 0), -1)
    cv2.putText(img, text, (x, y), cv2.FONT_HERSHEY_SIMPLEX, scale, colour, 1, cv2.LINE_AA)


class _Layout:
    """Sizes fixed for the whole video (the encoder needs one frame size): tiles two to a
    row at ``TILE_WIDTH``, the map as tall as the tiles, even sizes throughout."""

    def __init__(self, cal: Calibration) -> None:
        self.cal = cal
        cams = cal.cameras
        self.scale = {c.name: TILE_WIDTH / c.width for c in cams}
        self.tile_h = int(max(round(c.height * self.scale[c.name]) for c in cams))
        self.rows = (len(cams) + 1) // 2
        self.tiles_w = 2 * TILE_WIDTH if len(cams) > 1 else TILE_WIDTH
        self.body_h = self.rows * self.tile_h
        (gx0, gx1), (gy0, gy1) = cal.ground.x_range, cal.ground.y_range
        pad = 0.05 * max(gx1 - gx0, gy1 - gy0, 1.0)
        x0, x1, y0, y1 = gx0 - pad, gx1 + pad, gy0 - pad, gy1 + pad
        for c in cams:  # cameras in view, as the PNG plots
            x0, x1 = min(x0, c.center[0] - 0.5), max(x1, c.center[0] + 0.5)
            y0, y1 = min(y0, c.center[1] - 0.5), max(y1, c.center[1] + 0.5)
        self.extent = (x0, x1, y0, y1)
        self.margin = 10  # around the map; on its right also room for camera names
        self.map_sc = (self.body_h - 2 * self.margin) / (y1 - y0)
        self.map_w = int(round((x1 - x0) * self.map_sc)) + 2 * self.margin + 40
        self.width = (self.tiles_w + self.map_w + 1) // 2 * 2
        self.height = (self.body_h + 2 * STRIP + 1) // 2 * 2

    def map_px(self, x: float, y: float) -> tuple[float, float]:
        x0, _, _, y1 = self.extent
        return (self.tiles_w + self.margin + (x - x0) * self.map_sc,
                STRIP + self.margin + (y1 - y) * self.map_sc)


def compose_frame(layout: _Layout, event: Mapping[str, Any],
                  images: Mapping[str, np.ndarray | None],
                  trails: Mapping[int, list[tuple[float, float]]]) -> np.ndarray:
    """One video frame (``layout.height``, ``layout.width``, 3) uint8 RGB of a stream
    answer (``event``: the ``frameset`` message) and its frames (camera -> RGB at the
    calibration's size, ``None`` for a camera left out)."""
    img = np.full((layout.height, layout.width, 3), 17, np.uint8)
    cal = layout.cal
    for k, cam in enumerate(cal.cameras):
        s = layout.scale[cam.name]
        ox, oy = (k % 2) * TILE_WIDTH, STRIP + (k // 2) * layout.tile_h
        w, h = TILE_WIDTH, int(round(cam.height * s))
        tile = img[oy:oy + h, ox:ox + w]
        pic = images.get(cam.name)
        if pic is not None:
            tile[:] = cv2.resize(pic, (w, h), interpolation=cv2.INTER_AREA)
        for tr in event["tracks"]:
            det = tr["detection"]
            p = event["detections"][det]["pixels"].get(cam.name) if det >= 0 else \
                tr["pixels"].get(cam.name)
            if p is None:
                continue
            col = track_colour(tr["id"])
            _circle(tile, (p[0] * s, p[1] * s), 9, col, 2, tr["bridged"])
            _text(tile, str(tr["id"]), (p[0] * s + 10, p[1] * s - 8), col)
        for d in event["detections"]:
            p = d["pixels"].get(cam.name)
            if d["track"] is None and p is not None:
                _circle(tile, (p[0] * s, p[1] * s), 6, GREY, 1, False)
        state = "" if pic is not None else " (left out)"
        _text(tile, f"{cam.name} - set {event['frame_set']}{state}", (6, 18), (255, 255, 255),
              backdrop=True)
    # The map.
    (gx0, gx1), (gy0, gy1) = cal.ground.x_range, cal.ground.y_range
    a, b = layout.map_px(gx0, gy1), layout.map_px(gx1, gy0)
    cv2.rectangle(img, (int(a[0]), int(a[1])), (int(b[0]), int(b[1])), (40, 40, 40), -1)
    cv2.rectangle(img, (int(a[0]), int(a[1])), (int(b[0]), int(b[1])), (119, 119, 119), 1)
    for cam in cal.cameras:
        u, v = layout.map_px(cam.center[0], cam.center[1])
        cv2.rectangle(img, (int(u) - 4, int(v) - 4), (int(u) + 4, int(v) + 4), CAMERA, -1)
        _text(img[:, layout.tiles_w:], cam.name, (u - layout.tiles_w + 6, v + 4), CAMERA, 0.45)
    for tid, pts in trails.items():
        px = np.array([layout.map_px(x, y) for x, y in pts], np.float64).round()
        if len(px) > 1:
            cv2.polylines(img, [px.astype(np.int32)], False, track_colour(tid), 1,
                          cv2.LINE_AA)
    for d in event["detections"]:
        if d["track"] is None:
            _circle(img, layout.map_px(d["x"], d["y"]), 4, GREY, 1, False)
    for tr in event["tracks"]:
        u, v = layout.map_px(tr["x"], tr["y"])
        col = track_colour(tr["id"])
        _circle(img, (u, v), 6, col, 2, tr["bridged"])
        _text(img[:, layout.tiles_w:], str(tr["id"]), (u - layout.tiles_w + 8, v - 6), col,
              0.45)
    frame = f" (frame {event['frame']})" if event.get("frame") is not None else ""
    _text(img, f"frame set {event['frame_set']}{frame}   people {len(event['detections'])}"
               f"   tracks {len(event['tracks'])}", (6, 19), (255, 255, 255), 0.55)
    _text(img, "solid: tracked (id)   dashed: bridged (predicted)   small grey: not yet a "
               "track   blue: cameras   map: x right, y up (m)",
          (6, layout.height - 9), (190, 190, 190), 0.45)
    return img


class AnnotatedVideo:
    """Writes one frame per :meth:`add` to ``path`` through ``ffmpeg`` at ``fps``.

    ``calibration``: the stream's scene. Raises :class:`VideoError` when ``ffmpeg`` is not
    on ``PATH`` (at construction) or fails.
    """

    def __init__(self, path: str | Path, calibration: Calibration, fps: float,
                 ffmpeg: str | None = None) -> None:
        exe = ffmpeg or shutil.which("ffmpeg")
        if exe is None:
            raise VideoError("--save-video needs ffmpeg on PATH (Debian: apt-get install "
                             "ffmpeg)")
        if not fps > 0:
            raise VideoError(f"video frame rate must be positive, got {fps!r}")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.layout = _Layout(calibration)
        self.trails: dict[int, list[tuple[float, float]]] = {}
        self.frames = 0
        L = self.layout
        cmd = [exe, "-hide_banner", "-loglevel", "error", "-y", "-f", "rawvideo",
               "-pix_fmt", "rgb24", "-s", f"{L.width}x{L.height}", "-r", f"{fps:g}",
               "-i", "-", "-c:v", "libx264", "-pix_fmt", "yuv420p", "-preset", "veryfast",
               "-movflags", "+faststart", str(self.path)]
        self._proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stderr=subprocess.PIPE)

    def _trail(self, event: Mapping[str, Any]) -> None:
        alive = {t["id"] for t in event["tracks"]}
        for t in event["tracks"]:
            pts = self.trails.setdefault(t["id"], [])
            pts.append((t["x"], t["y"]))
            del pts[:-TRAIL]
        for tid in [k for k in self.trails if k not in alive]:
            self.trails[tid].pop(0)
            if not self.trails[tid]:
                del self.trails[tid]

    def add(self, event: Mapping[str, Any], images: Mapping[str, np.ndarray | None]) -> None:
        """One frame set: its answer and camera -> RGB frame."""
        self._trail(event)
        frame = compose_frame(self.layout, event, images, self.trails)
        stdin = self._proc.stdin
        try:
            if stdin is None or stdin.closed:
                raise BrokenPipeError
            stdin.write(frame.tobytes())
        except (BrokenPipeError, OSError):
            raise VideoError(f"ffmpeg stopped: {self._stderr()}") from None
        self.frames += 1

    def _stderr(self) -> str:
        self._proc.wait(timeout=30)
        err = self._proc.stderr.read().decode(errors="replace") if self._proc.stderr else ""
        return err.strip()[-300:] or f"exit {self._proc.returncode}"

    def close(self) -> int:
        """Finish the file; the number of frames written."""
        if self._proc.stdin is not None and not self._proc.stdin.closed:
            self._proc.stdin.close()
        rc = self._proc.wait(timeout=120)
        if rc != 0:
            raise VideoError(f"ffmpeg failed writing {self.path}: {self._stderr()}")
        return self.frames
