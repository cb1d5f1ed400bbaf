"""The replay client (``dchm replay``) in process and over HTTP, and ``dchm demo``."""

from __future__ import annotations

import socket
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from dchm.cli import main
from dchm.datasets import Dataset
from dchm.evaluation import read_points
from dchm.simulation import SceneConfig, write_scene
from service.core.config import Settings
from service.main import create_app
from service.replay import (
    HttpBackend,
    LocalBackend,
    ReplayError,
    ReplayOptions,
    footage_backgrounds,
    replay,
    scene_backgrounds,
)

W, H = 240, 135


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Dataset:
    root = tmp_path_factory.mktemp("replay") / "scene"
    write_scene(root, SceneConfig(cameras=4, people=4, frames=3, width=W, height=H, seed=0))
    return Dataset.open(root)


def test_cli_replay_local_with_gt_masks_and_depth(scene: Dataset, tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "pred.txt"
    rc = main(["replay", "--dataset", str(scene.root), "--local", "--out", str(out),
               "--split", "all", "--segmenter", "given", "--depth", "oracle",
               "--plots", str(tmp_path / "plots"), "--no-progress"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "MODA 100.00" in text and "recall 100.00" in text and "precision 100.00" in text
    rows = read_points(out)
    assert sorted(set(rows[:, 0].astype(int))) == scene.frames
    assert len(rows) == 4 * len(scene.frames)
    plots = sorted(p.name for p in (tmp_path / "plots").glob("*.png"))
    assert "bev_all.png" in plots and len(plots) == 4
    assert f"plot: {tmp_path / 'plots' / 'bev_all.png'}" in text


def test_replay_over_http_equals_local(scene: Dataset, tmp_path: Path) -> None:
    for seg, dep in (("given", "oracle"), ("background", "cardboard")):
        opts = ReplayOptions(split="all", segmenter=seg, depth=dep, progress=False)
        local = replay(scene, LocalBackend(), opts, out=tmp_path / "local.txt")
        with TestClient(create_app(Settings(no_model=True))) as client:
            http = replay(scene, HttpBackend(client), opts, out=tmp_path / "http.txt")
            assert client.get("/scenes/scene").json()["segmenter"] == seg
        assert http.failed == [] and local.failed == []
        assert np.allclose(http.predictions, local.predictions)
        assert (tmp_path / "local.txt").read_text() == (tmp_path / "http.txt").read_text()
        assert http.metrics == local.metrics
        assert {"decode", "segment", "total", "client"} <= set(http.timings_ms[0])


def test_cli_replay_unreachable_service_is_one_line_exit_2(
        scene: Dataset, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    rc = main(["replay", "--dataset", str(scene.root), "--url", f"http://127.0.0.1:{port}",
               "--out", str(tmp_path / "p.txt"), "--no-progress", "--timeout", "5"])
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cannot reach the service" in err[0]


class Flaky:
    """A backend that fails the first ``fails`` calls for ``frame``."""

    def __init__(self, inner: LocalBackend, frame: int, fails: int) -> None:
        self.inner, self.frame, self.fails = inner, frame, fails
        self.calls: dict[int, int] = {}

    def register(self, *a, **k):  # type: ignore[no-untyped-def]
        return self.inner.register(*a, **k)

    def detect(self, scene_id, ds, frame, options):  # type: ignore[no-untyped-def]
        self.calls[frame] = self.calls.get(frame, 0) + 1
        if frame == self.frame and self.calls[frame] <= self.fails:
            raise RuntimeError("HTTP 500: boom")
        return self.inner.detect(scene_id, ds, frame, options)


def test_failed_frame_is_retried_once_then_reported(scene: Dataset) -> None:
    opts = ReplayOptions(split="all", segmenter="given", depth="oracle", progress=False)
    once = Flaky(LocalBackend(), frame=1, fails=1)
    res = replay(scene, once, opts)
    assert res.failed == [] and once.calls == {0: 1, 1: 2, 2: 1}
    assert res.metrics is not None and res.metrics.fn == 0

    always = Flaky(LocalBackend(), frame=1, fails=99)
    res = replay(scene, always, opts)
    assert [f.frame for f in res.failed] == [1] and "boom" in res.failed[0].error
    assert always.calls[1] == 2
    # The failed frame is scored: its people count as missed, not silently dropped.
    assert res.metrics is not None
    assert res.metrics.n_frames == 3 and res.metrics.fn == len(scene.ground_truth(1))


def test_median_background_recovers_the_empty_site(scene: Dataset) -> None:
    med = footage_backgrounds(scene, scene.frames)
    bgs = scene.backgrounds()
    for name in scene.calibration.names:
        assert med[name].shape == (H, W, 3) and med[name].dtype == np.uint8
        person_free = np.all([scene.load_frame(f).masks[name] == 0 for f in scene.frames], 0)
        assert person_free.mean() > 0.5
        assert np.array_equal(med[name][person_free], bgs[name][person_free])


def test_footage_background_follows_the_scene_config(scene: Dataset) -> None:
    plain = footage_backgrounds(scene, scene.frames)
    # the seed is worked at the scene's processing size, as the scene will run
    small = footage_backgrounds(scene, scene.frames, config={"fusion": {"max_side": 64}})
    name = scene.calibration.names[0]
    assert small[name].shape == plain[name].shape
    assert not np.array_equal(small[name], plain[name])
    # overrides that do not parse leave the defaults (registration reports them)
    bad = footage_backgrounds(scene, scene.frames, config={"fusion": {"max_side": "big"}})
    assert all(np.array_equal(bad[n], plain[n]) for n in scene.calibration.names)


def test_replay_refusals(scene: Dataset) -> None:
    class NoBackgroundFolder:
        root = scene.root

        @staticmethod
        def backgrounds() -> None:
            return None

    with pytest.raises(ReplayError, match="background/ folder"):
        scene_backgrounds(NoBackgroundFolder(), "dataset")  # type: ignore[arg-type]
    assert scene_backgrounds(scene, "online") is None
    with TestClient(create_app(Settings(no_model=True))) as client:
        with pytest.raises(ReplayError, match="refused .422.*no ONNX depth model"):
            replay(scene, HttpBackend(client), ReplayOptions(depth="onnx", progress=False))


def test_demo_runs_end_to_end_over_http(tmp_path: Path,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "demo"
    rc = main(["demo", "--out", str(out), "--cameras", "3", "--people", "3", "--frames", "2",
               "--width", str(W), "--height", str(H)])
    assert rc == 0
    text = capsys.readouterr().out
    assert "service up at http://127.0.0.1:" in text
    assert "MODA " in text and "MODP " in text
    assert (out / "predictions.txt").is_file() and (out / "plots" / "bev_all.png").is_file()
    assert f"plot: {out / 'plots' / 'bev_all.png'}" in text
