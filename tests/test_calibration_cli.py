"""``dchm calibration check | convert`` (docs/calibration.md): the ground area drawn onto
each camera, the native XML form written as calibration.json."""

from __future__ import annotations

import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from dchm.calibration import Calibration, load_calibration
from dchm.cli import main
from dchm.simulation import SceneConfig, write_scene


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("cal") / "site"
    write_scene(root, SceneConfig(cameras=3, people=2, frames=1, width=160, height=90, seed=5))
    return root


def test_check_draws_the_area_on_each_camera(site: Path, tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    assert main(["calibration", "check", str(site), "--out", str(tmp_path / "c")]) == 0
    out = capsys.readouterr().out
    cal = Calibration.load(site / "calibration.json")
    for name in cal.names:
        assert f"{name}: sees" in out
        pic = cv2.imread(str(tmp_path / "c" / f"check_{name}.png"))
        assert pic.shape[:2] == cal.camera(name).shape
    assert (tmp_path / "c" / "check.png").is_file()
    # the drawing changes the frame where the area is (the border is yellow)
    from dchm.commands.calibration import draw_check
    from dchm.datasets import Dataset

    ds = Dataset.open(site)
    img = ds.load_frame(ds.frames[0]).images[cal.names[0]]
    drawn = draw_check(img, cal.camera(cal.names[0]), cal.ground)
    assert np.any(drawn != img) and drawn.shape == img.shape


def test_check_says_when_a_camera_sees_none_of_the_area(site: Path, tmp_path: Path,
                                                         capsys) -> None:  # type: ignore[no-untyped-def]
    d = json.loads((site / "calibration.json").read_text())
    d["cameras"][1]["t"] = [-v for v in d["cameras"][1]["t"]]   # a sign error
    d["cameras"][1]["R"] = [[-v for v in row] for row in d["cameras"][1]["R"]]
    (tmp_path / "bad.json").write_text(json.dumps(d))
    rc = main(["calibration", "check", str(tmp_path / "bad.json"), "--out", str(tmp_path / "c")])
    out = capsys.readouterr().out
    assert rc == 1 and "sees none of the ground area" in out


def _write_xml(folder: Path, stem: str, cam) -> None:  # type: ignore[no-untyped-def]
    (folder / "intrinsic").mkdir(parents=True, exist_ok=True)
    (folder / "extrinsic").mkdir(parents=True, exist_ok=True)
    fs = cv2.FileStorage(str(folder / "intrinsic" / f"intr_{stem}.xml"), cv2.FILE_STORAGE_WRITE)
    fs.write("camera_matrix", np.asarray(cam.K))
    fs.write("distortion_coefficients", np.asarray(cam.dist).reshape(5, 1))
    fs.release()
    rvec, _ = cv2.Rodrigues(np.asarray(cam.R))
    fs = cv2.FileStorage(str(folder / "extrinsic" / f"extr_{stem}.xml"), cv2.FILE_STORAGE_WRITE)
    fs.write("rvec", rvec)
    fs.write("tvec", np.asarray(cam.t).reshape(3, 1))
    fs.release()


def test_convert_native_xml_to_json(site: Path, tmp_path: Path) -> None:
    cal = Calibration.load(site / "calibration.json")
    xml = tmp_path / "calibrations"
    for i, cam in enumerate(cal):
        _write_xml(xml, f"Camera{i + 1}", cam)  # MultiviewX stems: metres
    g = cal.ground
    assert main(["calibration", "convert", str(tmp_path), "--out", str(tmp_path / "c.json"),
                 "--size", str(cal.cameras[0].width), str(cal.cameras[0].height),
                 "--ground", *map(str, (*g.x_range, *g.y_range))]) == 0
    back = load_calibration(tmp_path / "c.json")
    assert back.names == cal.names
    for a, b in zip(back, cal, strict=True):
        np.testing.assert_allclose(a.K, b.K)
        np.testing.assert_allclose(a.R, b.R, atol=1e-9)
        np.testing.assert_allclose(a.t, b.t, atol=1e-9)


def test_check_on_real_footage(shared_data: Path, tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    """terrace-dev's calibration fits its footage: every camera sees much of the area."""
    site = shared_data / "terrace-dev"
    if not site.is_dir():
        pytest.skip(f"{site} not found")
    assert main(["calibration", "check", str(site), "--out", str(tmp_path / "c")]) == 0
    out = capsys.readouterr().out
    seen = [int(m) for m in re.findall(r"sees (\d+) % of the area", out)]
    assert len(seen) == 4 and min(seen) >= 40
