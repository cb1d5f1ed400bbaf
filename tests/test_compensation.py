"""Detection compensation on a hand-built two-camera scene."""

from __future__ import annotations

import numpy as np
import pytest

from dchm.calibration import Calibration, Camera, GroundArea
from dchm.geometry import project
from training.compensation import compensate, compensate_view
from training.config import CompensationConfig


def look_at(name: str, eye, target, fx: float, fy: float, w: int, h: int) -> Camera:
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    K = np.array([[fx, 0, w / 2 - 3.0], [0, fy, h / 2 + 2.0], [0, 0, 1]])
    return Camera(name, w, h, K, np.zeros(5), R, -R @ eye)


def render_person(cam: Camera, xy, pid: int, labels: np.ndarray, depth: np.ndarray) -> None:
    """Splat a 0.5 m x 1.7 m vertical billboard facing the camera into labels / depth."""
    c = np.array([xy[0], xy[1], 0.0])
    side = np.cross(c - cam.center, [0, 0, 1.0])
    side[2] = 0
    side /= np.linalg.norm(side)
    a, b = np.meshgrid(np.linspace(-0.25, 0.25, 60), np.linspace(0.0, 1.7, 200))
    X = c + a.reshape(-1, 1) * side + np.stack([0 * b.ravel(), 0 * b.ravel(), b.ravel()], 1)
    uv, z = project(X, cam)
    iu, iv = np.rint(uv[:, 0]).astype(int), np.rint(uv[:, 1]).astype(int)
    ok = (iu >= 0) & (iu < cam.width) & (iv >= 0) & (iv < cam.height)
    labels[iv[ok], iu[ok]] = pid
    depth[iv[ok], iu[ok]] = z[ok]


@pytest.fixture()
def scene():
    w, h = 200, 120  # W != H, fx != fy, off-centre principal point
    c1 = look_at("C1", [-6, 5, 3.0], [5, 5, 0.5], 180.0, 170.0, w, h)
    c2 = look_at("C2", [5, -6, 3.0], [5, 5, 0.5], 160.0, 175.0, w, h)
    calib = Calibration((c1, c2), GroundArea((0, 10), (0, 10)))
    person = (5.0, 5.0)
    maps = {}
    for cam in (c1, c2):
        lab = np.zeros((h, w), np.int32)
        dep = np.zeros((h, w), np.float32)
        render_person(cam, person, 1, lab, dep)
        maps[cam.name] = (lab, dep)
    return calib, maps


def test_missed_person_is_added(scene):
    calib, maps = scene
    lab1, dep1 = maps["C1"]
    lab2, dep2 = maps["C2"]
    assert lab1.sum() > 200 and lab2.sum() > 200
    missed = np.zeros_like(lab2)  # C2's segmenter missed the person
    cfg = CompensationConfig(tau_pcs=20, hull_dilation=2)
    out = compensate_view(calib.camera("C2"), missed, [(calib.camera("C1"), lab1, dep1)], cfg)
    new = out > 0
    truth = lab2 > 0
    iou = (new & truth).sum() / (new | truth).sum()
    assert iou > 0.5
    assert set(np.unique(out)) == {0, 1}


def test_foreground_refines_and_existing_masks_block(scene):
    calib, maps = scene
    lab1, dep1 = maps["C1"]
    lab2, _ = maps["C2"]
    cfg = CompensationConfig(tau_pcs=20, hull_dilation=4, foreground_weak=0.5)
    fg = (lab2 > 0).astype(np.float32)
    out = compensate_view(calib.camera("C2"), np.zeros_like(lab2),
                          [(calib.camera("C1"), lab1, dep1)], cfg, foreground=fg)
    # Refined by the foreground: nothing outside the true silhouette.
    assert (out > 0).sum() > 0
    assert not np.any((out > 0) & (lab2 == 0))
    # Already detected: no new mask, the labels come back unchanged.
    have = lab2 * 7
    out2 = compensate_view(calib.camera("C2"), have, [(calib.camera("C1"), lab1, dep1)], cfg)
    np.testing.assert_array_equal(out2, have)


def test_no_foreground_evidence_drops_the_candidate(scene):
    # The projected person lands where the view's background model sees nothing (hidden
    # behind a static object): by default no mask is invented; the hull fallback adds one.
    calib, maps = scene
    lab1, dep1 = maps["C1"]
    lab2, _ = maps["C2"]
    fg = np.zeros(lab2.shape, np.float32)
    src = [(calib.camera("C1"), lab1, dep1)]
    strict = CompensationConfig(tau_pcs=20, hull_dilation=2)
    out = compensate_view(calib.camera("C2"), np.zeros_like(lab2), src, strict, foreground=fg)
    assert out.max() == 0
    loose = CompensationConfig(tau_pcs=20, hull_dilation=2, fallback_to_hull=True)
    out = compensate_view(calib.camera("C2"), np.zeros_like(lab2), src, loose, foreground=fg)
    assert ((out > 0) & (lab2 > 0)).sum() > 0.5 * (lab2 > 0).sum()


def test_small_groups_and_wrong_depth(scene):
    calib, maps = scene
    lab1, dep1 = maps["C1"]
    empty = np.zeros((120, 200), np.int32)
    big = CompensationConfig(tau_pcs=10_000)
    out = compensate_view(calib.camera("C2"), empty, [(calib.camera("C1"), lab1, dep1)], big)
    assert out.max() == 0
    # With depth 3x too far the points land behind C2's ground surface or elsewhere: the new
    # mask (if any) does not match the person.
    lab2 = maps["C2"][0]
    out, stats = compensate({"C1": lab1, "C2": empty}, {"C1": dep1 * 3, "C2": dep1 * 0},
                            calib, CompensationConfig(tau_pcs=20))
    new = out["C2"] > 0
    assert (new & (lab2 > 0)).sum() < 0.5 * (lab2 > 0).sum()
    np.testing.assert_array_equal(out["C1"], lab1)  # C2 had no people to give C1


def test_bad_shapes(scene):
    calib, maps = scene
    lab1, dep1 = maps["C1"]
    with pytest.raises(ValueError, match="labels"):
        compensate_view(calib.camera("C2"), np.zeros((5, 5), np.int32),
                        [(calib.camera("C1"), lab1, dep1)], CompensationConfig())
