"""``dchm.client``: the service's routes from Python (scenes, detection with arrays and with
ground-truth masks and depth, errors by status, the event stream), without torch or FastAPI
in the client's own imports."""

from __future__ import annotations

import socket
import subprocess
import sys

import numpy as np
import pytest
from fastapi.testclient import TestClient

from dchm.client import Client, ServiceError, ServiceUnreachable, parse_sse
from dchm.datasets import Dataset
from dchm.simulation import SceneConfig, write_scene
from service.core.config import Settings
from service.main import create_app

TOKEN = "client-token-42"


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Dataset:
    root = tmp_path_factory.mktemp("client") / "scene"
    write_scene(root, SceneConfig(cameras=4, people=4, frames=1, width=240, height=135, seed=0))
    return Dataset.open(root)


@pytest.fixture()
def api():
    with TestClient(create_app(Settings(no_model=True, auth_token=TOKEN))) as http:
        yield Client(http=http, token=TOKEN)


def test_scene_and_detection_round_trip(api: Client, scene: Dataset) -> None:
    assert api.health()["status"] == "ok"
    summary = api.put_scene("site", scene.calibration, scene.backgrounds(),
                            segmenter="given", depth="oracle")
    assert summary["scene"] == "site" and [c["name"] for c in summary["cameras"]] == \
        scene.calibration.names
    assert "site" in api.scenes()["scenes"]
    assert api.get_scene("site")["segmenter"] == "given"
    fs = scene.load_frame(scene.frames[0])
    answer = api.detect("site", fs.images, masks=fs.masks, depths=fs.depths, frame_set="f1",
                        timestamp=12.5)
    assert answer["frame_set"] == "f1" and answer["timestamp"] == 12.5
    gt = scene.ground_truth(scene.frames[0]).positions
    got = np.array([[d["x"], d["y"]] for d in answer["detections"]])
    assert len(got) == len(gt)  # GT masks and depth: every person, where they are
    dist = np.linalg.norm(got[:, None] - gt[None], axis=2).min(axis=1)
    assert dist.max() < 0.5, dist
    assert api.delete_scene("site")["scene"] == "site"


def test_errors_carry_the_status_and_detail(api: Client, scene: Dataset) -> None:
    with pytest.raises(ServiceError) as e:
        api.get_scene("nope")
    assert e.value.status == 404 and "nope" in e.value.detail
    with pytest.raises(ServiceError) as e:
        api.frame("nope", "C1", frame_set=3)
    assert e.value.status == 404
    with pytest.raises(ValueError, match="uint8 RGB"):
        api.detect("site", {"C1": np.zeros((4, 4), np.float32)})
    wrong = Client(http=api.http, token="wrong")
    with pytest.raises(ServiceError) as e:
        wrong.scenes()
    assert e.value.status == 401


def test_unreachable_service_is_one_error() -> None:
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with Client(f"http://127.0.0.1:{port}", timeout=2.0) as api, \
            pytest.raises(ServiceUnreachable, match="cannot reach the service"):
        api.health()


def test_events_come_as_dicts(api: Client, scene: Dataset) -> None:
    api.put_scene("s", scene.calibration)   # events of an unknown scene are a 404
    ev = {"type": "frameset", "scene": "s", "frame_set": 7, "detections": [], "tracks": []}
    api.http.app.state.events.last["s"] = ev  # the newest answer goes out at once
    assert list(api.events("s", limit=1)) == [ev]
    assert api.view_url("s").endswith("/scenes/s/view")


def test_parse_sse_reads_messages_and_skips_the_rest() -> None:
    lines = ["retry: 1000", "", ": keep-alive", "", "event: frameset", "id: 3",
             'data: {"a":', 'data: 1}', "", "event: end", 'data: {"state": "stopped"}']
    assert list(parse_sse(iter(lines))) == [("frameset", {"a": 1}),
                                            ("end", {"state": "stopped"})]


def test_client_imports_neither_torch_nor_fastapi() -> None:
    code = ("import sys, dchm.client; bad = {'torch', 'fastapi', 'service'} & set(sys.modules);"
            " assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)
