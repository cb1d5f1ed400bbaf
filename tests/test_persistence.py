"""Issue 22, hole 13: the scene registry survives a restart. The SQLite store keeps every
scene and stream definition (written before the answer); ``kill -9`` of a streaming
``dchm serve`` and a new start bring the scenes back as they were and restart the stream."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from dchm.calibration import Calibration
from dchm.cli import main as cli_main
from dchm.simulation import SceneConfig, generate_scene
from service.core.config import Settings
from service.persistence import DB_NAME, SqliteSceneStore, open_store
from service.runtime import Runtime
from service.state import InMemorySceneStore, SceneState, SceneStore, SceneStoreFull

REPO = Path(__file__).resolve().parents[1]


def _cal(width: int = 64, height: int = 48) -> Calibration:
    return generate_scene(SceneConfig(cameras=2, people=0, frames=1, width=width,
                                      height=height)).calibration


def _scene(sid: str, cal: Calibration, backgrounds: bool = False) -> SceneState:
    rng = np.random.default_rng(3)
    bgs = {c.name: rng.integers(0, 256, (c.height, c.width, 3), np.uint8)
           for c in cal.cameras} if backgrounds else None
    return SceneState(scene_id=sid, calibration=cal, backgrounds=bgs, segmenter="background",
                      depth="cardboard", method="footpoint",
                      config={"clustering": {"eps": 0.3}}, depth_model=None)


def test_sqlite_store_keeps_scenes_and_streams_across_reopening(tmp_path: Path) -> None:
    cal = _cal()
    store = SqliteSceneStore(tmp_path / "state", max_scenes=2)
    assert isinstance(store, SceneStore)
    a = store.put(_scene("a", cal, backgrounds=True))
    b = store.put(_scene("b", cal))
    store.put_stream("a", {"sources": {"C1": "rtsp://10.0.0.1/s"}, "options": {"buffer": 2}})
    store.put_stream("nope", {"sources": {}})  # no such scene: not kept
    with pytest.raises(SceneStoreFull):
        store.put(_scene("c", cal))
    store.close()

    again = SqliteSceneStore(tmp_path / "state", max_scenes=2)
    assert again.ids() == ["a", "b"] and len(again) == 2
    got = again.get("a")
    assert got is not None and got.revision == a.revision and got.created == a.created
    assert got.calibration.to_dict() == cal.to_dict()
    assert got.config == {"clustering": {"eps": 0.3}} and got.method == "footpoint"
    assert set(got.backgrounds) == set(cal.names)
    for name in cal.names:  # lossless
        assert np.array_equal(got.backgrounds[name], a.backgrounds[name])
    assert again.get("b").backgrounds is None
    assert again.streams() == {"a": {"sources": {"C1": "rtsp://10.0.0.1/s"},
                                     "options": {"buffer": 2}}}
    # Revisions go on from where they were; a new revision drops the stream definition.
    a2 = again.put(_scene("a", cal))
    assert a2.revision > b.revision and again.streams() == {}
    assert again.delete("b") and not again.delete("b")
    again.close()
    third = SqliteSceneStore(tmp_path / "state")
    assert third.ids() == ["a"] and third.get("a").backgrounds is None
    third.put_stream("a", {"sources": {}})
    third.delete("a")
    assert third.streams() == {} and len(third) == 0
    third.close()


def test_memory_only_when_asked(tmp_path: Path) -> None:
    assert isinstance(open_store(None, 4), InMemorySceneStore)
    assert isinstance(open_store(":memory:", 4), InMemorySceneStore)
    assert isinstance(Runtime(Settings(no_model=True)).store, InMemorySceneStore)
    rt = Runtime(Settings(no_model=True, state_dir=str(tmp_path / "s")))
    assert isinstance(rt.store, SqliteSceneStore) and (tmp_path / "s" / DB_NAME).is_file()


def test_a_restarted_runtime_rebuilds_its_scenes(tmp_path: Path) -> None:
    settings = Settings(no_model=True, state_dir=str(tmp_path / "s"))
    rt = Runtime(settings)
    rt.register(_scene("a", _cal(), backgrounds=True))
    kept = rt.memory_bytes()
    rt.store.close()
    again = Runtime.start(settings)
    assert again.store.ids() == ["a"] and again.memory_bytes() == kept  # counted again
    assert again.detector_for(again.store.get("a")) is not None


#: What a scene summary says about learning, not the registry (learned again after a start).
LEARNED = ("learning", "learned_keys")


def _registry(summary: dict) -> dict:
    """A scene summary without what the detector learned since (not stored by design)."""
    return {k: v for k, v in summary.items() if k not in LEARNED}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _serve(port: int, env: dict[str, str], cwd: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "dchm.cli", "serve", "--no-model",
                             "--port", str(port)], env=env, cwd=cwd,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def test_kill_9_mid_stream_then_start_again(tmp_path: Path) -> None:
    """A scene streaming a looped video, a second scene written just before ``kill -9``:
    after a new start both answer as before and the stream runs again."""
    import httpx

    from service.server import wait_healthy

    site = tmp_path / "site"
    assert cli_main(["simulate", "--out", str(site), "--cameras", "2", "--people", "2",
                     "--frames", "4", "--width", "96", "--height", "54", "--seed", "2",
                     "--video", "--no-progress"]) == 0
    cal = json.loads((site / "calibration.json").read_text())
    env = {**os.environ, "PYTHONPATH": str(REPO), "DCHM_STATE_DIR": str(tmp_path / "state"),
           "DCHM_STREAM_FILES_DIR": str(site / "videos"), "DCHM_ACCESS_LOG": "false"}
    port = _free_port()
    url = f"http://127.0.0.1:{port}"
    server = _serve(port, env, tmp_path)
    try:
        wait_healthy(url, 60)
        with httpx.Client(base_url=url, timeout=30) as c:
            r = c.put("/scenes/site", json={"calibration": cal, "depth": "cardboard",
                                            "config": {"clustering": {"eps": 0.4}}})
            assert r.status_code == 201, r.text
            before = r.json()
            r = c.post("/scenes/site/streams", json={
                "sources": {"C1": "C1.mkv", "C2": "C2.mkv"}, "options": {"loop": True}})
            assert r.status_code == 201, r.text
            for _ in range(600):  # until frame sets come (bounded)
                if c.get("/scenes/site/streams").json()["frame_sets"] >= 2:
                    break
                time.sleep(0.05)
            assert c.get("/scenes/site/streams").json()["frame_sets"] >= 2
            last = c.put("/scenes/late", json={"calibration": cal, "depth": "cardboard"})
            assert last.status_code == 201
        server.send_signal(signal.SIGKILL)  # the answer came: it must be on disk
        server.wait(10)

        server = _serve(port, env, tmp_path)
        wait_healthy(url, 60)
        with httpx.Client(base_url=url, timeout=30) as c:
            assert c.get("/scenes").json()["scenes"] == ["late", "site"]
            assert _registry(c.get("/scenes/site").json()) == _registry(before)
            assert _registry(c.get("/scenes/late").json()) == _registry(last.json())
            st = c.get("/scenes/site/streams")
            assert st.status_code == 200 and st.json()["state"] == "running"
            for _ in range(600):
                if c.get("/scenes/site/streams").json()["frame_sets"] >= 2:
                    break
                time.sleep(0.05)
            assert c.get("/scenes/site/streams").json()["frame_sets"] >= 2
            # DELETE forgets the definition: the next start has no stream.
            assert c.delete("/scenes/site/streams").status_code == 200
        server.terminate()
        server.wait(20)
        server = _serve(port, env, tmp_path)
        wait_healthy(url, 60)
        with httpx.Client(base_url=url, timeout=30) as c:
            assert c.get("/scenes/site/streams").status_code == 404
            assert _registry(c.get("/scenes/site").json()) == _registry(before)
    finally:
        server.kill()
        server.wait(10)
