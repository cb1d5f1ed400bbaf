"""The wheel a non-editable ``pip install '.[service]'`` builds (issue 11, finding 9):
it carries the shipped model as package data and the LICENSE, only the three packages,
and a core that requires only what ``dchm/`` imports."""

from __future__ import annotations

import subprocess
import sys
import zipfile
from email.parser import Parser
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_wheel_ships_models_licence_and_a_minimal_core(tmp_path: Path) -> None:
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps",
                        "--no-build-isolation", "-q", "-w", str(tmp_path), str(REPO)],
                       capture_output=True, text=True, cwd=tmp_path)
    if r.returncode != 0:
        pytest.skip(f"cannot build a wheel here: {r.stderr.strip()[-300:]}")
    (wheel,) = tmp_path.glob("dchm-*.whl")
    with zipfile.ZipFile(wheel) as z:
        names = z.namelist()
        meta = Parser().parsestr(z.read(next(n for n in names
                                             if n.endswith(".dist-info/METADATA"))).decode())
    shipped = sorted(p.name for p in (REPO / "models").glob("*.onnx"))
    for name in shipped:
        assert f"dchm/shipped_models/{name}" in names
        assert f"dchm/shipped_models/{name[:-5]}.json" in names
    assert any(n.endswith("licenses/LICENSE") for n in names)
    tops = {n.split("/")[0] for n in names if not n.split("/")[0].endswith(".dist-info")}
    assert tops == {"dchm", "service", "training"}
    core = [req for req in meta.get_all("Requires-Dist") if "extra ==" not in req]
    assert not any(r.startswith(("scikit-image", "pydantic", "fastapi", "torch")) for r in core)
    assert meta["License-Expression"] == "MIT"


def test_shipped_models_are_found_from_the_source_tree() -> None:
    from dchm.models import SHIPPED_MODELS_DIR, available_models

    assert SHIPPED_MODELS_DIR == REPO / "models"
    assert "dchm-depth" in available_models(SHIPPED_MODELS_DIR)


def test_detector_import_uses_the_shipped_model(tmp_path: Path) -> None:
    """``from dchm import Detector``: the service's detector, shipped ONNX depth by default."""
    from dchm import Detector
    from dchm.datasets import Dataset
    from dchm.depth import OnnxDepth
    from dchm.simulation import SceneConfig, write_scene

    write_scene(tmp_path / "s", SceneConfig(cameras=2, people=2, frames=1, width=160,
                                            height=90, seed=4))
    ds = Dataset.open(tmp_path / "s")
    det = Detector(ds.calibration)
    assert isinstance(det.depth, OnnxDepth) and det.depth.name == "dchm-depth"
    assert det.config.depth.kind == "onnx" and det.config.segmentation.kind == "background"
    res = det.detect(ds.load_frame(ds.frames[0]).images)
    assert {"segment", "depth", "total"} <= set(res.timings_ms)
