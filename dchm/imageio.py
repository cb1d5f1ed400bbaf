"""Image, label and depth file I/O (the edge; the core works on arrays).

Conventions: colour images in the core are (H, W, 3) uint8 **RGB**; label images are
(H, W) int32 with 0 = background; depth maps are (H, W) float32 metres with 0 = unknown.
On disk, labels are 16-bit PNG and depth is 16-bit PNG in millimetres.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

__all__ = [
    "ImageDecodeError",
    "ImageInfo",
    "image_info",
    "decode_image",
    "decode_label_png",
    "encode_image",
    "shrink_image",
    "read_image",
    "write_image",
    "read_label",
    "write_label",
    "read_depth",
    "write_depth",
    "DEPTH_PNG_SCALE",
]

#: Depth PNGs store millimetres: metres * 1000, uint16 (max 65.535 m).
DEPTH_PNG_SCALE = 1000.0


class ImageDecodeError(ValueError):
    """Bytes that are not a decodable image."""


@dataclass(frozen=True)
class ImageInfo:
    """What a PNG or JPEG header says, read without decoding.

    format: ``"png"`` or ``"jpeg"``; width, height: pixels; bit_depth: bits per sample;
    channels: samples per pixel (PNG colour type / JPEG components).
    """

    format: str
    width: int
    height: int
    bit_depth: int
    channels: int


_PNG_CHANNELS = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}


def image_info(data: bytes) -> ImageInfo | None:
    """The header of a PNG (IHDR) or JPEG (SOF marker) without decoding; ``None`` otherwise."""
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        if len(data) < 26 or data[12:16] != b"IHDR":
            return None
        w, h = struct.unpack(">II", data[16:24])
        return ImageInfo("png", int(w), int(h), data[24], _PNG_CHANNELS.get(data[25], 0))
    if data[:2] != b"\xff\xd8":
        return None
    i, n = 2, len(data)
    while i + 4 <= n:
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            i += 2
            continue
        seg_len = struct.unpack(">H", data[i + 2:i + 4])[0]
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            if i + 10 > n:
                return None
            bits = data[i + 4]
            h, w = struct.unpack(">HH", data[i + 5:i + 9])
            return ImageInfo("jpeg", int(w), int(h), int(bits), int(data[i + 9]))
        if marker == 0xDA:  # start of scan before any frame header
            return None
        i += 2 + seg_len
    return None


def _check_header(info: ImageInfo | None, name: str, size: tuple[int, int] | None,
                  max_pixels: int | None) -> None:
    if info is None:
        raise ImageDecodeError(f"{name}: not a PNG or JPEG image (or its header is cut)")
    if info.width < 1 or info.height < 1:
        raise ImageDecodeError(f"{name}: header says {info.width}x{info.height} pixels")
    if max_pixels is not None and info.width * info.height > max_pixels:
        raise ImageDecodeError(
            f"{name}: header says {info.width}x{info.height} = {info.width * info.height} "
            f"pixels, more than the limit of {max_pixels}")
    if size is not None and (info.width, info.height) != tuple(size):
        raise ImageDecodeError(
            f"{name}: image is {info.width}x{info.height} (W x H) but the camera is "
            f"calibrated for {size[0]}x{size[1]}")


def decode_image(data: bytes, name: str = "image", *, size: tuple[int, int] | None = None,
                 max_pixels: int | None = None, factor: int = 1, strict: bool = False
                 ) -> np.ndarray:
    """Encoded bytes -> (H / factor, W / factor, 3) uint8 RGB: the one image decode path.

    ``strict`` (what the service uses): only PNG and JPEG, whose header is read first, so a
    size other than ``size`` (W, H) or more than ``max_pixels`` pixels is refused before
    anything is decoded; JPEG goes through libjpeg-turbo (simplejpeg) with warnings as
    errors, so corrupt scan data is refused too (PNG carries CRCs that libpng checks).
    ``factor`` 2 / 4 / 8 decodes a JPEG straight at that reduction (DCT scaling); other
    images are resized (area) to ``(W // factor, H // factor)``.

    Not strict (files on disk): any format OpenCV reads, checked after decoding.
    Raises :class:`ImageDecodeError` naming ``name`` and what is wrong.
    """
    if not data:
        raise ImageDecodeError(f"{name}: empty image data")
    info = image_info(data)
    if strict or info is not None:
        if strict or size is not None or max_pixels is not None:
            _check_header(info, name, size, max_pixels)
    if strict and info is not None and info.format == "jpeg":
        import simplejpeg

        w, h = info.width // factor, info.height // factor
        try:
            img = simplejpeg.decode_jpeg(data, colorspace="RGB", strict=True,
                                         min_height=h if factor > 1 else 0,
                                         min_width=w if factor > 1 else 0)
        except ValueError as exc:
            raise ImageDecodeError(f"{name}: corrupt JPEG ({exc})") from None
        rgb = np.ascontiguousarray(img)
    else:
        flags = cv2.IMREAD_COLOR
        if info is not None and info.format == "jpeg":
            flags = _REDUCED_FLAGS.get(factor, cv2.IMREAD_COLOR)
        img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), flags)
        if img is None:
            raise ImageDecodeError(f"{name}: cannot decode image ({len(data)} bytes)")
        rgb = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    if size is not None:
        if info is None and rgb.shape[:2] != (size[1], size[0]):
            raise ImageDecodeError(
                f"{name}: image is {rgb.shape[1]}x{rgb.shape[0]} (W x H) but the camera is "
                f"calibrated for {size[0]}x{size[1]}")
        want = (size[1] // factor, size[0] // factor)
        if rgb.shape[:2] != want:
            rgb = shrink_image(rgb, want[1], want[0])
    return rgb


_REDUCED_FLAGS = {2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4,
                  8: cv2.IMREAD_REDUCED_COLOR_8}


def decode_label_png(data: bytes, name: str, *, size: tuple[int, int] | None = None,
                     max_pixels: int | None = None) -> np.ndarray:
    """A one-channel 8- or 16-bit PNG (labels, millimetre depth) -> (H, W) uint16.

    The header is checked first (format, one channel, bit depth, ``size`` (W, H),
    ``max_pixels``), so nothing outside those bounds is decoded; floats, NaN and negative
    values cannot occur in such a PNG. Raises :class:`ImageDecodeError`.
    """
    if not data:
        raise ImageDecodeError(f"{name}: empty image data")
    info = image_info(data)
    if info is None or info.format != "png":
        raise ImageDecodeError(f"{name}: expected a one-channel 8- or 16-bit PNG")
    if info.channels != 1 or info.bit_depth not in (8, 16) or data[25] == 3:
        raise ImageDecodeError(
            f"{name}: expected a one-channel (grey) 8- or 16-bit PNG, got {info.channels} "
            f"channel(s) of {info.bit_depth} bits")
    _check_header(info, name, size, max_pixels)
    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None or img.ndim != 2:
        raise ImageDecodeError(f"{name}: cannot decode PNG ({len(data)} bytes)")
    return img.astype(np.uint16, copy=False)


def shrink_image(img: np.ndarray, width: int, height: int) -> np.ndarray:
    """Resize an image to (width, height) pixels the same way from any larger size.

    Halves (``INTER_AREA``: exact 2 x 2 means) while the half still covers the target, then
    ``INTER_AREA`` the rest of the way. A JPEG decoded at 1/2 by the decoder
    (``IMREAD_REDUCED_COLOR_2``, the service's reduced decode) and the same file decoded in
    full then reach nearly the same pixels (about 0.3 RGB units apart), where one
    ``INTER_AREA`` from each size differs by 1.3 on average and 12 at the 99th
    percentile: enough to show as foreground against a background made the other way.
    Upscaling, and sizes already equal, are one plain ``INTER_AREA`` / no-op.

    img: (H, W) or (H, W, C) array (uint8 or float32). Returns (height, width[, C]).
    """
    a = np.asarray(img)
    w, h = int(width), int(height)
    if a.shape[:2] == (h, w):
        return a
    while a.shape[1] >= 2 * w and a.shape[0] >= 2 * h:
        a = cv2.resize(a, (a.shape[1] // 2, a.shape[0] // 2), interpolation=cv2.INTER_AREA)
    if a.shape[:2] != (h, w):
        a = cv2.resize(a, (w, h), interpolation=cv2.INTER_AREA)
    return a


def encode_image(rgb: np.ndarray, ext: str = ".jpg", quality: int = 90) -> bytes:
    """(H, W, 3) uint8 RGB -> encoded bytes (``.jpg`` or ``.png``)."""
    params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)] if ext.lower() in (".jpg", ".jpeg") else []
    ok, buf = cv2.imencode(ext, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), params)
    if not ok:
        raise ImageDecodeError(f"cannot encode image as {ext}")
    return buf.tobytes()


def read_image(path: str | Path) -> np.ndarray:
    """Read an image file -> (H, W, 3) uint8 RGB (by content, whatever the extension)."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"image not found: {p}")
    return decode_image(p.read_bytes(), str(p))


def write_image(path: str | Path, rgb: np.ndarray, quality: int = 92) -> None:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_bytes(encode_image(rgb, p.suffix or ".png", quality))


def read_label(path: str | Path) -> np.ndarray:
    """16-bit label PNG -> (H, W) int32, 0 = background."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise FileNotFoundError(f"label image not found or unreadable: {path}")
    if img.ndim == 3:
        img = img[..., 0]
    return img.astype(np.int32)


def write_label(path: str | Path, labels: np.ndarray) -> None:
    if labels.min(initial=0) < 0 or labels.max(initial=0) > 65535:
        raise ValueError("labels must lie in [0, 65535] to be stored as 16-bit PNG")
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(p), labels.astype(np.uint16))


def read_depth(path: str | Path) -> np.ndarray:
    """16-bit millimetre depth PNG -> (H, W) float32 metres, 0 = unknown."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise FileNotFoundError(f"depth image not found or unreadable: {path}")
    return img.astype(np.float32) / DEPTH_PNG_SCALE


def write_depth(path: str | Path, depth: np.ndarray) -> None:
    """(H, W) metres -> 16-bit millimetre PNG; non-finite and <= 0 stored as 0."""
    d = np.where(np.isfinite(depth) & (depth > 0), depth, 0.0) * DEPTH_PNG_SCALE
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(p), np.clip(np.rint(d), 0, 65535).astype(np.uint16))
