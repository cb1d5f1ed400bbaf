"""``dchm calibration check | convert``: see whether a calibration fits, and write one.

``check`` draws the ground area (its border, a metre grid, the x / y axes and 1.7 m posts
at its corners) onto each camera's image, so that a user sees at once whether the
calibration fits the footage, and prints per camera how much of the area it sees.
``convert`` writes ``calibration.json`` (metres) from the native Wildtrack / MultiviewX
OpenCV XML files or from any calibration :func:`dchm.calibration.load_calibration` reads.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

HELP = ("check: draw the ground area onto each camera's image (is the calibration right?); "
        "convert: write calibration.json from Wildtrack / MultiviewX XML")

POST_HEIGHT = 1.7  # metres: a standing person, drawn at the area's corners


def _action(sub, name: str, about: str, what: str, source: str, source_help: str
            ) -> argparse.ArgumentParser:  # type: ignore[no-untyped-def]
    """One action's parser: its one-line help, its description and its positional input."""
    a = sub.add_parser(name, help=about, description=what)
    a.add_argument(source.lower(), metavar=source, help=source_help)
    return a


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    c = _action(sub, "check", "draw the ground area onto each camera's image",
                "Project the calibrated ground area onto each camera's image and write one "
                "picture per camera (and all of them tiled).", "CALIBRATION",
                "calibration.json, a site folder holding one, or a folder of Wildtrack / "
                "MultiviewX XML calibrations")
    c.add_argument("--images", metavar="DIR", default=None,
                   help="one image per camera, named after it (C1.jpg, C2.png, ...), or a "
                        "site folder (Image_subsets/C<k>/...: the first frame is used); "
                        "default: the calibration's site folder if it has frames, else grey")
    c.add_argument("--frame", type=int, default=None,
                   help="which frame of a site folder to draw on (default: the first)")
    c.add_argument("--grid", type=float, default=1.0, metavar="METRES",
                   help="grid spacing on the ground (default 1 m; 0 = border only)")
    c.add_argument("--out", required=True, metavar="DIR", help="folder for the pictures")
    v = _action(sub, "convert", "write calibration.json (metres) from native XML",
                "Read a calibration (Wildtrack / MultiviewX XML folder, or JSON) and write "
                "it as calibration.json in metres.", "SOURCE",
                "a folder with intrinsic*/ and extrinsic/ (or calibrations/ holding them), "
                "or a calibration JSON")
    v.add_argument("--out", required=True, metavar="calibration.json")
    v.add_argument("--units", choices=["m", "cm", "mm"], default=None,
                   help="units of the XML translations (default: cm for Wildtrack, else m)")
    v.add_argument("--size", type=int, nargs=2, default=None, metavar=("WIDTH", "HEIGHT"),
                   help="image size the XML intrinsics are for (default 1920 1080)")
    v.add_argument("--ground", type=float, nargs=4, default=None,
                   metavar=("X_MIN", "X_MAX", "Y_MIN", "Y_MAX"),
                   help="ground area in metres (default: the public site's own)")


def _site_images(root: Path, names: list[str], frame: int | None) -> dict[str, np.ndarray]:
    from dchm.datasets import Dataset

    ds = Dataset.open(root)
    if not ds.frames:
        return {}
    f = ds.frames[0] if frame is None else frame
    return ds.load_frame(f).images


def _folder_images(folder: Path, names: list[str]) -> dict[str, np.ndarray]:
    from dchm.datasets import IMAGE_SUFFIXES
    from dchm.imageio import read_image

    out = {}
    for n in names:
        for suf in IMAGE_SUFFIXES:
            if (folder / f"{n}{suf}").is_file():
                out[n] = read_image(folder / f"{n}{suf}")
                break
    return out


def _polyline(img: np.ndarray, cam, pts: np.ndarray, colour, thickness: int) -> None:  # type: ignore[no-untyped-def]
    """Draw world points (N, 3), densely sampled, as a line (gaps where they leave view)."""
    import cv2

    from dchm.geometry import project

    uv, z = project(pts, cam)
    big = 4 * max(cam.width, cam.height)
    ok = (z > 0) & np.isfinite(uv).all(axis=1) & (np.abs(np.nan_to_num(uv)) < big).all(axis=1)
    for a, b, oa, ob in zip(uv[:-1], uv[1:], ok[:-1], ok[1:], strict=True):
        if oa and ob:
            cv2.line(img, (int(round(a[0])), int(round(a[1]))),
                     (int(round(b[0])), int(round(b[1]))), colour, thickness, cv2.LINE_AA)


def _segment(p: tuple[float, float, float], q: tuple[float, float, float], n: int = 200
             ) -> np.ndarray:
    t = np.linspace(0.0, 1.0, n)[:, None]
    return np.asarray(p, float) * (1 - t) + np.asarray(q, float) * t


def draw_check(image: np.ndarray, cam, ground, grid: float = 1.0) -> np.ndarray:  # type: ignore[no-untyped-def]
    """A copy of ``image`` (RGB) with the ground area drawn: metre grid (white), border
    (yellow), x axis (red) and y axis (green) from the origin where it lies in the area,
    and 1.7 m posts (cyan) at the corners."""
    import cv2

    img = np.ascontiguousarray(image.copy())
    (x0, x1), (y0, y1) = ground.x_range, ground.y_range
    th = max(1, round(max(cam.width, cam.height) / 640))
    if grid > 0:
        for x in np.arange(np.ceil(x0 / grid) * grid, x1 + 1e-9, grid):
            _polyline(img, cam, _segment((x, y0, 0), (x, y1, 0)), (235, 235, 235), th)
        for y in np.arange(np.ceil(y0 / grid) * grid, y1 + 1e-9, grid):
            _polyline(img, cam, _segment((x0, y, 0), (x1, y, 0)), (235, 235, 235), th)
    corners = [(x0, y0, 0), (x1, y0, 0), (x1, y1, 0), (x0, y1, 0)]
    for a, b in zip(corners, corners[1:] + corners[:1], strict=True):
        _polyline(img, cam, _segment(a, b), (255, 215, 0), 2 * th)
    if x0 <= 0 <= x1 and y0 <= 0 <= y1:
        _polyline(img, cam, _segment((0, 0, 0), (min(1.0, x1), 0, 0)), (230, 30, 30), 3 * th)
        _polyline(img, cam, _segment((0, 0, 0), (0, min(1.0, y1), 0)), (30, 200, 30), 3 * th)
    for x, y, _ in corners:
        _polyline(img, cam, _segment((x, y, 0), (x, y, POST_HEIGHT), 20), (0, 220, 255), 2 * th)
    cv2.putText(img, cam.name, (6, 18 * th), cv2.FONT_HERSHEY_SIMPLEX, 0.6 * th,
                (255, 255, 255), 2 * th, cv2.LINE_AA)
    return img


def coverage(cam, ground) -> tuple[float, float]:  # type: ignore[no-untyped-def]
    """(fraction of the ground area the camera sees, fraction of its image that is ground
    area)."""
    from dchm.geometry import ground_mask, in_image, project

    gx, gy = np.meshgrid(np.linspace(*ground.x_range, 61), np.linspace(*ground.y_range, 61))
    pts = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1)
    uv, z = project(pts, cam)
    seen = float(np.mean(in_image(uv, cam) & (z > 0)))
    return seen, float(np.mean(ground_mask(cam, ground)))


def check(args: argparse.Namespace) -> int:
    from dchm.calibration import load_calibration
    from dchm.imageio import write_image

    src = Path(args.calibration)
    cal = load_calibration(src)
    names = cal.names
    images: dict[str, np.ndarray] = {}
    img_src = Path(args.images) if args.images else (src if src.is_dir() else src.parent)
    if (img_src / "Image_subsets").is_dir():
        images = _site_images(img_src, names, args.frame)
    elif args.images:
        images = _folder_images(img_src, names)
        if not images:
            raise ValueError(f"--images {img_src}: no image named after a camera "
                             f"({', '.join(names)}) and no Image_subsets/ folder")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tiles, blind = [], []
    g = cal.ground
    print(f"ground area x {g.x_range[0]:g}..{g.x_range[1]:g} m, y {g.y_range[0]:g}.."
          f"{g.y_range[1]:g} m; {len(names)} cameras")
    for cam in cal:
        img = images.get(cam.name)
        if img is None:
            img = np.full((cam.height, cam.width, 3), 96, np.uint8)
        elif img.shape[:2] != cam.shape:
            raise ValueError(f"camera {cam.name}: image is {img.shape[1]}x{img.shape[0]}, the "
                             f"calibration says {cam.width}x{cam.height}")
        pic = draw_check(img, cam, g, args.grid)
        path = out / f"check_{cam.name}.png"
        write_image(path, pic)
        tiles.append(pic)
        seen, share = coverage(cam, g)
        c = cam.center
        note = ""
        if seen == 0:
            note = "  <- sees none of the ground area: check R, t, units and the area"
            blind.append(cam.name)
        elif c[2] <= 0:
            note = "  <- camera centre at or below the ground (z <= 0): check the sign of R, t"
        print(f"{cam.name}: sees {100 * seen:.0f} % of the area, area fills {100 * share:.0f} % "
              f"of the image, centre ({c[0]:.2f}, {c[1]:.2f}, {c[2]:.2f}) m -> {path}{note}")
    sheet = out / "check.png"
    write_image(sheet, _tile(tiles))
    print(f"all cameras: {sheet}" + ("" if images else " (grey: no images given)"))
    return 1 if blind else 0


def _tile(pics: list[np.ndarray], width: int = 480) -> np.ndarray:
    import cv2

    small = [cv2.resize(p, (width, max(1, round(p.shape[0] * width / p.shape[1]))),
                        interpolation=cv2.INTER_AREA) for p in pics]
    h = max(s.shape[0] for s in small)
    cols = min(3, len(small))
    rows = -(-len(small) // cols)
    sheet = np.zeros((rows * h, cols * width, 3), np.uint8)
    for i, s in enumerate(small):
        r, c = divmod(i, cols)
        sheet[r * h:r * h + s.shape[0], c * width:(c + 1) * width] = s
    return sheet


def convert(args: argparse.Namespace) -> int:
    from dchm.calibration import GroundArea, load_calibration

    kw = {}
    if args.units:
        kw["units"] = args.units
    if args.size:
        kw["image_size"] = tuple(args.size)
    if args.ground:
        kw["ground"] = GroundArea(tuple(args.ground[:2]), tuple(args.ground[2:]))
    src = Path(args.source)
    if src.is_file() and kw:
        raise ValueError("--units / --size / --ground apply to XML folders only")
    cal = load_calibration(src, **kw)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    cal.save(out)
    g = cal.ground
    print(f"wrote {out}: {len(cal)} cameras ({', '.join(cal.names)}), ground x "
          f"{g.x_range[0]:g}..{g.x_range[1]:g} m, y {g.y_range[0]:g}..{g.y_range[1]:g} m")
    return 0


def run(args: argparse.Namespace) -> int:
    if args.action == "check":
        return check(args)
    if args.action == "convert":
        return convert(args)
    print(f"dchm calibration: unknown action {args.action!r}", file=sys.stderr)
    return 2
