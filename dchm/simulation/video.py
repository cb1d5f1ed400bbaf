"""Per-camera video files of a written scene (``dchm simulate --video``).

:func:`write_videos` turns ``DIR/Image_subsets/C<k>/*`` into ``DIR/videos/C<k>.mkv``, one
video per camera, frames in frame-number order at ``fps`` frames per second. The codec is
FFV1 (lossless), so a decoded video frame equals the image file it came from bit for bit
and a stream of the videos gives the same detections as a replay of the frame files.
"""

from __future__ import annotations

from pathlib import Path

import cv2

from ..imageio import read_image
from .config import SimulationError

__all__ = ["VIDEO_DIR", "VIDEO_CODEC", "write_videos"]

#: Folder of the videos inside a scene folder.
VIDEO_DIR = "videos"
#: (FourCC, extension) of the videos: FFV1 in Matroska, lossless, in OpenCV's FFmpeg build.
VIDEO_CODEC = ("FFV1", ".mkv")


def write_videos(root: str | Path, fps: float, cameras: list[str] | None = None,
                 codec: tuple[str, str] = VIDEO_CODEC) -> dict[str, Path]:
    """Write one video per camera of the scene folder ``root``; camera name -> path.

    fps: frames per second (a synthetic scene's is ``1 / frame_interval``). cameras:
    default every ``Image_subsets/*`` folder. Raises :class:`SimulationError` when there
    are no frames, a size is odd or OpenCV cannot write the codec.
    """
    root = Path(root)
    subsets = root / "Image_subsets"
    names = cameras or sorted(p.name for p in subsets.iterdir() if p.is_dir()) \
        if subsets.is_dir() else []
    if not names:
        raise SimulationError(f"{subsets}: no camera folders to make videos of")
    if not fps > 0:
        raise SimulationError(f"videos: fps must be positive, got {fps!r}")
    fourcc, ext = codec
    out_dir = root / VIDEO_DIR
    out_dir.mkdir(parents=True, exist_ok=True)
    paths: dict[str, Path] = {}
    for name in names:
        files = sorted((p for p in (subsets / name).iterdir() if p.stem.isdigit()),
                       key=lambda p: int(p.stem))
        if not files:
            raise SimulationError(f"{subsets / name}: no frames")
        first = read_image(files[0])
        h, w = first.shape[:2]
        if w % 2 or h % 2:
            raise SimulationError(f"videos need an even width and height (OpenCV's writer "
                                  f"drops an odd last row or column); camera {name} is "
                                  f"{w}x{h}")
        path = out_dir / f"{name}{ext}"
        writer = cv2.VideoWriter(str(path), cv2.CAP_FFMPEG, cv2.VideoWriter_fourcc(*fourcc),
                                 float(fps), (w, h))
        if not writer.isOpened():
            raise SimulationError(f"OpenCV cannot write {fourcc} video {path}")
        try:
            for i, f in enumerate(files):
                img = first if i == 0 else read_image(f)
                writer.write(cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        finally:
            writer.release()
        paths[name] = path
    return paths
