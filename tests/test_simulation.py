"""Tests of the synthetic scene generator (dchm.simulation, ``dchm simulate``)."""

from __future__ import annotations

import hashlib
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from dchm.calibration import Calibration
from dchm.cli import main
from dchm.commands import simulate
from dchm.geometry import backproject, pixel_grid, pixel_rays, project
from dchm.imageio import read_depth, read_image, read_label
from dchm.simulation import (
    PRESETS,
    SceneConfig,
    SimulationError,
    annotations,
    cold_start_scene_config,
    cold_start_tiny_config,
    generate_scene,
    preset_config,
    write_scene,
)
from dchm.simulation.people import body_parts
from dchm.simulation.render import _shadow_mask, camera_rays, intersect_ellipsoids

# Tiny, asymmetric scenes: H != W, fx != fy.
TINY = SceneConfig(cameras=3, people=4, frames=2, width=240, height=135, seed=1,
                   pixel_aspect=1.04)
MARGIN = 0.03  # metres: depth PNG quantisation (1 mm) plus pixel-centre slack


@pytest.fixture(scope="module")
def tiny_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("scene")
    write_scene(root, TINY)
    return root


@pytest.fixture(scope="module")
def tiny_scene():
    return generate_scene(TINY)


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file()}


def test_folder_layout(tiny_dir: Path) -> None:
    calib = Calibration.load(tiny_dir / "calibration.json")
    assert calib.names == ["C1", "C2", "C3"]
    assert all(c.shape == (135, 240) for c in calib.cameras)
    assert calib.ground.x_range == (-3.0, 9.0) and calib.ground.y_range == (-9.0, 27.0)
    grid = json.loads((tiny_dir / "positions.json").read_text())
    assert grid == {"nx": 480, "ny": 1440, "origin": [-3.0, -9.0], "cell": 0.025}
    for name in calib.names:
        for f in range(2):
            assert read_image(tiny_dir / "Image_subsets" / name / f"{f:04d}.png").shape == (
                135, 240, 3)
            assert read_depth(tiny_dir / "depth" / name / f"{f:04d}.png").shape == (135, 240)
            assert read_label(tiny_dir / "masks" / name / f"{f:04d}.png").max() <= 4
        assert read_image(tiny_dir / "background" / f"{name}.png").shape == (135, 240, 3)
    assert sorted(p.name for p in (tiny_dir / "annotations_positions").iterdir()) == [
        "00000.json", "00001.json"]
    meta = json.loads((tiny_dir / "scene.json").read_text())
    assert meta["seed"] == 1 and len(meta["people"]) == 4
    assert sum(meta["summary"]["views_histogram"]) == 4 * 2


def test_depth_pixels_backproject_inside_the_body(tiny_dir: Path, tiny_scene) -> None:
    calib = Calibration.load(tiny_dir / "calibration.json")
    checked = 0
    for f in range(TINY.frames):
        fr = tiny_scene.render(f)
        for cam in calib.cameras:
            depth = read_depth(tiny_dir / "depth" / cam.name / f"{f:04d}.png")
            labels = read_label(tiny_dir / "masks" / cam.name / f"{f:04d}.png")
            for pid in np.unique(labels[labels > 0]) - 1:
                v, u = np.nonzero(labels == pid + 1)
                pts = backproject(np.stack([u, v], 1).astype(float), depth[v, u], cam)
                r = np.linalg.norm(pts[:, :2] - fr.positions[pid], axis=1)
                assert r.max() <= fr.radii[pid] + MARGIN
                assert pts[:, 2].min() >= -MARGIN
                assert pts[:, 2].max() <= fr.tops[pid] + MARGIN
                checked += v.size
    assert checked > 100


def test_bodies_are_within_height_range(tiny_scene) -> None:
    fr = tiny_scene.render(0)
    assert np.all(fr.tops >= 1.5 - 0.05) and np.all(fr.tops <= 1.95 + 0.05)
    assert np.all(tiny_scene.bodies.height >= 1.5) and np.all(tiny_scene.bodies.height <= 1.95)


def test_masks_agree_with_depth(tiny_scene) -> None:
    for f in range(TINY.frames):
        fr = tiny_scene.render(f)
        for name in tiny_scene.calibration.names:
            bg = tiny_scene.backgrounds[name].depth
            m = fr.masks[name] > 0
            d = fr.depths[name]
            assert np.all(np.isfinite(d[m])) and np.all(d[m] > 0)
            assert np.all(d[m] < bg[m])
            # Off the people, the depth is the empty site's (sky stays 0).
            np.testing.assert_array_equal(d[~m], tiny_scene.background_depth(name)[~m])


def test_fast_renderer_matches_reference_intersection(tiny_scene) -> None:
    """Windowed per-part casting equals a brute-force cast of every pixel."""
    fr = tiny_scene.render(1)
    tr = tiny_scene.trajectories
    for cam in tiny_scene.cameras:
        o, dirs = tiny_scene.rays(cam.name)
        bg = tiny_scene.backgrounds[cam.name].depth.reshape(-1)
        best = bg.copy()
        label = np.zeros(best.shape, np.int32)
        for p in range(TINY.people):
            parts = body_parts(tiny_scene.bodies, p, tr.positions[1, p], tr.headings[1, p],
                               tr.phases[1, p])
            t, _, _ = intersect_ellipsoids(o, dirs.reshape(-1, 3), parts)
            win = t < best
            best[win] = t[win]
            label[win] = p + 1
        np.testing.assert_array_equal(label.reshape(cam.shape), fr.masks[cam.name])
        np.testing.assert_allclose(np.where(np.isfinite(best), best, 0).reshape(cam.shape),
                                   fr.depths[cam.name], rtol=1e-4, atol=2e-3)


def test_camera_rays_match_geometry(tiny_scene) -> None:
    cam = tiny_scene.cameras[1]
    o, d = camera_rays(cam)
    o_ref, d_ref = pixel_rays(pixel_grid(cam.height, cam.width), cam)
    np.testing.assert_allclose(o, o_ref)
    np.testing.assert_allclose(d.reshape(-1, 3), d_ref, rtol=1e-6, atol=1e-6)


def test_shadow_ellipses_match_ray_casting(tiny_scene) -> None:
    """The analytic shadow test equals casting a ray from each ground point to the sun."""
    tr = tiny_scene.trajectories
    sun = tiny_scene.lighting.sun
    parts = body_parts(tiny_scene.bodies, 0, tr.positions[0, 0], tr.headings[0, 0],
                       tr.phases[0, 0])
    gx, gy = np.meshgrid(np.linspace(-3, 3, 121), np.linspace(-3, 3, 121))
    x = (gx.ravel() + tr.positions[0, 0, 0]).astype(np.float32)
    y = (gy.ravel() + tr.positions[0, 0, 1]).astype(np.float32)
    pts = np.stack([x, y, np.zeros_like(x)], 1).astype(np.float64)
    t, _, _ = intersect_ellipsoids(pts, np.broadcast_to(sun.astype(np.float32), pts.shape),
                                   parts)
    fast = _shadow_mask(x, y, parts, sun)
    # Ground points inside a leg (its tip reaches below z = 0) have no entry hit; skip them.
    # A grazing ray or one within 5 cm of the body (the ray caster's near limit) may differ.
    inside = np.zeros(x.shape, bool)
    for k in range(parts.centres.shape[0]):
        M = (parts.axes[k] / parts.semi[k][None]).T
        inside |= np.sum(((pts - parts.centres[k]) @ M.T) ** 2, axis=1) <= 1.02
    assert fast.sum() > 50
    assert np.sum(fast[~inside] != np.isfinite(t)[~inside]) <= 3


def test_same_seed_same_bytes_other_seed_differs(tmp_path: Path, tiny_dir: Path) -> None:
    write_scene(tmp_path / "a", TINY)
    assert _files(tmp_path / "a") == _files(tiny_dir)
    write_scene(tmp_path / "b", replace(TINY, seed=2))
    a, b = _files(tmp_path / "a"), _files(tmp_path / "b")
    assert a.keys() == b.keys()
    assert a["Image_subsets/C1/0000.png"] != b["Image_subsets/C1/0000.png"]
    assert a["calibration.json"] != b["calibration.json"]


def test_boxes_contain_the_projected_foot_point() -> None:
    cfg = replace(TINY, people=1, frames=4, cameras=4)
    scene = generate_scene(cfg)
    seen = 0
    for fr in scene.frames():
        for cam in scene.cameras:
            box = fr.boxes[cam.name][0]
            uv, z = project(np.array([[*fr.positions[0], 0.0]]), cam)
            u, v = uv[0]
            if box[0] < 0 or not (2 <= u < cam.width - 2 and 2 <= v < cam.height - 2):
                continue
            assert box[0] - 2 <= u <= box[2] + 2 and box[1] - 2 <= v <= box[3] + 2
            # The box is the visible mask's extent.
            vv, uu = np.nonzero(fr.masks[cam.name] == 1)
            assert tuple(box) == (uu.min(), vv.min(), uu.max(), vv.max())
            seen += 1
    assert seen >= 2


def test_boxes_follow_the_visibility_threshold(tiny_scene) -> None:
    assert TINY.visible_threshold == 1  # 20 px at 960 x 540, scaled to 240 x 135
    assert replace(TINY, width=960, height=540).visible_threshold == 20
    fr = tiny_scene.render(0)
    for name in tiny_scene.calibration.names:
        counts = np.bincount(fr.masks[name].ravel(), minlength=TINY.people + 1)[1:]
        np.testing.assert_array_equal(fr.visible_pixels[name], counts)
        np.testing.assert_array_equal(fr.boxes[name][:, 0] >= 0, counts >= 1)
    strict = generate_scene(replace(TINY, min_visible_pixels=10**7)).render(0)
    assert np.all(strict.views_per_person() == 0)
    assert annotations(strict, tiny_scene.calibration.names) == []


def test_gt_rows_equal_annotations(tiny_dir: Path) -> None:
    grid = json.loads((tiny_dir / "positions.json").read_text())
    rows = np.loadtxt(tiny_dir / "gt.txt", ndmin=2)
    expect = []
    for f in range(TINY.frames):
        ann = json.loads((tiny_dir / "annotations_positions" / f"{f:05d}.json").read_text())
        for a in ann:
            assert len(a["views"]) == 3
            assert [v["viewNum"] for v in a["views"]] == [0, 1, 2]
            assert any(v["xmin"] >= 0 for v in a["views"])
            pos = a["positionID"]
            expect.append([f, grid["origin"][0] + grid["cell"] * (pos % grid["nx"]),
                           grid["origin"][1] + grid["cell"] * (pos // grid["nx"])])
    np.testing.assert_allclose(rows, np.array(expect), atol=5e-4)
    assert rows.shape[0] > 0


def test_positions_round_to_the_grid(tiny_scene) -> None:
    fr = tiny_scene.render(0)
    assert np.all(np.abs(fr.grid_positions - fr.positions) <= 0.0125 + 1e-9)
    nx = 480
    np.testing.assert_allclose(fr.grid_positions[:, 0], -3.0 + 0.025 * (fr.position_ids % nx))
    np.testing.assert_allclose(fr.grid_positions[:, 1], -9.0 + 0.025 * (fr.position_ids // nx))


def test_realism_switches_change_images_not_ground_truth(tiny_scene) -> None:
    real = replace(TINY, shadows=True, exposure_jitter=0.2, noise_sigma=3.0)
    other = generate_scene(real)
    for f in range(TINY.frames):
        a, b = tiny_scene.render(f), other.render(f)
        for name in tiny_scene.calibration.names:
            np.testing.assert_array_equal(a.masks[name], b.masks[name])
            np.testing.assert_array_equal(a.depths[name], b.depths[name])
            assert not np.array_equal(a.images[name], b.images[name])


def test_shadows_darken_ground_keeping_chromaticity(tiny_scene) -> None:
    shadowed = generate_scene(replace(TINY, shadows=True, shadow_strength=0.5))
    darker = 0
    for f in range(TINY.frames):
        a, b = tiny_scene.render(f), shadowed.render(f)
        for name in tiny_scene.calibration.names:
            changed = np.any(a.images[name] != b.images[name], axis=2)
            assert not np.any(changed & (a.masks[name] > 0))
            pa = a.images[name][changed].astype(float)
            pb = b.images[name][changed].astype(float)
            np.testing.assert_allclose(pb, pa * 0.5, atol=1.0)
            darker += int(changed.sum())
    assert darker > 0


def test_jpeg_writes_jpg_frames(tmp_path: Path) -> None:
    cfg = replace(TINY, people=2, frames=1, jpeg_quality=70)
    write_scene(tmp_path, cfg)
    assert (tmp_path / "Image_subsets" / "C1" / "0000.jpg").read_bytes()[:2] == b"\xff\xd8"
    assert not (tmp_path / "Image_subsets" / "C1" / "0000.png").exists()
    assert (tmp_path / "masks" / "C1" / "0000.png").exists()


def test_low_cameras_and_heights() -> None:
    lo = generate_scene(replace(TINY, people=0, frames=1, low_cameras=True, cameras=5))
    hi = generate_scene(replace(TINY, people=0, frames=1, cameras=5))
    z_lo = np.array([c.center[2] for c in lo.cameras])
    z_hi = np.array([c.center[2] for c in hi.cameras])
    assert np.all((z_lo >= 1.8) & (z_lo <= 2.2))
    assert np.all((z_hi >= 2.0) & (z_hi <= 3.5))
    for cam in hi.cameras:  # looking into the area, tilted down
        fwd = cam.R[2]
        assert fwd[2] < 0
        g = hi.calibration.ground
        centre = np.array([np.mean(g.x_range), np.mean(g.y_range)])
        assert np.dot(fwd[:2], centre - cam.center[:2]) > 0


def test_walking_is_smooth_and_separated() -> None:
    cfg = replace(TINY, people=12, frames=8)
    for groups in (False, True):
        scene = generate_scene(replace(cfg, groups=groups))
        p = scene.trajectories.positions
        step = np.linalg.norm(np.diff(p, axis=0), axis=2)
        # Max speed x frame interval (cluster members on the outside of a turn: a little more).
        assert np.all(step <= 1.5 * 0.5 * (1.25 if groups else 1.0) + 1e-6)
        assert np.median(step) >= 0.3
        g = scene.calibration.ground
        assert np.all(g.contains(p.reshape(-1, 2), margin=-0.39))
        d = np.linalg.norm(p[:, :, None] - p[:, None], axis=3) + np.eye(12) * 99
        assert d.min() >= 0.5 - 0.02
        if groups:
            nn = d.min(axis=2)
            assert np.median(nn) < 0.8  # clustered: a neighbour within a stride


def test_views_per_person_mostly_few() -> None:
    cfg = SceneConfig(width=320, height=180, frames=1, seed=3)
    fr = generate_scene(cfg).render(0)
    views = fr.views_per_person()
    seen = views[views > 0]
    assert seen.size >= 20
    assert np.mean(views == 7) < 0.1
    assert 1 <= np.median(seen) <= 4


def test_multiviewx_layout() -> None:
    scene = generate_scene(SceneConfig(layout="multiviewx", cameras=6, people=5, frames=1,
                                       width=160, height=90))
    assert scene.calibration.ground.x_range == (0.0, 25.0)
    assert scene.grid.to_dict() == {"nx": 1000, "ny": 640, "origin": [0.0, 0.0], "cell": 0.025}


def test_courtyard_crossing_scene_sees_people_in_several_views_and_walks_smoothly() -> None:
    from dchm.simulation import crossing_scene_config, crossing_tiny_config

    cfg = crossing_scene_config(frames=12, width=240, height=136)
    scene = generate_scene(cfg)
    assert scene.calibration.ground.x_range == (0.0, 8.0)
    assert len(scene.calibration.cameras) == 4 and cfg.people == 8
    views = np.concatenate([scene.render(f).views_per_person() for f in (0, 6, 11)])
    assert np.median(views) >= 2  # a terrace-like site: most people in a few views
    # the walk: a constant-velocity guess one step ahead misses by little
    p = scene.trajectories.positions
    err = np.linalg.norm(2 * p[1:-1] - p[:-2] - p[2:], axis=2)
    assert np.median(err) < 0.1
    tiny = crossing_tiny_config()
    assert (tiny.people, tiny.frames, tiny.layout) == (5, 16, "courtyard")
    assert preset_config("crossing", seed=4).seed == 4


@pytest.mark.parametrize("kwargs", [dict(people=-1), dict(frames=0), dict(cameras=1),
                                    dict(width=20), dict(jpeg_quality=0),
                                    dict(layout="moon"), dict(exposure_jitter=1.5)])
def test_bad_config_raises(kwargs: dict) -> None:
    with pytest.raises(SimulationError):
        SceneConfig(**kwargs)


@pytest.mark.parametrize("flags", [["--people", "-1"], ["--frames", "0"], ["--cameras", "1"],
                                   ["--width", "16", "--height", "9"]])
def test_cli_refuses_bad_values(tmp_path: Path, flags: list[str],
                                capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["simulate", "--out", str(tmp_path / "o"), *flags]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "error" in err[0]
    assert not (tmp_path / "o").exists()


def test_cli_writes_and_refuses_non_empty(tmp_path: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    args = ["simulate", "--out", str(tmp_path), "--cameras", "2", "--people", "3",
            "--frames", "1", "--width", "96", "--height", "64", "--no-progress"]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "views" in out and "Wrote 1 frame sets" in out
    assert main(args) == 2
    assert "not empty" in capsys.readouterr().err
    (tmp_path / "keep.txt").write_text("mine")
    assert main([*args, "--overwrite", "--seed", "5"]) == 0
    assert (tmp_path / "keep.txt").read_text() == "mine"
    assert json.loads((tmp_path / "scene.json").read_text())["seed"] == 5


# --- Cold-start scenes: pauses, lighting drift, presets -------------------------------

#: sha256 of a scene's trajectories and every rendered array (images, depths, masks,
#: boxes), computed on main before the pause and lighting-drift fields existed: default
#: settings must keep rendering these exact bytes.
_MAIN_DIGESTS = {
    "tiny": "b01735f1ca3f8184834710c846cacc41e138b2a96f1e63cbd859ad1c78bb8501",
    "realism": "08ff59e3e2e62577cf330be67dd69a783c0c6c5d61c2e6e7358c6d2ecd1e6e92",
}
COLD_TINY = cold_start_tiny_config()


def _scene_digest(cfg: SceneConfig) -> str:
    scene = generate_scene(cfg)
    h = hashlib.sha256()
    tr = scene.trajectories
    for a in (tr.positions, tr.headings, tr.phases):
        h.update(np.ascontiguousarray(a).tobytes())
    for fr in scene.frames():
        for name in scene.calibration.names:
            for a in (fr.images[name], fr.depths[name], fr.masks[name], fr.boxes[name]):
                h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


@pytest.fixture(scope="module")
def cold_scene():
    return generate_scene(COLD_TINY)


def test_default_scenes_render_the_bytes_of_main() -> None:
    realism = replace(TINY, people=6, frames=3, shadows=True, exposure_jitter=0.1,
                      noise_sigma=2.0, groups=True)
    assert _scene_digest(TINY) == _MAIN_DIGESTS["tiny"]
    assert _scene_digest(realism) == _MAIN_DIGESTS["realism"]
    scene = generate_scene(TINY)
    assert not scene.trajectories.standing.any()
    np.testing.assert_array_equal(scene.light_gain(1, "C1"), np.ones(3))


def test_standing_people_do_not_move_and_walk_outside_their_pause(cold_scene) -> None:
    tr = cold_scene.trajectories
    st = tr.standing
    assert st.any(axis=0).sum() == 2  # round(6 / 3)
    step = np.linalg.norm(np.diff(tr.positions, axis=0), axis=2)  # (F - 1, P)
    still = st[1:] & st[:-1]  # standing at both ends of the interval
    assert still.sum() >= 2 * 7
    assert np.all(step[still] == 0.0)
    assert np.all(np.diff(tr.phases, axis=0)[still] == 0.0)  # gait frozen
    # Walking otherwise: at least a slow walker's pace (speed >= 1 m/s, 0.5 s frames).
    assert np.all(step[~still] >= 0.3)
    for p in np.flatnonzero(st.any(axis=0)):
        frames = np.flatnonzero(st[:, p])
        assert np.all(np.diff(frames) == 1)  # one pause, in one piece
        assert frames[0] == 0 or step[frames[0] - 1, p] >= 0.3  # walked up to it
        # The body sways a little while standing, within pause_sway_deg.
        h = tr.headings[frames, p]
        assert np.all(np.abs(h - h[0]) <= np.radians(COLD_TINY.pause_sway_deg) + 1e-9)
    # Others keep their distance from the standing ones.
    p = tr.positions
    d = np.linalg.norm(p[:, :, None] - p[:, None], axis=3) + np.eye(COLD_TINY.people) * 99
    assert d.min() >= COLD_TINY.min_separation - 0.02


def test_pauses_follow_the_configured_spans() -> None:
    cfg = replace(TINY, people=8, frames=10, pause_fraction=0.5, pause_frames=(3, 4),
                  pause_start=(2, 5), pause_sway_deg=0.0)
    tr = generate_scene(cfg).trajectories
    st = tr.standing
    pausing = np.flatnonzero(st.any(axis=0))
    assert pausing.size == 4
    for p in pausing:
        frames = np.flatnonzero(st[:, p])
        assert 2 <= frames[0] <= 5 and 3 <= frames.size <= 4
        assert np.all(tr.headings[frames, p] == tr.headings[frames[0], p])  # no sway
    # Standing from frame 0 (started before the recording) and grouped walkers.
    cfg0 = replace(cfg, pause_fraction=1.0, pause_start=(-2, 0), groups=True)
    tr0 = generate_scene(cfg0).trajectories
    assert np.all(tr0.standing[0])
    step = np.linalg.norm(np.diff(tr0.positions, axis=0), axis=2)
    assert np.all(step[tr0.standing[1:] & tr0.standing[:-1]] == 0.0)


def test_light_drift_brightens_a_static_pixel_monotonically(tiny_scene) -> None:
    cfg = replace(TINY, frames=6, light_drift=0.3)
    scene = generate_scene(cfg)
    frames = [scene.render(f) for f in range(cfg.frames)]
    name = "C1"
    static = np.all([fr.masks[name] == 0 for fr in frames], axis=0)
    bg = scene.background_image(name).astype(float)
    usable = static & np.all((bg > 40) & (bg < 180), axis=2)
    assert usable.sum() > 1000
    grey = np.array([fr.images[name][usable].astype(float).mean(axis=1) for fr in frames])
    assert np.all(np.diff(grey, axis=0) >= 0)  # per pixel: never darker
    mean = grey.mean(axis=1)
    assert np.all(np.diff(mean) > 0)
    scale = scene.drift_scale[name]
    assert abs(mean[-1] / mean[0] - (1 + 0.3 * scale)) < 0.02
    # Warmer as it brightens: red gains more than blue; the same curve in every camera.
    gains = np.array([scene.light_gain(cfg.frames - 1, n) for n in scene.calibration.names])
    assert np.all(gains[:, 0] > gains[:, 1]) and np.all(gains[:, 1] > gains[:, 2])
    assert np.all(np.abs(gains[:, 1] - 1.3) <= 0.3 * cfg.light_spread + 1e-9)
    np.testing.assert_array_equal(scene.light_gain(0, name), np.ones(3))
    # Only the images change: depths and labels equal the drift-free scene's.
    plain, drifted = tiny_scene.render(1), generate_scene(replace(TINY, light_drift=0.3))
    np.testing.assert_array_equal(plain.masks[name], drifted.render(1).masks[name])
    np.testing.assert_array_equal(plain.depths[name], drifted.render(1).depths[name])


def test_light_drift_and_exposure_jitter_combine(tiny_scene) -> None:
    jit = generate_scene(replace(TINY, exposure_jitter=0.1)).render(1)
    both = generate_scene(replace(TINY, exposure_jitter=0.1, light_drift=-0.2)).render(1)
    for name in tiny_scene.calibration.names:
        a, b = jit.images[name].astype(float), both.images[name].astype(float)
        ok = (a > 20) & (a < 235)
        ratio = np.median(b[ok] / a[ok])
        assert 0.7 < ratio < 0.9  # darker by the drift, on top of the jitter


def test_cold_scene_is_deterministic(tmp_path: Path) -> None:
    cfg = replace(COLD_TINY, frames=3)
    write_scene(tmp_path / "a", cfg)
    write_scene(tmp_path / "b", cfg)
    assert _files(tmp_path / "a") == _files(tmp_path / "b")
    meta = json.loads((tmp_path / "a" / "scene.json").read_text())
    assert SceneConfig.from_dict(meta["config"]) == cfg
    assert sum(p["standing"] is not None for p in meta["people"]) == 2


def test_cold_start_presets() -> None:
    full = cold_start_scene_config()
    assert (full.layout, full.cameras, full.frames, full.width, full.height) == (
        "wildtrack", 4, 40, 480, 270)
    assert 10 <= full.people <= 12
    assert (full.light_drift, full.noise_sigma, full.exposure_jitter) == (0.25, 2.0, 0.03)
    assert round(full.pause_fraction * full.people) == full.people // 3
    assert full.pause_frames[0] > full.frames / 2  # standing for most of the sequence
    assert full.pause_start[0] < 0  # some have stood since before frame 0
    tiny = cold_start_tiny_config()
    assert (tiny.cameras, tiny.people, tiny.frames, tiny.width, tiny.height) == (
        4, 6, 12, 240, 136)
    assert cold_start_scene_config(seed=3).seed == 3
    assert preset_config("cold-start", people=10).people == 10
    with pytest.raises(SimulationError):
        cold_start_scene_config(pause_fraction=2.0)
    with pytest.raises(SimulationError):
        cold_start_scene_config(no_such_field=1)
    with pytest.raises(SimulationError):
        preset_config("warm-start")


def test_cold_start_preset_scene_is_hard_but_solvable() -> None:
    """Frame 0 already holds people, standing ones among them, and everyone is seen."""
    cfg = cold_start_scene_config()
    scene = generate_scene(cfg)
    st = scene.trajectories.standing
    pausing = np.flatnonzero(st.any(axis=0))
    assert pausing.size == 4
    assert 2 <= st[0].sum() < pausing.size  # some standing from frame 0, some stop later
    assert np.all(st.sum(axis=0)[pausing] >= cfg.frames / 2)
    fr = scene.render(0)
    assert np.all(fr.views_per_person() >= 1)
    for name in scene.calibration.names:
        assert np.mean(fr.images[name] == 255) < 0.01  # the drift does not saturate


@pytest.mark.parametrize("kwargs", [dict(pause_fraction=-0.1), dict(pause_fraction=1.5),
                                    dict(pause_frames=(0, 3)), dict(pause_frames=(5, 2)),
                                    dict(pause_start=(1.5, 2)), dict(light_drift=-1.0),
                                    dict(light_drift=1.5), dict(light_tint=-0.1),
                                    dict(light_spread=1.0), dict(pause_sway_deg=-1.0)])
def test_bad_cold_start_config_raises(kwargs: dict) -> None:
    with pytest.raises(SimulationError):
        SceneConfig(**kwargs)


def test_cli_writes_the_cold_start_preset(tmp_path: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "cold"
    assert main(["simulate", "--out", str(out), "--preset", "cold-start-tiny", "--frames", "3",
                 "--light-drift", "0.2", "--no-progress", "--video"]) == 0
    assert "Wrote 3 frame sets of 6 people" in capsys.readouterr().out
    meta = json.loads((out / "scene.json").read_text())
    assert SceneConfig.from_dict(meta["config"]) == replace(COLD_TINY, frames=3,
                                                            light_drift=0.2)
    assert sorted(p.name for p in (out / "videos").iterdir()) == [
        "C1.mkv", "C2.mkv", "C3.mkv", "C4.mkv"]
    plain = tmp_path / "plain"
    assert main(["simulate", "--out", str(plain), "--cameras", "2", "--people", "4",
                 "--frames", "2", "--width", "96", "--height", "64", "--pause-fraction",
                 "0.5", "--no-progress"]) == 0
    cfg = SceneConfig.from_dict(json.loads((plain / "scene.json").read_text())["config"])
    assert cfg == SceneConfig(cameras=2, people=4, frames=2, width=96, height=64,
                              pause_fraction=0.5)
    assert tuple(PRESETS) == simulate._PRESETS  # --help lists them without importing numpy
