"""Back-projection to Gaussians and the cross-view foreground filter."""

from __future__ import annotations

import numpy as np
import pytest

from dchm.calibration import Camera
from dchm.fusion import (
    Gaussians,
    backproject_foreground,
    foreground_filter,
    foreground_votes,
    height_filter,
)
from dchm.geometry import pixel_grid, pixel_rays, project

W, H = 96, 64


def look_at(name: str, pos, target, fx: float = 80.0, fy: float = 72.0) -> Camera:
    pos, target = np.asarray(pos, float), np.asarray(target, float)
    fwd = (target - pos) / np.linalg.norm(target - pos)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    R = np.stack([right, down, fwd])
    K = [[fx, 0, W / 2 - 0.3], [0, fy, H / 2 + 0.7], [0, 0, 1]]
    return Camera(name, W, H, K, np.zeros(5), R, -R @ pos)


def render_box(cam: Camera, lo, hi) -> tuple[np.ndarray, np.ndarray]:
    """Ray-cast an axis-aligned box: (H, W) int labels (1 on the box) and z-depth (metres)."""
    uv = pixel_grid(cam.height, cam.width)
    o, d = pixel_rays(uv, cam)
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (lo - o) / d
        t2 = (hi - o) / d
    tmin = np.nanmax(np.minimum(t1, t2), axis=1)
    tmax = np.nanmin(np.maximum(t1, t2), axis=1)
    hit = (tmax >= tmin) & (tmin > 0)
    depth = np.where(hit, tmin, 0.0).reshape(cam.height, cam.width).astype(np.float32)
    return hit.reshape(cam.height, cam.width).astype(np.int32), depth


BOX = ((1.8, 2.8, 0.0), (2.2, 3.2, 1.7))   # a 0.4 x 0.4 x 1.7 m person at (2, 3)


def two_cameras() -> list[Camera]:
    return [look_at("C1", (2.0, -3.0, 2.5), (2.0, 3.0, 0.9)),
            look_at("C2", (-4.0, 3.0, 2.5), (2.0, 3.0, 0.9))]


def test_backproject_lands_on_the_box() -> None:
    cam = two_cameras()[0]
    lab, depth = render_box(cam, *BOX)
    assert lab.sum() > 100
    g = backproject_foreground(lab, depth, cam, stride=2, view=1)
    assert len(g) == int(lab[1::2, 1::2].sum())
    lo, hi = np.array(BOX[0]), np.array(BOX[1])
    assert (g.means >= lo - 1e-6).all() and (g.means <= hi + 1e-6).all()
    # front face y = 2.8 is what C1 (looking along +y) sees
    assert np.median(g.means[:, 1]) == pytest.approx(2.8, abs=0.01)
    # scale = depth / f * stride, f = (fx + fy) / 2 = 76
    z = project(g.means, cam)[1]
    np.testing.assert_allclose(g.scales, z / 76.0 * 2, rtol=1e-5)
    assert (g.view == 1).all() and (g.label == 1).all()


def test_backproject_colours_and_stride_offsets() -> None:
    cam = two_cameras()[0]
    lab, depth = render_box(cam, *BOX)
    img = np.zeros((H, W, 3), np.uint8)
    img[..., 0] = 255
    g = backproject_foreground(lab, depth, cam, stride=3, image=img)
    np.testing.assert_allclose(g.colours, [[1.0, 0.0, 0.0]] * len(g))
    # unknown depth is skipped
    g0 = backproject_foreground(lab, np.zeros_like(depth), cam, stride=1)
    assert len(g0) == 0


def test_foreground_filter_drops_points_on_the_other_views_background() -> None:
    cams = two_cameras()
    labs, deps = zip(*(render_box(c, *BOX) for c in cams), strict=True)
    good = backproject_foreground(labs[0], deps[0], cams[0], stride=2, view=0)
    # a ghost: the same pixels of C1 pushed 2 m further along their rays
    bad_depth = np.where(deps[0] > 0, deps[0] + 2.0, 0.0).astype(np.float32)
    ghost = backproject_foreground(labs[0], bad_depth, cams[0], stride=2, view=0)
    g = Gaussians.concat([good, ghost])
    keep = foreground_filter(g, cams, list(labs), dilation=1)
    assert keep[: len(good)].mean() > 0.95
    assert keep[len(good):].mean() < 0.1


def test_foreground_filter_ignores_views_that_do_not_see_the_point() -> None:
    cams = two_cameras()
    g = Gaussians(np.array([[2.0, 3.0, 1.0], [2.0, -10.0, 1.0]]), np.zeros((2, 3), np.float32),
                  np.full(2, 0.01, np.float32), np.array([1, 1], np.int32),
                  np.array([1, 1], np.int32))
    empty = [np.zeros((H, W), np.int32)] * 2
    keep = foreground_filter(g, cams, empty)
    # point 0 projects inside C1 onto background -> rejected; point 1 is behind C1 -> kept
    assert keep.tolist() == [False, True]
    assert foreground_filter(g, cams, empty, max_rejections=1).tolist() == [True, True]


def test_occluder_in_front_neither_confirms_nor_rejects() -> None:
    cams = two_cameras()
    # a point of C1 at the person's place, 6.3 m from C2; in C2's image a person 1.5 m from
    # C2 covers that pixel: without depths it confirms, with depths it is an occluder
    pt = np.array([[2.0, 3.0, 1.0]])
    g = Gaussians(pt, np.zeros((1, 3), np.float32), np.full(1, 0.01, np.float32),
                  np.array([0], np.int32), np.array([1], np.int32))
    near_lo, near_hi = (-2.8, 2.8, 0.0), (-2.4, 3.2, 2.4)   # 1.2 m in front of C2
    lab2, dep2 = render_box(cams[1], near_lo, near_hi)
    uv, z = project(pt, cams[1])
    u, v = np.rint(uv[0]).astype(int)
    assert lab2[v, u] == 1 and 0 < dep2[v, u] < 0.5 * z[0]
    fgs = [np.zeros((H, W), np.int32), lab2]
    depths = [np.zeros((H, W), np.float32), dep2]
    assert [int(a[0]) for a in foreground_votes(g, cams, fgs)] == [0, 1]
    assert [int(a[0]) for a in foreground_votes(g, cams, fgs, depths=depths,
                                                occlusion_ratio=0.7)] == [0, 0]
    # a foreground at the point's own depth still confirms it
    lab_p, dep_p = render_box(cams[1], *BOX)
    assert [int(a[0]) for a in foreground_votes(g, cams, [fgs[0], lab_p],
                                                depths=[depths[0], dep_p],
                                                occlusion_ratio=0.7)] == [0, 1]
    # strict fusion (C2 covers the point's ground spot): the occluder's confirmation no
    # longer keeps the ghost
    covered = np.array([False])
    assert foreground_filter(g, cams, fgs, min_confirmations=1,
                             unseen_ok=covered).tolist() == [True]
    assert foreground_filter(g, cams, fgs, min_confirmations=1, unseen_ok=covered,
                             depths=depths, occlusion_ratio=0.7).tolist() == [False]
    # ... unless the occluder is all the views that see it show: then it could not have
    # been confirmed, and counts as unseen where ``occluded_ok`` allows
    votes = foreground_votes(g, cams, fgs, depths=depths, occlusion_ratio=0.7,
                             return_occluded=True)
    assert [int(a[0]) for a in votes] == [0, 0, 1]
    assert foreground_filter(g, cams, fgs, min_confirmations=1, unseen_ok=covered,
                             depths=depths, occlusion_ratio=0.7,
                             occluded_ok=np.array([True])).tolist() == [True]
    assert foreground_filter(g, cams, fgs, min_confirmations=1, unseen_ok=covered,
                             depths=depths, occlusion_ratio=0.7,
                             occluded_ok=np.array([False])).tolist() == [False]
    # a view that shows background there still rejects it
    assert foreground_filter(g, cams, [fgs[0], np.zeros((H, W), np.int32)],
                             min_confirmations=1, unseen_ok=covered, depths=depths,
                             occlusion_ratio=0.7,
                             occluded_ok=np.array([True])).tolist() == [False]


def test_height_filter() -> None:
    g = Gaussians(np.array([[0, 0, -0.5], [0, 0, 1.0], [0, 0, 3.0]], float),
                  np.zeros((3, 3), np.float32), np.zeros(3, np.float32), np.zeros(3, np.int32),
                  np.ones(3, np.int32))
    assert height_filter(g, -0.2, 2.3).tolist() == [False, True, False]
