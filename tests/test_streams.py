"""Streams: video files through `dchm run` (same answers as a replay), frame-set grouping,
stalled / dropped cameras reported and taken back, the HTTP API, events, and a live source
served on the loopback address by a local FFmpeg."""

from __future__ import annotations

import json
import shutil
import socket
import subprocess
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
from conftest import wait_for

from dchm.calibration import Calibration
from dchm.cli import main as cli_main
from dchm.datasets import Dataset
from dchm.imageio import read_image
from dchm.simulation import SceneConfig, generate_scene, write_scene, write_videos
from dchm.simulation.config import SimulationError
from service.core.config import Settings
from service.runtime import Runtime
from service.sources import SourcePolicy
from service.state import SceneState
from service.stream_metrics import STREAM_STATS
from service.streams import (
    StreamError,
    StreamManager,
    StreamOptions,
    StreamSettings,
    resolve_sources,
)

W, H = 64, 48


# -- video files and `dchm run` --------------------------------------------------------------
@pytest.fixture(scope="module")
def video_scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """4 cameras, 3 people, 4 frame sets at 240 x 136, as frame files and videos."""
    root = tmp_path_factory.mktemp("vscene")
    rc = cli_main(["simulate", "--out", str(root), "--cameras", "4", "--people", "3",
                   "--frames", "4", "--width", "240", "--height", "136", "--seed", "5",
                   "--video", "--no-progress"])
    assert rc == 0
    return root


def test_videos_are_lossless_copies_of_the_frames(video_scene: Path) -> None:
    for cam in ("C1", "C4"):
        cap = cv2.VideoCapture(str(video_scene / "videos" / f"{cam}.mkv"), cv2.CAP_FFMPEG)
        got = []
        while True:
            ok, img = cap.read()
            if not ok:
                break
            got.append(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
        cap.release()
        files = sorted((video_scene / "Image_subsets" / cam).iterdir())
        assert len(got) == len(files) == 4
        for img, f in zip(got, files, strict=True):
            assert np.array_equal(img, read_image(f))


def test_videos_refuse_odd_sizes(tmp_path: Path) -> None:
    write_scene(tmp_path, SceneConfig(cameras=2, people=1, frames=1, width=W, height=49))
    with pytest.raises(SimulationError, match="even width and height"):
        write_videos(tmp_path, fps=2.0)


def test_run_gives_the_same_detections_as_replay(video_scene: Path, tmp_path: Path,
                                                 capsys: pytest.CaptureFixture) -> None:
    from service.replay import LocalBackend, ReplayOptions, replay

    events = tmp_path / "events.jsonl"
    sources = tmp_path / "sources.json"
    sources.write_text(json.dumps({c: str(video_scene / "videos" / f"{c}.mkv")
                                   for c in ("C1", "C2", "C3", "C4")}))
    rc = cli_main(["run", "--dataset", str(video_scene), "--sources", str(sources),
                   "--depth", "cardboard", "--events", str(events),
                   "--tracks", str(tmp_path / "tracks.txt"), "--no-progress"])
    out = capsys.readouterr().out
    assert rc == 0 and "4 frame sets, 0 skipped" in out and "(finished)" in out
    evs = [json.loads(line) for line in events.read_text().splitlines()]
    assert [e["index"] for e in evs] == [0, 1, 2, 3]
    assert all(e["missing"] == [] and e["skipped"] == 0 for e in evs)
    got = np.array([[e["index"], d["x"], d["y"]] for e in evs for d in e["detections"]])

    res = replay(Dataset.open(video_scene), LocalBackend(),
                 ReplayOptions(split="all", depth="cardboard", progress=False))
    want = res.predictions[:, :3]
    assert len(want) > 0 and got.shape == want.shape
    np.testing.assert_allclose(got, want, atol=1e-4)  # events round to 0.1 mm
    # Track ids: the same person keeps one id; the tracks file has one row per reported track.
    rows = [r.split() for r in (tmp_path / "tracks.txt").read_text().splitlines()]
    assert rows and all(len(r) == 4 for r in rows)
    ids = {int(r[1]) for r in rows}
    assert len(ids) <= len(want)


def test_resolve_sources_rules(tmp_path: Path) -> None:
    cal = generate_scene(SceneConfig(cameras=2, people=0, frames=1, width=W,
                                     height=H)).calibration
    (tmp_path / "a.mkv").write_bytes(b"x")
    policy = SourcePolicy(["10.0.0.0/24"])
    ok = resolve_sources({"C1": "a.mkv", "C2": "rtsp://10.0.0.1/s"}, cal,
                         files_dir=tmp_path, policy=policy)
    assert ok["C1"] == str(tmp_path / "a.mkv")
    for bad, msg in [({"C1": "a.mkv"}, "missing"), ({"C1": "a.mkv", "C2": "../a.mkv"}, "'..'"),
                     ({"C1": "a.mkv", "C2": "file:///etc/passwd"}, "scheme 'file'"),
                     ({"C1": "a.mkv", "C2": "rtsp://u:secret@10.0.0.1/s"}, "user-info"),
                     ({"C1": "a.mkv", "C2": "rtsp://10.0.1.1/s"}, "not in DCHM_STREAM_ALLOW"),
                     ({"C1": "a.mkv", "C2": "b.mkv"}, "no such video file")]:
        with pytest.raises(StreamError, match=msg):
            resolve_sources(bad, cal, files_dir=tmp_path, policy=policy)
    with pytest.raises(StreamError, match="file sources are disabled"):
        resolve_sources({"C1": "a.mkv", "C2": "a.mkv"}, cal, files_dir=None)
    with pytest.raises(StreamError, match="policy 'all' needs index sync"):
        from service.streams import StreamSession

        StreamSession(Runtime(Settings(no_model=True)), _scene(cal), ok,
                      StreamOptions(policy="all"))
    with pytest.raises(StreamError, match="unknown fields"):
        StreamOptions.from_dict({"polcy": "all"})
    with pytest.raises(StreamError, match="stall_s"):
        StreamOptions.from_dict({"stall_s": "soon"})
    with pytest.raises(StreamError, match="expected an object"):
        StreamOptions.from_dict(["newest"])  # type: ignore[arg-type]
    # hostile tracker settings: a histogram of 10**10 cells, an unbounded lost pool
    for bad, name in (({"appearance_bins": 100_000}, "appearance_bins"),
                      ({"max_lost": 10**9}, "max_lost"), ({"gate_speed": -1}, "gate_speed"),
                      ({"appearance_stride": 0}, "appearance_stride")):
        with pytest.raises(StreamError, match=name):
            StreamOptions.from_dict({"tracker": bad})


# -- fake cameras: stall, drop out, come back ---------------------------------------------------
class FakeDetector:
    """Answers one person at (1, 1) seen by the views it was given (no real detection)."""

    def detect(self, images, masks=None, depths=None):
        det = SimpleNamespace(x=1.0, y=1.0, confidence=1.0, views=sorted(images))
        return SimpleNamespace(detections=[det], timings_ms={"total": 0.1})


def fake_factory(calibration, **kw):
    return FakeDetector()


class FakeCameras:
    """Sources ``http://192.0.2.1/<cam>`` at 25 fps; a camera can stall (reads block) or drop
    out (reads fail and reopening fails) until restored."""

    def __init__(self) -> None:
        self.stalled: dict[str, threading.Event] = {}
        self.down: set[str] = set()
        self.opens: dict[str, int] = {}
        self.closed = threading.Event()

    def opener(self, source: str):
        cam = source.rsplit("/", 1)[-1]
        self.opens[cam] = self.opens.get(cam, 0) + 1
        fake = self

        class Cap:
            def isOpened(self) -> bool:  # noqa: N802
                return cam not in fake.down

            def read(self):
                time.sleep(0.04)
                gate = fake.stalled.get(cam)
                if gate is not None:
                    gate.wait(10.0)  # a stalled network read, bounded
                if cam in fake.down or fake.closed.is_set():
                    return False, None
                return True, np.full((H, W, 3), 100, np.uint8)

            def get(self, prop: int) -> float:
                return 25.0

            def release(self) -> None:
                pass

        return Cap()

    def stall(self, cam: str) -> None:
        self.stalled[cam] = threading.Event()

    def resume(self, cam: str) -> None:
        self.stalled.pop(cam).set()

    def shutdown(self) -> None:
        self.closed.set()
        for ev in list(self.stalled.values()):
            ev.set()


def _scene(cal: Calibration, sid: str = "live") -> SceneState:
    return SceneState(scene_id=sid, calibration=cal, backgrounds=None, segmenter="background",
                      depth="cardboard", method="dchm")


@pytest.fixture()
def live():
    cal = generate_scene(SceneConfig(cameras=3, people=0, frames=1, width=W,
                                     height=H)).calibration
    rt = Runtime(Settings(no_model=True), detector_factory=fake_factory)
    rt.register(_scene(cal))
    cams = FakeCameras()
    # The fake cameras' documentation addresses and the loopback FFmpeg servers allowed;
    # the reconnect floor lowered so the tests reconnect quickly.
    manager = StreamManager(rt, StreamSettings(allow=f"{FAKE_NET}, 127.0.0.1",
                                               min_reconnect_s=0.01))
    events: list[dict] = []
    manager.listeners.append(events.append)
    yield SimpleNamespace(rt=rt, cams=cams, manager=manager, events=events, cal=cal)
    cams.shutdown()
    manager.stop_all()


#: The fake cameras' network (TEST-NET-1, never routed): an IP, so nothing is resolved.
FAKE_NET = "192.0.2.0/24"


def _sources(cal: Calibration) -> dict[str, str]:
    return {c: f"http://192.0.2.1/{c}" for c in cal.names}


def test_stalled_camera_is_reported_and_picked_up_again(live) -> None:
    opts = {"stall_s": 0.3, "tolerance_s": 0.1}
    s = live.manager.start("live", _sources(live.cal), opts, opener=live.cams.opener)
    assert s.sync == "time"
    full = lambda: [e for e in live.events if e.get("type") == "frameset" and not e["missing"]]  # noqa: E731
    wait_for(lambda: len(full()) >= 3, "frame sets of all three cameras")
    live.cams.stall("C2")
    wait_for(lambda: s.status()["cameras"]["C2"]["state"] == "stalled", "C2 reported stalled")
    assert live.manager.summary()["streams"]["live"]["cameras_down"] == {"C2": "stalled"}
    n = len(live.events)
    wait_for(lambda: any(e["missing"] == ["C2"] for e in live.events[n:]),
             "detection going on without C2")
    partial = next(e for e in live.events[n:] if e["missing"] == ["C2"])
    assert partial["cameras"] == ["C1", "C3"]
    assert partial["detections"][0]["views"] == ["C1", "C3"]  # a detector on those two
    live.cams.resume("C2")
    wait_for(lambda: s.status()["cameras"]["C2"]["state"] == "live", "C2 live again")
    n = len(live.events)
    wait_for(lambda: any(e.get("missing") == [] for e in live.events[n:]),
             "frame sets with C2 again")
    assert s.status()["cameras_down"] == []
    ids = [e["frame_set"] for e in live.events if e.get("type") == "frameset"]
    assert ids == list(range(1, len(ids) + 1))  # frame set ids count up without gaps


def test_dropped_camera_reconnects(live) -> None:
    s = live.manager.start("live", _sources(live.cal), {"reconnect_s": 0.05},
                           opener=live.cams.opener)
    wait_for(lambda: s.frame_sets >= 2, "first frame sets")
    live.cams.down.add("C3")
    wait_for(lambda: s.status()["cameras"]["C3"]["state"] == "reconnecting",
             "C3 reported reconnecting")
    wait_for(lambda: live.cams.opens["C3"] >= 3, "C3 reopened again and again")
    assert "C3" in live.manager.summary()["streams"]["live"]["cameras_down"]
    live.cams.down.discard("C3")
    wait_for(lambda: s.status()["cameras"]["C3"]["state"] == "live", "C3 picked up again")
    assert s.status()["cameras"]["C3"]["reconnects"] >= 2
    n = len(live.events)
    wait_for(lambda: any(e.get("missing") == [] for e in live.events[n:]), "C3 in sets again")


def test_newest_policy_bounds_the_backlog(live) -> None:
    """A detector slower than the cameras: the stream skips to the newest set and says how
    many it passed over; each camera's buffer stays within its bound."""

    class Slow(FakeDetector):
        def detect(self, images, masks=None, depths=None):
            time.sleep(0.2)  # 5 frame periods at 25 fps
            return super().detect(images)

    live.rt.detector_factory = lambda calibration, **kw: Slow()
    live.rt.register(_scene(live.cal))  # rebuild with the slow detector
    s = live.manager.start("live", _sources(live.cal), {"buffer": 3},
                           opener=live.cams.opener)
    wait_for(lambda: s.frame_sets >= 4, "four slow frame sets")
    st = s.status()
    assert st["skipped"] > 0
    assert all(c["buffered"] <= 3 for c in st["cameras"].values())
    assert all(c["frames_skipped"] > 0 for c in st["cameras"].values())
    assert sum(e["skipped"] for e in live.events if e.get("type") == "frameset") == \
        s.skipped
    snap = STREAM_STATS.snapshot()
    assert snap["frames_skipped"]["live/C1"] >= st["cameras"]["C1"]["frames_skipped"]


def test_scene_deleted_stops_its_stream(live) -> None:
    s = live.manager.start("live", _sources(live.cal), {}, opener=live.cams.opener)
    wait_for(lambda: s.frame_sets >= 1, "a frame set")
    live.rt.store.delete("live")
    wait_for(lambda: not s.running, "the stream to stop")
    assert s.state == "stopped" and "deleted" in s.error
    assert live.events[-1]["type"] == "end"


# -- the HTTP API ------------------------------------------------------------------------------
def test_stream_api_events_health_and_detect_echo(live) -> None:
    from fastapi.testclient import TestClient

    from service.main import create_app

    rt = Runtime(Settings(no_model=True), detector_factory=fake_factory)
    app = create_app(runtime=rt, stream_settings=StreamSettings(allow=FAKE_NET))
    with TestClient(app) as c:
        app.state.streams.opener = live.cams.opener
        cal = live.cal
        assert c.put("/scenes/s1", json={"calibration": cal.to_dict(),
                                         "depth": "cardboard"}).status_code == 201
        srcs = _sources(cal)
        assert c.post("/scenes/nope/streams", json={"sources": srcs}).status_code == 404
        r = c.post("/scenes/s1/streams", json={"sources": {**srcs, "C1": "a.mkv"}})
        assert r.status_code == 422 and "DCHM_STREAM_FILES_DIR" in r.json()["detail"]
        r = c.post("/scenes/s1/streams", json={"sources": srcs, "options": {"bad": 1}})
        assert r.status_code == 422 and "unknown fields" in r.json()["detail"]
        r = c.post("/scenes/s1/streams", json={"sources": srcs,
                                               "options": {"stall_s": 0.5}})
        assert r.status_code == 201, r.text
        assert r.json()["cameras"]["C1"]["source"] == "http://192.0.2.1/C1"
        assert c.post("/scenes/s1/streams", json={"sources": srcs}).status_code == 409
        # Server-Sent Events: two frame sets, then the server closes (limit).
        msgs = []
        with c.stream("GET", "/scenes/s1/events?limit=2&timeout=20") as resp:
            assert resp.headers["content-type"].startswith("text/event-stream")
            for line in resp.iter_lines():
                if line.startswith("data: "):
                    msgs.append(json.loads(line[6:]))
        assert len(msgs) == 2 and all(m["type"] == "frameset" for m in msgs)
        m = msgs[-1]
        assert {"frame_set", "timestamp", "detections", "tracks", "timings_ms", "skipped",
                "skipped_total", "cameras", "missing"} <= set(m)
        assert "latency" in m["timings_ms"] and m["detections"][0]["views"] == cal.names
        h = c.get("/health").json()
        assert h["streams"]["active"] == 1 and "s1" in h["streams"]["streams"]
        live.cams.stall("C1")
        wait_for(lambda: c.get("/health").json()["streams"]["streams"]["s1"]["cameras_down"]
                 == {"C1": "stalled"}, "/health to report C1 stalled")
        live.cams.resume("C1")
        img = c.get("/scenes/s1/streams/frames/C2.jpg")
        assert img.status_code == 200 and img.headers["content-type"] == "image/jpeg"
        assert c.get("/scenes/s1/streams/frames/C9.jpg").status_code == 404
        st = c.get("/scenes/s1/streams").json()
        assert st["state"] == "running" and st["frame_sets"] >= 2
        page = c.get("/scenes/s1/view")
        assert page.status_code == 200 and 'const SCENE = "s1"' in page.text
        assert "http" not in page.text  # no CDN: everything from this service
        # POST /detect echoes the frame set id and timestamp.
        png = cv2.imencode(".png", np.zeros((H, W, 3), np.uint8))[1].tobytes()
        files = [(n, (f"{n}.png", png, "image/png")) for n in cal.names]
        r = c.post("/detect", data={"scene": "s1", "frame_set": "fs-42",
                                    "timestamp": "1765800000.25"}, files=files)
        assert r.status_code == 200, r.text
        assert r.json()["frame_set"] == "fs-42" and r.json()["timestamp"] == 1765800000.25
        r = c.post("/detect", data={"scene": "s1"}, files=files)
        assert r.json()["frame_set"] is None and r.json()["timestamp"] > 1.7e9
        r = c.post("/detect", data={"scene": "s1", "timestamp": "soon"}, files=files)
        assert r.status_code == 422 and "timestamp" in r.json()["detail"]
        r = c.delete("/scenes/s1/streams")
        assert r.status_code == 200 and r.json()["state"] == "stopped"
        assert c.delete("/scenes/s1/streams").status_code == 404
        assert c.get("/health").json()["streams"]["active"] == 0


def test_stream_figures_for_prometheus(live) -> None:
    prom = pytest.importorskip("prometheus_client", reason="prometheus-client not installed")
    s = live.manager.start("live", _sources(live.cal), {}, opener=live.cams.opener)
    wait_for(lambda: s.frame_sets >= 2, "frame sets")
    reg = prom.CollectorRegistry()
    STREAM_STATS.register(reg)
    text = prom.generate_latest(reg).decode()
    assert 'dchm_stream_frames_read_total{camera="C1",scene="live"}' in text
    assert "dchm_stream_latency_seconds_bucket" in text
    assert "dchm_streams_active" in text


# -- a live source on the loopback address, served by FFmpeg -------------------------------------
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _serve(video: Path, port: int) -> subprocess.Popen:
    """FFmpeg in listen mode: MJPEG over HTTP (an IP camera's stream) on 127.0.0.1, the
    video looped at 10 fps, stopping by itself after 60 s."""
    return subprocess.Popen(
        ["ffmpeg", "-hide_banner", "-loglevel", "error", "-re", "-stream_loop", "-1",
         "-i", str(video), "-t", "60", "-vf", "fps=10", "-c:v", "mjpeg", "-q:v", "3",
         "-f", "mpjpeg", "-listen", "1", f"http://127.0.0.1:{port}/cam"],
        stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


@pytest.mark.skipif(shutil.which("ffmpeg") is None,
                    reason="ffmpeg not installed (Debian package 'ffmpeg'); .ci/run installs it")
def test_loopback_ffmpeg_stream_drops_and_is_picked_up_again(live, video_scene: Path) -> None:
    """Two cameras from FFmpeg servers on 127.0.0.1 through OpenCV's FFmpeg backend; one
    server is killed (the camera drops out) and started again (it comes back)."""
    cal = Calibration(live.cal.cameras[:2], live.cal.ground, {})
    # Videos of this calibration's size (the fixture's scene is larger).
    cams = [c.resized(240, 136) for c in cal.cameras]
    cal = Calibration(tuple(cams), cal.ground, {})
    live.rt.register(_scene(cal, "lo"))
    ports = [_free_port(), _free_port()]
    procs = [_serve(video_scene / "videos" / f"C{k + 1}.mkv", p) for k, p in enumerate(ports)]
    try:
        time.sleep(0.3)  # let the servers listen
        srcs = {c.name: f"http://127.0.0.1:{p}/cam" for c, p in zip(cams, ports, strict=True)}
        # MJPEG over HTTP arrives in bursts (4-5 frames every 0.5 s here: OpenCV reads the
        # socket in chunks), so arrival-time grouping needs a tolerance above the burst
        # period to pair the two cameras.
        s = live.manager.start("lo", srcs, {"stall_s": 1.5, "reconnect_s": 0.2,
                                            "tolerance_s": 0.6, "late_s": 1.0})
        wait_for(lambda: sum(1 for e in live.events if e.get("type") == "frameset"
                             and not e["missing"]) >= 2, "frame sets from both servers")
        procs[1].kill()
        procs[1].wait(5)
        name = cams[1].name
        wait_for(lambda: s.status()["cameras"][name]["state"] in ("reconnecting", "stalled"),
                 f"{name} reported down")
        n = len(live.events)
        wait_for(lambda: any(e.get("missing") == [name] for e in live.events[n:]),
                 "detection going on with the other camera")
        procs[1] = _serve(video_scene / "videos" / "C2.mkv", ports[1])
        wait_for(lambda: s.status()["cameras"][name]["state"] == "live", f"{name} back")
        n = len(live.events)
        wait_for(lambda: any(e.get("missing") == [] for e in live.events[n:]),
                 "both cameras in frame sets again")
        assert s.status()["cameras"][name]["reconnects"] >= 1
    finally:
        live.manager.stop_all()
        for p in procs:
            p.kill()
            p.wait(5)


def test_a_frame_set_without_one_camera_runs_the_real_detector(video_scene: Path) -> None:
    """Cameras left out: the scene's detector rebuilt on the remaining cameras (their
    calibration and background frames) finds the people those cameras see."""
    from service.streams import Frame, FrameSetInput, StreamSession

    ds = Dataset.open(video_scene)
    rt = Runtime(Settings(no_model=True))
    rt.register(SceneState(scene_id="v", calibration=ds.calibration,
                           backgrounds=ds.backgrounds(), segmenter="background",
                           depth="cardboard", method="dchm"))
    srcs = {c: str(video_scene / "videos" / f"{c}.mkv") for c in ds.calibration.names}
    s = StreamSession(rt, rt.store.get("v"), srcs, StreamOptions(policy="all"))
    full = ds.load_frame(1).images
    now = time.monotonic()
    frames = {c: Frame(1, now, time.time(), full[c]) for c in ("C1", "C2", "C3")}
    dets, timings, _ = s._detect(FrameSetInput(frames, ["C4"], 0))
    # The learning state of the cameras' detector goes into the event.
    ev = s._event(FrameSetInput(frames, ["C4"], 0), dets, timings)
    assert s.learning is not None and s.learning["state"] in ("warming_up", "ready", "fixed")
    assert ev["learning"] == s.learning and set(ev["learning"]["trusted"]) == set(frames)
    dets_all, _, _ = s._detect(FrameSetInput({**frames, "C4": Frame(1, now, time.time(),
                                                                 full["C4"])}, [], 0))
    assert dets and dets_all and "detector_total" in timings
    assert all(set(v) <= {"C1", "C2", "C3"} for *_, v in dets)
    assert ("C1", "C2", "C3") in s._subsets  # built once, kept for the next sets


def test_stream_figures_are_on_the_metrics_route() -> None:
    from fastapi.testclient import TestClient

    from service.main import create_app

    with TestClient(create_app(Settings(no_model=True))) as c:
        text = c.get("/metrics").text
    for name in ("dchm_streams_active", "dchm_stream_frames_read_total",
                 "dchm_stream_latency_seconds"):
        assert f"# TYPE {name}" in text, name
