"""Pictures: BEV PNG colours at the right places, and the tiled camera overlay."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dchm.calibration import Calibration, GroundArea
from dchm.imageio import read_image
from dchm.plotting import (
    DETECTION_COLOUR,
    FALSE_COLOUR,
    GT_COLOUR,
    MATCHED_COLOUR,
    MISSED_COLOUR,
    bev_counts,
    plot_bev,
    plot_camera_overlay,
)

GROUND = GroundArea((0.0, 10.0), (0.0, 6.0))


def _near(img: np.ndarray, colour: tuple[int, int, int], tol: int = 12) -> np.ndarray:
    return np.all(np.abs(img.astype(int) - np.array(colour)) <= tol, axis=2)


def _to_px(info: dict, xy: tuple[float, float]) -> tuple[int, int]:
    """Metres -> (column, row) in the BEV PNG, from the returned axes box and limits."""
    left, top, right, bottom = info["axes_px"]
    (x0, x1), (y0, y1) = info["xlim"], info["ylim"]
    col = left + (xy[0] - x0) / (x1 - x0) * (right - left)
    row = top + (y1 - xy[1]) / (y1 - y0) * (bottom - top)
    return int(round(col)), int(round(row))


def _has_colour_at(img: np.ndarray, colour: tuple[int, int, int], cr: tuple[int, int],
                   r: int = 4) -> bool:
    c, rr = cr
    return bool(_near(img[rr - r:rr + r + 1, c - r:c + r + 1], colour).any())


def test_bev_colours_where_expected(tmp_path: Path, look_at_camera) -> None:
    gt = np.array([[2.0, 1.5], [8.0, 1.0], [5.0, 5.0]])
    pred = np.array([[2.2, 1.5], [8.0, 4.5]])
    cam = look_at_camera("C1", (-1.0, 3.0, 3.0), (5.0, 3.0, 0.0))
    out = tmp_path / "bev.png"
    info = plot_bev(gt, pred, GROUND, out, title="test", cameras=Calibration((cam,), GROUND))
    assert (info["tp"], info["fp"], info["fn"]) == (1, 1, 2)
    img = read_image(out)
    assert img.shape[1] == 900 and 300 < img.shape[0] < 1200
    assert _has_colour_at(img, MATCHED_COLOUR, _to_px(info, (2.2, 1.5)))
    assert _has_colour_at(img, MISSED_COLOUR, _to_px(info, (8.0, 1.0)))
    assert _has_colour_at(img, MISSED_COLOUR, _to_px(info, (5.0, 5.0)))
    assert _has_colour_at(img, FALSE_COLOUR, _to_px(info, (8.0, 4.5)))
    # nothing red or orange where only a match is drawn, nothing drawn in an empty spot
    assert not _has_colour_at(img, FALSE_COLOUR, _to_px(info, (2.2, 1.5)))
    assert not _has_colour_at(img, MISSED_COLOUR, _to_px(info, (2.2, 1.5)))
    empty = _to_px(info, (5.0, 2.5))
    assert not any(_has_colour_at(img, c, empty) for c in
                   (MATCHED_COLOUR, MISSED_COLOUR, FALSE_COLOUR))
    # the camera centre is drawn in black at (-1, 3), outside the ground area
    assert _has_colour_at(img, (0, 0, 0), _to_px(info, (-1.0, 3.0)))


def test_bev_multi_frame_rows_match_per_frame(tmp_path: Path) -> None:
    # Same place in two frames: frame 1's prediction must not match frame 0's GT.
    gt = np.array([[0, 3.0, 3.0]])
    pred = np.array([[1, 3.1, 3.0]])
    gm, pm, seg_g, seg_p = bev_counts(gt, pred)
    assert not gm.any() and not pm.any() and len(seg_g) == 0
    info = plot_bev(gt, pred, None, tmp_path / "b.png")
    assert (info["tp"], info["fp"], info["fn"]) == (0, 1, 1)
    gm, pm, seg_g, seg_p = bev_counts(np.array([[0, 3.0, 3.0]]), np.array([[0, 3.1, 3.0]]))
    assert gm.all() and pm.all()
    np.testing.assert_allclose(seg_p, [[3.1, 3.0]])


def test_bev_empty_inputs(tmp_path: Path) -> None:
    info = plot_bev(np.zeros((0, 2)), np.zeros((0, 2)), GROUND, tmp_path / "e.png")
    assert (info["tp"], info["fp"], info["fn"]) == (0, 0, 0)
    assert read_image(tmp_path / "e.png").shape[1] == 900


def test_bev_leaves_no_pyplot_figures(tmp_path: Path) -> None:
    import matplotlib

    plot_bev(np.array([[1.0, 1.0]]), np.array([[1.0, 1.2]]), GROUND, tmp_path / "x.png")
    if "matplotlib.pyplot" in __import__("sys").modules:
        import matplotlib.pyplot as plt

        assert plt.get_fignums() == []
    assert matplotlib.get_backend() is not None


def _two_views(look_at_camera):
    c1 = look_at_camera("C1", (-2.0, 3.0, 3.0), (4.0, 3.0, 0.0), width=160, height=90)
    c2 = look_at_camera("C2", (4.0, -2.5, 2.5), (4.0, 3.0, 0.0), width=160, height=90,
                        fx=110.0, fy=95.0)
    calib = Calibration((c1, c2), GroundArea((0.0, 8.0), (0.0, 6.0)))
    images = {n: np.full((90, 160, 3), 90, np.uint8) for n in calib.names}
    return calib, images


def test_overlay_draws_at_projected_feet(tmp_path: Path, look_at_camera) -> None:
    calib, images = _two_views(look_at_camera)
    det = np.array([[4.0, 3.0]])
    gt = np.array([[2.5, 4.5]])
    out = tmp_path / "overlay.png"
    tiled = plot_camera_overlay(images, calib, det, out, gt_xy=gt, max_width=320)
    assert tiled.shape == (90, 320, 3) and tiled.dtype == np.uint8
    np.testing.assert_array_equal(read_image(out), tiled)
    for k, cam in enumerate(calib):
        tile = tiled[:, 160 * k:160 * (k + 1)]
        uv, _ = cam.project(np.array([[4.0, 3.0, 0.0], [4.0, 3.0, 1.0], [2.5, 4.5, 0.0]]))
        for (u, v), colour in zip(uv, [DETECTION_COLOUR, DETECTION_COLOUR, GT_COLOUR],
                                  strict=True):
            assert _has_colour_at(tile, colour, (int(round(u)), int(round(v))), r=2), cam.name
        # the background stays untouched far from anything drawn
        assert np.all(tile[-1, :5] == 90)
    assert not _near(tiled, GT_COLOUR).all()


def test_overlay_scales_tiles_and_skips_points_behind(look_at_camera) -> None:
    calib, images = _two_views(look_at_camera)
    behind = np.array([[-6.0, 3.0]])  # behind C1 (at x = -2, looking along +x)
    tiled = plot_camera_overlay(images, calib, np.array([[4.0, 3.0]]), None, max_width=160)
    assert tiled.shape == (45, 160, 3)
    small = calib.camera("C1").resized(80, 45)
    (u, v), = small.project(np.array([[4.0, 3.0, 0.0]]))[0]
    assert _has_colour_at(tiled[:, :80], DETECTION_COLOUR, (int(round(u)), int(round(v))), r=2)
    t2 = plot_camera_overlay({"C1": images["C1"]}, calib, behind, None, max_width=160)
    assert not _near(t2, DETECTION_COLOUR).any()
    with pytest.raises(ValueError, match="no image"):
        plot_camera_overlay({"C9": images["C1"]}, calib, behind, None)


def test_overlay_tints_masks_and_diagnosis_puts_bev_beside(tmp_path: Path, look_at_camera
                                                           ) -> None:
    from dchm.plotting import MASK_COLOUR, plot_diagnosis

    calib, images = _two_views(look_at_camera)
    mask = np.zeros((45, 80), np.int32)          # any size: resized to the tile
    mask[10:30, 5:20] = 3
    tiled = plot_camera_overlay(images, calib, np.zeros((0, 2)), None, max_width=320,
                                masks={"C1": mask})
    c1, c2 = tiled[:, :160], tiled[:, 160:]
    tinted = ~np.all(c1 == 90, axis=2)
    assert tinted[25:55, 15:35].all() and not tinted[70:, 100:].any()
    assert _has_colour_at(c1, MASK_COLOUR, (10, 20), r=2)   # the outline
    assert np.all(c2[30:] == 90)                             # no mask given for C2
    out = plot_diagnosis(images, calib, np.array([[4.0, 3.0]]), tmp_path / "d.png",
                         gt_xy=np.array([[2.0, 2.0]]), masks={"C1": mask}, title="f 1",
                         max_width=320)
    pic = read_image(out)
    assert pic.shape[0] > 90 and pic.shape[1] > 320         # tiles over a legend strip
    tiles = pic[:90, :320]
    # 2 m apart: the detection is a false positive and the person a miss, in the views too
    assert _near(tiles, FALSE_COLOUR).any() and _near(tiles, MISSED_COLOUR).any()
    assert not _near(tiles, DETECTION_COLOUR).any()
    legend = pic[90:, :320]
    for colour in (DETECTION_COLOUR, FALSE_COLOUR, GT_COLOUR, MISSED_COLOUR, MASK_COLOUR):
        assert _near(legend, colour, tol=30).any(), colour
    assert _near(pic[:, 320:], MATCHED_COLOUR).any() or _near(pic[:, 320:], MISSED_COLOUR).any()


def test_overlay_legend_fills_the_empty_cells(look_at_camera) -> None:
    calib, images = _two_views(look_at_camera)
    c3 = look_at_camera("C3", (10.0, 3.0, 2.5), (4.0, 3.0, 0.0), width=160, height=90,
                        fx=110.0, fy=95.0)
    three = Calibration((*calib.cameras, c3), calib.ground)
    images = {**images, "C3": images["C1"]}
    tiled = plot_camera_overlay(images, three, np.array([[4.0, 3.0]]), None, max_width=320,
                                gt_xy=np.array([[4.1, 3.0]]), errors=True, legend=True)
    assert tiled.shape == (180, 320, 3)         # 2 x 2 cells: no strip added
    cell = tiled[90:, 160:]                     # the fourth cell: the legend, not black
    assert not np.all(cell == 0) and _near(cell, DETECTION_COLOUR, tol=30).any()
