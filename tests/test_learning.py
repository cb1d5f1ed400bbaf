"""Which frame sets update a scene's learned state (service.learning), the learning state
in every answer (POST /detect, GET /scenes/{id}, /health), seeding a scene from footage
(`dchm background` -> PUT /scenes), replay's live default, and the same detections from
the detector, POST /detect, a replay and a stream over one cold-start sequence."""

from __future__ import annotations

import json
import shutil
import threading
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from dchm.cli import main as cli_main
from dchm.datasets import Dataset
from dchm.imageio import encode_image, read_image
from dchm.simulation import cold_start_tiny_config, write_scene, write_videos
from service.core.config import Settings
from service.errors import ServiceInputError
from service.learning import LearningOrder, LearnRequest, OrderKey, order_key, parse_learn
from service.main import create_app

FRAMES = 5  # frame sets of the cold-start sequence the tests use


# -- the rules, pure --------------------------------------------------------------------------
def test_order_key_is_the_timestamp_else_an_integer_frame_set_else_none() -> None:
    assert order_key("7", "12.5") == OrderKey("timestamp", 12.5)
    assert order_key("7", None) == OrderKey("frame_set", 7.0)
    assert order_key("cam-batch-7", None) is None
    assert order_key(None, None) is None
    with pytest.raises(ServiceInputError, match="timestamp"):
        order_key(None, "soon")
    with pytest.raises(ServiceInputError, match="timestamp"):
        order_key(None, "nan")


def test_learn_field_takes_true_or_false_only() -> None:
    assert parse_learn(None) is True
    assert parse_learn("false") is False and parse_learn("0") is False
    assert parse_learn("True") is True
    with pytest.raises(ServiceInputError, match="'learn'"):
        parse_learn("maybe")


def test_rules_newer_learned_older_and_repeat_not_asked_not_no_key_learned() -> None:
    order = LearningOrder()

    def fs(v: float, clock: str = "frame_set", learn: bool = True) -> LearnRequest:
        return LearnRequest(OrderKey(clock, v), learn)

    def step(req: LearnRequest | None) -> tuple[bool, str | None]:
        v = order.judge(req)
        if v.learn:
            order.commit(req)
        return v.learn, v.reason

    assert step(fs(3)) == (True, None)
    assert step(fs(4)) == (True, None)          # newer: learned
    assert step(fs(2)) == (False, "older")      # older: answered, not learned
    assert step(fs(4)) == (False, "repeat")     # repeated: answered, not learned
    assert step(fs(9, learn=False)) == (False, "asked")
    assert step(fs(5)) == (True, None)          # the asked-off one did not move the key
    assert step(None) == (True, None)           # no key: learned, in arrival order
    assert step(LearnRequest()) == (True, None)
    assert step(fs(1.0, "timestamp")) == (True, None)  # another clock is not compared
    assert order.snapshot() == {"frame_set": 5.0, "timestamp": 1.0}
    assert order.judge(fs(6), learns=False).reason == "not_learning"


# -- the service -------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def cold(tmp_path_factory: pytest.TempPathFactory) -> Dataset:
    """The tiny cold-start scene (people in view from frame 0), its first frames, with no
    background/ folder (the site has no empty frames) and one lossless video per camera."""
    root = tmp_path_factory.mktemp("cold") / "site"
    write_scene(root, cold_start_tiny_config(frames=FRAMES))
    shutil.rmtree(root / "background")
    write_videos(root, fps=2.0)
    return Dataset.open(root)


def _png(img: np.ndarray) -> bytes:
    return encode_image(img, ".png")


def _frame_files(ds: Dataset, frame: int) -> list[tuple[str, tuple[str, bytes, str]]]:
    return [(n, (f"{n}.png", _png(img), "image/png"))
            for n, img in ds.load_frame(frame).images.items()]


def _register(c: TestClient, ds: Dataset, sid: str, backgrounds: dict | None = None,
              **fields: str):
    files = [("calibration", ("calibration.json", ds.calibration.to_json().encode(),
                              "application/json"))]
    files += [(f"background_{n}", (f"{n}.png", _png(img), "image/png"))
              for n, img in (backgrounds or {}).items()]
    r = c.put(f"/scenes/{sid}", files=files, data={"depth": "cardboard", **fields})
    assert r.status_code in (200, 201), r.text
    return r


def _post(c: TestClient, ds: Dataset, sid: str, frame: int, **fields: str) -> dict:
    r = c.post("/detect", data={"scene": sid, **fields}, files=_frame_files(ds, frame))
    assert r.status_code == 200, r.text
    return r.json()


def _points(body: dict) -> list[tuple[float, float]]:
    return [(round(d["x"], 4), round(d["y"], 4)) for d in body["detections"]]


@pytest.fixture()
def client():
    with TestClient(create_app(Settings(no_model=True))) as c:
        yield c


def test_learning_state_in_detect_scene_and_health(client: TestClient, cold: Dataset) -> None:
    _register(client, cold, "cold")
    before = client.get("/scenes/cold").json()
    assert before["background"] == "online"
    assert before["learning"]["state"] == "warming_up"
    assert before["learning"]["frames_seen"] == 0
    assert set(before["learning"]["trusted"]) == set(cold.calibration.names)
    assert before["learned_keys"] == {}
    assert client.get("/health").json()["learning"]["cold"] == {"state": "warming_up",
                                                              "frames_seen": 0}
    a = _post(client, cold, "cold", 0, frame_set="0")
    b = _post(client, cold, "cold", 1, frame_set="1")
    for body in (a, b):
        lg = body["learning"]
        assert body["learned"] is True and body["not_learned"] is None
        assert lg["state"] == "warming_up" and lg["frames_needed"] >= 1
        assert all(0.0 <= v <= 1.0 for v in lg["trusted"].values())
    assert b["learning"]["frames_seen"] > a["learning"]["frames_seen"] > 0
    now = client.get("/scenes/cold").json()
    assert now["learning"] == b["learning"]  # the state after the last frame set
    assert now["learned_keys"] == {"frame_set": 1.0}
    assert client.get("/health").json()["learning"]["cold"] == {
        "state": "warming_up", "frames_seen": b["learning"]["frames_seen"]}


def test_openapi_documents_the_learning_fields(client: TestClient) -> None:
    schemas = client.get("/openapi.json").json()["components"]["schemas"]
    props = schemas["DetectResponse"]["properties"]
    assert {"learning", "learned", "not_learned"} <= set(props)
    assert all(p.get("description") for p in schemas["LearningStatus"]["properties"].values())
    assert "learning" in schemas["SceneSummary"]["properties"]
    assert "learning" in schemas["HealthResponse"]["properties"]


def test_older_repeated_and_asked_off_frame_sets_are_answered_not_learned(
        client: TestClient, cold: Dataset) -> None:
    _register(client, cold, "order")
    seen = []
    for f in range(3):
        body = _post(client, cold, "order", f, frame_set=str(f))
        assert body["learned"] is True
        seen.append(body["learning"]["frames_seen"])
    last = seen[-1]
    cases = [(1, {"frame_set": "1"}, "older"), (2, {"frame_set": "2"}, "repeat"),
             (3, {"frame_set": "3", "learn": "false"}, "asked")]
    for frame, fields, why in cases:
        body = _post(client, cold, "order", frame, **fields)
        assert body["learned"] is False and body["not_learned"] == why, why
        assert body["learning"]["frames_seen"] == last, why  # the model did not learn
    assert client.get("/scenes/order").json()["learned_keys"] == {"frame_set": 2.0}
    # a timestamp orders before the frame set field; then the newer frame is learned
    body = _post(client, cold, "order", 3, frame_set="1", timestamp="100.0")
    assert body["learned"] is True and body["learning"]["frames_seen"] > last
    assert _post(client, cold, "order", 4, timestamp="99.5")["not_learned"] == "older"
    # no key: learned in arrival order
    body = _post(client, cold, "order", 4)
    assert body["learned"] is True and body["frame_set"] is None
    r = client.post("/detect", data={"scene": "order", "learn": "perhaps"},
                    files=_frame_files(cold, 0))
    assert r.status_code == 422 and "'learn'" in r.json()["detail"]


def test_a_frame_set_not_learned_leaves_the_answers_to_come_as_they_were(
        client: TestClient, cold: Dataset) -> None:
    """Scene A sees 0, 1, 2, 3; scene B sees 0, 1, 2, then 0 again (older, answered, not
    learned), then 3: the answers to 3 are the same."""
    for sid in ("a", "b"):
        _register(client, cold, sid)
    for f in range(3):
        _post(client, cold, "a", f, frame_set=str(f))
        _post(client, cold, "b", f, frame_set=str(f))
    assert _post(client, cold, "b", 0, frame_set="0")["learned"] is False
    want, got = (_post(client, cold, s, 3, frame_set="3") for s in ("a", "b"))
    assert _points(got) == _points(want)
    assert got["learning"] == want["learning"]


def test_a_frame_set_not_learned_leaves_the_noise_floor_alone(cold: Dataset) -> None:
    from dchm.config import DetectorConfig
    from dchm.pipeline import Detector

    det = Detector(cold.calibration, config=DetectorConfig().replace(depth={"kind": "cardboard"}))
    for f in range(3):
        det.detect(cold.load_frame(f).images)
    before = det.segmenter.noise_floor()
    det.detect(cold.load_frame(0).images, learn=False)
    assert det.segmenter.noise_floor() == before


def test_registered_backgrounds_adapt_and_are_ordered_too(client: TestClient,
                                                         cold: Dataset) -> None:
    """A scene registered with backgrounds follows the light (bg_adapt, the default): its
    frame sets are ordered like an online scene's; with bg_adapt off it is fixed and
    nothing is learned."""
    from dchm.backgrounds import backgrounds_from_footage

    bgs = backgrounds_from_footage(cold)
    _register(client, cold, "lit", bgs)
    s = client.get("/scenes/lit").json()
    assert s["background"] == "frames" and s["learning"]["state"] == "ready"
    assert s["learning"]["trusted"] == dict.fromkeys(cold.calibration.names, 1.0)
    assert _post(client, cold, "lit", 1, frame_set="1")["learned"] is True
    assert _post(client, cold, "lit", 0, frame_set="0")["not_learned"] == "older"
    _register(client, cold, "fixed", bgs,
              config=json.dumps({"segmentation": {"bg_adapt": False}}))
    assert client.get("/scenes/fixed").json()["learning"]["state"] == "fixed"
    body = _post(client, cold, "fixed", 1, frame_set="1")
    assert body["learned"] is False and body["not_learned"] == "not_learning"
    assert body["learning"]["state"] == "fixed"
    assert client.get("/health").json()["learning"]["fixed"]["state"] == "fixed"


def test_grey_frame_sets_do_not_change_a_registered_scene(tmp_path: Path) -> None:
    """The reporter's case, in a short window: a scene registered with its empty frames
    that adapts to the light is sent grey frame sets (a blanked feed); its answer to a
    real frame set stays what it was."""
    from dchm.config import DetectorConfig
    from dchm.pipeline import Detector
    from dchm.segmentation import BackgroundSegmenter

    root = tmp_path / "lit"
    write_scene(root, cold_start_tiny_config(frames=1))
    ds = Dataset.open(root)
    cfg = DetectorConfig().replace(depth={"kind": "cardboard"}, segmentation={
        "bg_sample_every": 1, "bg_update_every": 1, "bg_history": 5, "bg_max_masked": 2})
    det = Detector(ds.calibration, config=cfg,
                   segmenter=BackgroundSegmenter(cfg.segmentation).fit(ds.backgrounds()))
    img = ds.load_frame(0).images
    before = [(d.x, d.y) for d in det.detect(img, learn=False).detections]
    assert before
    grey = {n: np.full_like(i, 128) for n, i in img.items()}
    for _ in range(10):
        det.detect(grey)
    assert [(d.x, d.y) for d in det.detect(img, learn=False).detections] == before


def test_given_masks_scene_has_no_learning_state(client: TestClient, cold: Dataset) -> None:
    _register(client, cold, "masks", segmenter="given")
    assert client.get("/scenes/masks").json()["learning"] is None
    assert "masks" not in client.get("/health").json()["learning"]


def test_concurrent_frame_sets_of_one_scene_are_checked_and_learned_one_at_a_time(
        cold: Dataset) -> None:
    """Many threads post the same two frame sets (keys 1, then 1 again): the order check,
    the detection and the key update are one step under the scene's lock, so exactly one
    of each key is learned."""
    from service.detection import detect_parts
    from service.forms import Parts
    from service.runtime import Runtime
    from service.state import SceneState

    rt = Runtime(Settings(no_model=True))
    rt.register(SceneState(scene_id="c", calibration=cold.calibration, backgrounds=None,
                           segmenter="background", depth="cardboard", method="dchm"))
    files = {n: _png(img) for n, img in cold.load_frame(1).images.items()}
    detect_parts(rt, Parts(fields={"scene": "c", "frame_set": "0"},
                           files={n: _png(i) for n, i in cold.load_frame(0).images.items()}))
    learned: list[bool] = []
    start = threading.Barrier(4)

    def worker() -> None:
        start.wait()
        res = detect_parts(rt, Parts(fields={"scene": "c", "frame_set": "1"}, files=files))
        learned.append(res.learned)

    threads = [threading.Thread(target=worker) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert sorted(learned) == [False, False, False, True]
    assert rt.learned_keys("c") == {"frame_set": 1.0}


# -- seeding from footage -----------------------------------------------------------------------
def test_dchm_background_writes_pngs_put_scenes_takes(client: TestClient, cold: Dataset,
                                                      tmp_path: Path,
                                                      capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "bg"
    rc = cli_main(["background", "--dataset", str(cold.root), "--out", str(out),
                   "--frames", "4", "--no-progress"])
    assert rc == 0 and "4 backgrounds from 4 frames" in capsys.readouterr().out
    names = cold.calibration.names
    assert sorted(p.name for p in out.iterdir()) == sorted(f"{n}.png" for n in names)
    from dchm.backgrounds import backgrounds_from_footage

    want = backgrounds_from_footage(cold, max_frames=4)  # the Python call, no service
    for n in names:
        img = read_image(out / f"{n}.png")
        assert img.shape == (cold.calibration.camera(n).height, cold.calibration.camera(n).width,
                             3)
        assert np.array_equal(img, want[n])
    files = [("calibration", ("calibration.json", cold.calibration.to_json().encode(),
                              "application/json"))]
    files += [(f"background_{n}", (f"{n}.png", (out / f"{n}.png").read_bytes(), "image/png"))
              for n in names]
    r = client.put("/scenes/seeded", files=files, data={"depth": "cardboard"})
    assert r.status_code == 201, r.text
    s = r.json()
    assert s["background"] == "frames" and all(c["has_background"] for c in s["cameras"])
    # and the folder read as a dataset's background/ gives the same frames
    shutil.copytree(cold.root, tmp_path / "site", ignore=shutil.ignore_patterns("videos"))
    shutil.copytree(out, tmp_path / "site" / "background")
    got = Dataset.open(tmp_path / "site").backgrounds()
    assert got is not None and all(np.array_equal(got[n], want[n]) for n in names)


def test_dchm_background_bad_folder_is_one_line_and_exit_2(tmp_path: Path,
                                                           capsys: pytest.CaptureFixture) -> None:
    rc = cli_main(["background", "--dataset", str(tmp_path / "missing"), "--out",
                   str(tmp_path / "bg"), "--no-progress"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.startswith("dchm background: error:") and "\n" not in err
    assert not (tmp_path / "bg").exists()


def test_backgrounds_from_frames_in_memory() -> None:
    from dchm.backgrounds import BackgroundError, backgrounds_from_footage

    rng = np.random.default_rng(0)
    floor = rng.integers(0, 255, (24, 32, 3), dtype=np.uint8)
    frames = []
    for k in range(5):  # a dark "person" in a different place in each frame
        f = floor.copy()
        f[4:12, 4 + 5 * k: 9 + 5 * k] = 0
        frames.append(f)
    got = backgrounds_from_footage({"C1": frames})
    assert np.abs(got["C1"].astype(int) - floor).max() <= 1
    with pytest.raises(BackgroundError, match="no frames"):
        backgrounds_from_footage({"C1": []})


# -- replay: online by default, one answer for every path ------------------------------------
def test_replay_default_is_online_without_a_background_folder(cold: Dataset) -> None:
    from service.replay import ReplayOptions, batch_background, scene_backgrounds

    assert ReplayOptions().background == "auto"
    assert scene_backgrounds(cold, "auto") is None  # online, from the first frame set
    assert batch_background(cold) == "median"
    assert scene_backgrounds(cold, "median") is not None


def test_detector_post_detect_replay_and_stream_give_the_same_detections(
        client: TestClient, cold: Dataset, tmp_path: Path) -> None:
    """A cold start (people in view from frame 0, no background frames) through the four
    ways in: the detector itself, POST /detect for a scene, `replay` in process with the
    online background, and a stream of the frames as lossless videos (`dchm run`)."""
    from dchm.config import DetectorConfig
    from dchm.pipeline import Detector
    from service.replay import LocalBackend, ReplayOptions, replay

    frames = cold.frames
    assert frames == list(range(FRAMES))
    det = Detector(cold.calibration, config=DetectorConfig().replace(depth={"kind": "cardboard"}))
    from dchm.appearance import descriptors_for
    from dchm.tracking import Tracker, TrackerConfig

    tracker = Tracker(TrackerConfig())
    core, core_learning, core_tracks = [], [], []
    for f in frames:
        images = cold.load_frame(f).images
        res = det.detect(images)
        core.append([(round(d.x, 4), round(d.y, 4)) for d in res.detections])
        core_learning.append(res.learning.to_dict())
        desc = descriptors_for(res.detections, res.masks, images,
                               cameras=cold.calibration.names, stride=2)
        up = tracker.update(np.array([[d.x, d.y] for d in res.detections]).reshape(-1, 2),
                            f / 2.0, desc)  # the videos are 2 fps
        core_tracks.append([(t.id, t.how, t.age) for t in up.tracks])
    assert core_learning[0]["state"] == "warming_up" and any(core)

    _register(client, cold, "same")
    posted = [_post(client, cold, "same", f, frame_set=str(f)) for f in frames]
    assert [_points(b) for b in posted] == core
    assert [b["learning"] for b in posted] == core_learning

    res = replay(cold, LocalBackend(), ReplayOptions(split="all", depth="cardboard",
                                                     background="online", progress=False))
    replayed = [[(round(x, 4), round(y, 4)) for fr, x, y, _ in res.predictions if fr == f]
                for f in frames]
    assert replayed == core

    sources = tmp_path / "sources.json"
    sources.write_text(json.dumps({c: str(cold.root / "videos" / f"{c}.mkv")
                                   for c in cold.calibration.names}))
    events = tmp_path / "events.jsonl"
    rc = cli_main(["run", "--dataset", str(cold.root), "--sources", str(sources),
                   "--depth", "cardboard", "--events", str(events), "--no-progress"])
    assert rc == 0
    evs = [json.loads(line) for line in events.read_text().splitlines()]
    assert [e["index"] for e in evs] == frames
    streamed = [[(d["x"], d["y"]) for d in e["detections"]] for e in evs]
    assert streamed == core  # the events round to 0.1 mm, as `core` does
    assert [e["learning"] for e in evs] == core_learning
    # the stream's tracker sees the same colours (its own descriptors of the same masks)
    assert [[(t["id"], t["how"], t["age"]) for t in e["tracks"]] for e in evs] == core_tracks
    assert any(core_tracks) and all("appearance" in e["timings_ms"] for e in evs)


def test_dchm_background_takes_a_config_file(cold: Dataset, tmp_path: Path,
                                             capsys: pytest.CaptureFixture) -> None:
    """`--config` is a file or inline JSON here as on every other command."""
    cfg = tmp_path / "site.yaml"
    cfg.write_text("segmentation:\n  bg_seed_tolerance: 25\n")
    out = tmp_path / "bg"
    rc = cli_main(["background", "--dataset", str(cold.root), "--out", str(out),
                   "--frames", "4", "--config", str(cfg), "--no-progress"])
    assert rc == 0
    from dchm.backgrounds import backgrounds_from_footage

    want = backgrounds_from_footage(cold, max_frames=4,
                                    config={"segmentation": {"bg_seed_tolerance": 25}})
    for n in cold.calibration.names:
        assert np.array_equal(read_image(out / f"{n}.png"), want[n])
    rc = cli_main(["background", "--dataset", str(cold.root), "--out", str(tmp_path / "x"),
                   "--config", str(tmp_path / "nope.json"), "--no-progress"])
    assert rc == 2 and "no such file" in capsys.readouterr().err
