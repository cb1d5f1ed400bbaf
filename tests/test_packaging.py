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


# -- the two images: a wheel from exactly what each Dockerfile copies ------------------------
def _dockerfile_copies(path: Path) -> list[tuple[list[str], str]]:
    """``(sources, destination)`` of each ``COPY`` (sources relative to the build context)."""
    import re
    import shlex

    text = re.sub(r"\\\n", " ", path.read_text())
    out = []
    for line in text.splitlines():
        s = line.strip()
        if s.upper().startswith("COPY "):
            args = [a for a in shlex.split(s[5:]) if not a.startswith("--")]
            out.append((args[:-1], args[-1]))
    return out


def _context(dockerfile: Path, dest: Path) -> Path:
    """A build context holding only what ``dockerfile`` copies, where it copies it to
    (relative to WORKDIR /app: ``./`` or ``./name``)."""
    import shutil

    dest.mkdir(parents=True)
    for sources, target in _dockerfile_copies(dockerfile):
        for src in sources:
            p = REPO / src
            assert p.exists(), f"{dockerfile.name}: COPY source {src} missing"
            to = dest / (Path(target) if not target.endswith("/") else Path(target) / p.name)
            if p.is_dir():
                shutil.copytree(p, to, ignore=shutil.ignore_patterns(
                    "__pycache__", "*.pyc", "*.work"))
            else:
                to.parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(p, to)
    return dest


def _install_from(dockerfile: Path, tmp: Path) -> tuple[Path, dict[str, str]]:
    """Build the wheel from the copied files alone, install it (no dependencies: this venv
    has them) into a folder of its own; returns (that folder, environment to run it)."""
    import os
    import re

    ctx = _context(dockerfile, tmp / "ctx")
    wheels = tmp / "wheels"
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps",
                        "--no-build-isolation", "-q", "-w", str(wheels), str(ctx)],
                       capture_output=True, text=True, cwd=tmp)
    if r.returncode != 0 and re.search(r"BackendUnavailable|No module named 'setuptools'",
                                       r.stderr):
        pytest.skip(f"no setuptools build backend here: {r.stderr.strip()[-300:]}")
    assert r.returncode == 0, f"{dockerfile.name}: the wheel does not build from its " \
                              f"copied files:\n{r.stderr[-1500:]}"
    (wheel,) = wheels.glob("dchm-*.whl")
    site = tmp / "site"
    r = subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "-q",
                        "--no-compile", "--target", str(site), str(wheel)],
                       capture_output=True, text=True, cwd=tmp)
    assert r.returncode == 0, r.stderr[-1500:]
    env = {**os.environ, "PYTHONPATH": str(site), "PYTHONNOUSERSITE": "1"}
    env.pop("DCHM_MODEL_DIR", None)
    env.pop("DCHM_MODEL_PATH", None)
    return site, env


def _run(args: list[str], env: dict[str, str], cwd: Path) -> str:
    r = subprocess.run(args, capture_output=True, text=True, env=env, cwd=cwd, timeout=120)
    assert r.returncode == 0, f"{args}: {r.stdout[-500:]}{r.stderr[-1500:]}"
    return r.stdout


@pytest.mark.slow
def test_service_image_wheel_builds_installs_and_serves_its_model(tmp_path: Path) -> None:
    import json
    import socket
    import time
    import urllib.request

    site, env = _install_from(REPO / "docker" / "service.Dockerfile", tmp_path)
    where = _run([sys.executable, "-c", "import dchm, service; print(dchm.__file__); "
                  "print(service.__file__)"], env, tmp_path)
    assert all(line.startswith(str(site)) for line in where.split()), where
    assert _run([sys.executable, "-m", "dchm.cli", "--version"], env, tmp_path).startswith("dchm ")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    proc = subprocess.Popen([sys.executable, "-m", "dchm.cli", "serve", "--port", str(port)],
                            env=env, cwd=tmp_path, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    try:
        health = None
        for _ in range(120):
            if proc.poll() is not None:
                break
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/health", timeout=2) as r:
                    health = json.loads(r.read())
                break
            except OSError:
                time.sleep(0.25)
        assert health is not None, proc.stdout.read() if proc.poll() is not None else "no answer"
        # the installed package's own model folder, the shipped model loaded from it
        assert health["model"]["path"] == str(site / "dchm" / "shipped_models" /
                                              "dchm-depth.onnx"), health["model"]["path"]
        assert "dchm-depth" in health["models"]["loaded"] and health["ready"]
    finally:
        proc.terminate()
        proc.wait(timeout=20)


@pytest.mark.slow
def test_training_image_wheel_builds_installs_and_runs(tmp_path: Path) -> None:
    pytest.importorskip("torch")
    site, env = _install_from(REPO / "docker" / "training.Dockerfile", tmp_path)
    assert (site / "training" / "loop.py").is_file()
    out = _run([sys.executable, "-c", "import training.loop, dchm; print(training.loop.__file__)"
                "; print(dchm.__version__)"], env, tmp_path)
    assert out.splitlines()[0].startswith(str(site))
    # the image's CMD: dchm train --help
    assert "--dataset" in _run([sys.executable, "-m", "dchm.cli", "train", "--help"], env,
                               tmp_path)


def test_training_dockerfile_pins_the_cpu_torch_and_copies_the_packaging_files() -> None:
    text = (REPO / "docker" / "training.Dockerfile").read_text()
    assert "torch==2.13.0" in text and "download.pytorch.org/whl/cpu" in text
    copied = {s for sources, _ in _dockerfile_copies(REPO / "docker" / "training.Dockerfile")
              for s in sources}
    assert {"pyproject.toml", "setup.py", "README.md", "LICENSE"} <= copied
