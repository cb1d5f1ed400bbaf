"""Issue 22: cameras cannot be turned against the network, no client can exhaust the
service. Each test names the hole it covers; every one failed on the code before.

Every server here listens on the loopback address; nothing leaves the machine."""

from __future__ import annotations

import json
import math
import shutil
import socket
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from conftest import wait_for
from fastapi.testclient import TestClient

from dchm.calibration import Calibration
from dchm.simulation import SceneConfig, generate_scene
from service.core.config import Settings
from service.loopback import ConnectionRecorder
from service.main import create_app
from service.mjpeg import MjpegCapture
from service.runtime import Runtime
from service.sources import SourcePolicy, SourceRefused, parse_url
from service.state import SceneState
from service.streams import (
    StreamError,
    StreamManager,
    StreamOptions,
    StreamSettings,
    ffmpeg_capture,
)

W, H = 64, 48


@pytest.fixture()
def listener():
    made: list[ConnectionRecorder] = []

    def make(answer: bytes | Callable[[socket.socket], None] = b"") -> ConnectionRecorder:
        made.append(ConnectionRecorder(answer))
        return made[-1]

    yield make
    for li in made:
        li.close()


def _cal(cameras: int = 2, width: int = W, height: int = H) -> Calibration:
    cal = generate_scene(SceneConfig(cameras=max(2, cameras), people=0, frames=1,
                                     width=width, height=height)).calibration
    return Calibration(cal.cameras[:cameras], cal.ground, {})


def _runtime_with(sid: str) -> tuple[Runtime, Calibration]:
    """A runtime (no model) with one registered one-camera scene ``sid``."""
    rt = Runtime(Settings(no_model=True))
    cal = _cal(cameras=1)
    rt.register(SceneState(scene_id=sid, calibration=cal, backgrounds=None,
                           segmenter="background", depth="cardboard", method="dchm"))
    return rt, cal


def _client(**stream: object) -> TestClient:
    """The app with the given stream settings (nothing from the environment)."""
    return TestClient(create_app(Settings(no_model=True),
                                 stream_settings=StreamSettings(**stream)))


def _register(c: TestClient, cal: Calibration, sid: str = "s") -> None:
    r = c.put(f"/scenes/{sid}", json={"calibration": cal.to_dict(), "depth": "cardboard"})
    assert r.status_code == 201, r.text


# -- hole 1: cameras as a proxy (SSRF) ------------------------------------------------------
def test_url_sources_are_refused_by_default_and_nothing_is_connected(listener) -> None:
    """No allow list: loopback, decimal IPs, the metadata address, the service's own
    port are all 422 and the loopback listener sees no connection."""
    li = listener(b"HTTP/1.0 200 OK\r\n\r\n")
    cal = _cal()
    with _client() as c:
        _register(c, cal)
        targets = [f"http://127.0.0.1:{li.port}/cam", f"http://2130706433:{li.port}/cam",
                   f"http://0x7f000001:{li.port}/cam", f"http://[::ffff:127.0.0.1]:{li.port}/",
                   "http://169.254.169.254/latest/meta-data/", "http://localhost:8000/health",
                   f"rtsp://127.0.0.1:{li.port}/s"]
        for url in targets:
            r = c.post("/scenes/s/streams", json={"sources": {n: url for n in cal.names}})
            assert r.status_code == 422, (url, r.text)
            assert "DCHM_STREAM_ALLOW" in r.json()["detail"]
    time.sleep(0.3)  # a connection the service would have made would show by now
    assert li.connections == 0


def test_allow_list_is_checked_on_the_resolved_address() -> None:
    policy = SourcePolicy(["10.0.0.0/8", "cam.example"], resolver=lambda h, p: {
        "cam.example": ["127.0.0.1"], "evil.example": ["10.1.2.3", "127.0.0.1"],
        "good.example": ["10.1.2.3"]}.get(h) or [socket.gethostbyname(h)])
    assert policy.check("http://10.1.2.3/x").url == "http://10.1.2.3:80/x"
    assert policy.check("http://good.example:81/x").address == "10.1.2.3"
    assert policy.check("rtsp://cam.example/x").address == "127.0.0.1"  # a trusted name
    for url, why in [("http://2130706433/", "resolves to 127.0.0.1"),
                     ("http://evil.example/", "resolves to 127.0.0.1"),
                     ("http://[::ffff:7f00:1]/", "resolves to 127.0.0.1"),
                     ("http://0177.0.0.1/", "resolves to 127.0.0.1")]:
        with pytest.raises(SourceRefused, match=why):
            policy.check(url)
    mapped = SourcePolicy(["::ffff:10.0.0.0/104"], resolver=lambda h, p: [h])
    assert mapped.check("http://10.9.9.9/").address == "10.9.9.9"


def test_redirects_are_not_followed(listener) -> None:
    """An allowed camera that answers 302 to another (loopback) port: the service does not
    go there; the camera's status names the refused redirect."""
    target = listener(b"HTTP/1.0 200 OK\r\nContent-Type: multipart/x-mixed-replace;"
                      b"boundary=x\r\n\r\n")
    redirect = listener(f"HTTP/1.0 302 Found\r\nLocation: http://127.0.0.1:{target.port}"
                        f"/cam\r\nContent-Length: 0\r\n\r\n".encode())
    rt, cal = _runtime_with("r")
    m = StreamManager(rt, StreamSettings(allow="127.0.0.1", min_reconnect_s=0.05))
    s = m.start("r", {cal.names[0]: f"http://127.0.0.1:{redirect.port}/cam"},
                {"reconnect_s": 0.05})
    try:
        wait_for(lambda: redirect.connections >= 2, "the camera opened twice")
        st = s.status()["cameras"][cal.names[0]]
        assert st["state"] == "reconnecting" and "redirect" in st["error"]
        assert target.connections == 0
    finally:
        m.stop_all()


def test_the_policy_is_checked_again_on_every_reconnect() -> None:
    """DNS that changes after the start (rebinding): the reconnect is refused, the opener
    never sees the new address."""
    answers = {"cam.lan": "10.0.0.5"}
    rt, cal = _runtime_with("d")
    m = StreamManager(rt, StreamSettings(allow="10.0.0.0/24", min_reconnect_s=0.02))
    m.policy.resolver = lambda host, port: [answers[host]]
    opened: list[str] = []

    class Broken:
        def isOpened(self) -> bool:  # noqa: N802
            return False

        def release(self) -> None:
            pass

    def opener(url: str) -> Broken:
        opened.append(url)
        return Broken()

    s = m.start("d", {cal.names[0]: "http://cam.lan/v"}, {"reconnect_s": 0.02}, opener=opener)
    try:
        wait_for(lambda: len(opened) >= 2, "two opens of the allowed address")
        assert set(opened) == {"http://10.0.0.5:80/v"}  # the checked address is opened
        answers["cam.lan"] = "127.0.0.1"
        n = len(opened)
        cam = s.status()["cameras"][cal.names[0]]
        wait_for(lambda: "not in DCHM_STREAM_ALLOW" in (s.status()["cameras"][cal.names[0]]
                                                      ["error"] or ""), "a refused reconnect")
        time.sleep(0.1)
        assert len(opened) <= n + 1  # at most the open already under way when DNS changed
        assert all("127.0.0.1" not in u for u in opened)
        assert cam["state"] in ("connecting", "reconnecting")
    finally:
        m.stop_all()


def test_hls_and_other_schemes_need_the_operator() -> None:
    policy = SourcePolicy(["10.0.0.0/8"], resolver=lambda h, p: [h])
    with pytest.raises(SourceRefused, match="HLS"):
        policy.check("http://10.0.0.1/live/index.m3u8")
    assert SourcePolicy(["10.0.0.0/8"], allow_hls=True, resolver=lambda h, p: [h]).check(
        "https://10.0.0.1/live/index.m3u8?x=1")
    for url in ("file:///etc/passwd", "ftp://10.0.0.1/x", "concat:a|b", "gopher://10.0.0.1/",
                "http://user:pw@10.0.0.1/", "http://@10.0.0.1/", "http:///x"):
        with pytest.raises(SourceRefused):
            policy.check(url)


def test_ffmpeg_gets_only_the_protocols_of_its_source(listener) -> None:
    """A file source opened by FFmpeg cannot reach the network (``protocol_whitelist``)."""
    li = listener(b"HTTP/1.0 404 Not Found\r\n\r\n")
    cap = ffmpeg_capture(f"http://127.0.0.1:{li.port}/x.mkv", "file", timeout_s=2.0)
    assert not cap.isOpened()
    cap.release()
    time.sleep(0.2)
    assert li.connections == 0


# -- hole 2: protocol line injection ----------------------------------------------------------
@pytest.mark.parametrize("url", ["rtsp://10.0.0.1/a\r\nX-Injected: 1",
                                 "rtsp://10.0.0.1/a%0d%0aX: 1", "rtsp://10.0.0.1/a%0AX",
                                 "rtsp://10.0.0.1/a b", "rtsp://10.0.0.1/\x00",
                                 "rtsp://10.0.0.1/caf\u00e9"])
def test_control_characters_in_urls_are_refused(url: str) -> None:
    with pytest.raises(SourceRefused, match="control|printable"):
        parse_url(url)
    cal = _cal()
    with _client(allow="10.0.0.0/8") as c:
        _register(c, cal)
        r = c.post("/scenes/s/streams", json={"sources": {n: url for n in cal.names}})
        assert r.status_code == 422, r.text


# -- hole 3: stream memory --------------------------------------------------------------------
def test_buffered_frames_are_bounded_in_bytes() -> None:
    """A 1080p camera with buffer 256 (1.5 GiB of frames): refused before anything runs;
    the same buffer of small frames is fine; min_cameras beyond the cameras is refused."""
    big = _cal(cameras=1, width=1920, height=1080)
    with _client(allow="192.0.2.0/24") as c:
        _register(c, big, "big")
        src = {big.names[0]: "http://192.0.2.1/v"}
        r = c.post("/scenes/big/streams", json={"sources": src, "options": {"buffer": 256}})
        assert r.status_code == 422 and "DCHM_STREAM_MAX_STREAM_MB" in r.json()["detail"]
        for n in (2, 10**9):
            r = c.post("/scenes/big/streams", json={"sources": src,
                                                    "options": {"min_cameras": n}})
            assert r.status_code == 422 and "min_cameras" in r.json()["detail"], r.text
        assert c.get("/scenes/big/streams").status_code == 404  # nothing started


def test_total_stream_memory_is_bounded() -> None:
    cal = _cal(cameras=1, width=1920, height=1080)  # about 6 MiB a frame, 84 MiB a stream
    with _client(allow="192.0.2.0/24", max_total_stream_mb=100) as c:
        for sid in ("a", "b"):
            _register(c, cal, sid)
        c.app.state.streams.opener = lambda url: _NeverOpens()
        src = {cal.names[0]: "http://192.0.2.1/v"}
        assert c.post("/scenes/a/streams", json={"sources": src}).status_code == 201
        r = c.post("/scenes/b/streams", json={"sources": src})
        assert r.status_code == 409 and "DCHM_STREAM_MAX_TOTAL_STREAM_MB" in r.json()["detail"]
        assert c.delete("/scenes/a/streams").status_code == 200
        assert c.post("/scenes/b/streams", json={"sources": src}).status_code == 201


class _BlackCamera:
    """A camera that opens and gives a black frame every 20 ms."""

    def isOpened(self) -> bool:  # noqa: N802
        return True

    def read(self):  # type: ignore[no-untyped-def]
        time.sleep(0.02)
        return True, np.zeros((H, W, 3), np.uint8)

    def get(self, prop: int) -> float:
        return 0.0

    def release(self) -> None:
        pass


class _NeverOpens:
    def isOpened(self) -> bool:  # noqa: N802
        return False

    def release(self) -> None:
        pass


def _mjpeg_server(body: Callable[[socket.socket], None]) -> Callable[[socket.socket], None]:
    def answer(conn: socket.socket) -> None:
        conn.sendall(b"HTTP/1.0 200 OK\r\nContent-Type: multipart/x-mixed-replace; "
                     b"boundary=frame\r\n\r\n")
        body(conn)
    return answer


def test_an_mjpeg_part_without_an_end_is_cut_at_the_limit(listener) -> None:
    """One part that never ends (no boundary, no length): read up to the part limit, then
    the camera fails and reconnects; the bytes held stay under the limit."""
    sent = []

    def endless(conn: socket.socket) -> None:
        conn.sendall(b"--frame\r\nContent-Type: image/jpeg\r\n\r\n\xff\xd8")
        chunk = b"\x00" * 65536
        for _ in range(200):  # 12.5 MiB at most, bounded
            try:
                conn.sendall(chunk)
            except OSError:
                return
            sent.append(len(chunk))

    li = listener(_mjpeg_server(endless))
    cap = MjpegCapture(parse_url(f"http://127.0.0.1:{li.port}/v"), host_header="x",
                       max_part_bytes=1 << 20)
    assert cap.isOpened(), cap.error
    ok, img = cap.read()
    assert not ok and img is None and "larger than 1048576 bytes" in cap.error
    assert sum(sent) < 200 * 65536  # the reader stopped reading; the server was cut off


def test_an_mjpeg_part_claiming_a_huge_length_or_size_is_refused(listener) -> None:
    def claims(conn: socket.socket) -> None:
        conn.sendall(b"--frame\r\nContent-Type: image/jpeg\r\nContent-Length: 999999999"
                     b"\r\n\r\n")

    li = listener(_mjpeg_server(claims))
    cap = MjpegCapture(parse_url(f"http://127.0.0.1:{li.port}/v"), host_header="x",
                       max_part_bytes=1 << 20)
    assert cap.read() == (False, None) and "Content-Length" in cap.error

    import struct

    from dchm.imageio import encode_image

    real = encode_image(np.zeros((8, 8, 3), np.uint8), ".jpg")
    i = real.index(b"\xff\xc0")
    bomb = real[:i + 5] + struct.pack(">HH", 60000, 60000) + real[i + 9:]

    def bomb_part(conn: socket.socket) -> None:
        conn.sendall(b"--frame\r\nContent-Type: image/jpeg\r\nContent-Length: "
                     + str(len(bomb)).encode() + b"\r\n\r\n" + bomb + b"\r\n")

    li = listener(_mjpeg_server(bomb_part))
    cap = MjpegCapture(parse_url(f"http://127.0.0.1:{li.port}/v"), host_header="x",
                       max_part_bytes=1 << 20, max_pixels=4096 * 3072)
    assert cap.read() == (False, None) and "60000x60000" in cap.error


@pytest.mark.skipif(shutil.which("ffmpeg") is None, reason="ffmpeg not installed")
def test_mjpeg_reader_reads_an_ffmpeg_camera(tmp_path: Path) -> None:
    """The service's own MJPEG reader against FFmpeg's HTTP server (the loopback test of
    tests/test_streams.py runs it through a whole stream)."""
    import subprocess

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    proc = subprocess.Popen(
        ["ffmpeg", "-hide_banner", "-loglevel", "error", "-re", "-f", "lavfi", "-i",
         f"testsrc=size={W}x{H}:rate=10", "-t", "20", "-c:v", "mjpeg", "-f", "mpjpeg",
         "-listen", "1", f"http://127.0.0.1:{port}/cam"],
        stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        cap = None
        for _ in range(50):  # until FFmpeg listens (bounded)
            cap = MjpegCapture(parse_url(f"http://127.0.0.1:{port}/cam"), host_header="x",
                               max_part_bytes=1 << 20)
            if cap.isOpened():
                break
            time.sleep(0.1)
        assert cap is not None and cap.isOpened(), cap.error if cap else None
        for _ in range(3):
            ok, img = cap.read()
            assert ok and img.shape == (H, W, 3)
        cap.release()
    finally:
        proc.kill()
        proc.wait(5)


# -- hole 7: time settings ---------------------------------------------------------------------
def test_time_options_have_floors_and_finite_ranges() -> None:
    settings = StreamSettings()
    for bad in ({"stall_s": math.inf}, {"reconnect_s": math.inf}, {"tolerance_s": math.inf},
                {"late_s": math.nan}, {"stall_s": -1}, {"tolerance_s": -0.1}):
        with pytest.raises(StreamError):
            StreamOptions.from_dict(bad)
    for bad, what in (({"reconnect_s": 0.001}, "DCHM_STREAM_MIN_RECONNECT_S"),
                      ({"stall_s": 1e9}, "DCHM_STREAM_MAX_TIME_S"),
                      ({"late_s": 1e6}, "DCHM_STREAM_MAX_TIME_S")):
        with pytest.raises(StreamError, match=what):
            StreamOptions.from_dict(bad).check_limits(settings, 2)
    cal = _cal()
    with _client(allow="192.0.2.0/24") as c:
        _register(c, cal)
        src = json.dumps({n: "http://192.0.2.1/v" for n in cal.names})
        for opts in ('{"reconnect_s": 0.001}', '{"stall_s": Infinity}',
                     '{"tolerance_s": 1e999}'):
            r = c.post("/scenes/s/streams", content=f'{{"sources": {src}, "options": {opts}}}',
                       headers={"content-type": "application/json"})
            assert r.status_code == 422, (opts, r.text)


# -- hole 4: long names ------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["C" * 65, "C" * 1_000_000, "a\nb", "a b", "", "é", "a/b"])
def test_camera_names_follow_the_scene_id_pattern(name: str) -> None:
    d = _cal().to_dict()
    d["cameras"][0]["name"] = name
    with _client() as c:
        r = c.put("/scenes/n", json={"calibration": d, "depth": "cardboard"})
        assert r.status_code in (413, 422), r.text
        assert len(r.text) < 1000  # the answer does not echo the name
        assert c.get("/scenes").json()["scenes"] == []


def test_a_json_scene_body_is_bounded_like_a_multipart_field() -> None:
    d = _cal().to_dict()
    d["meta"] = {"pad": "x" * 300_000}
    with TestClient(create_app(Settings(no_model=True, max_field_bytes=256 * 1024))) as c:
        r = c.put("/scenes/j", json={"calibration": d, "depth": "cardboard"})
        assert r.status_code == 413 and "max_field_bytes" in r.json()["detail"]
        r = c.put("/scenes/j", files={"calibration": ("c.json", json.dumps(d).encode())},
                  data={"depth": "cardboard"})  # a calibration file part: the same bound
        assert r.status_code == 422 and "max_field_bytes" in r.json()["detail"]


# -- hole 5: slow bodies and heads -------------------------------------------------------------
def _trickle(host: str, port: int, source: str = "127.0.0.1") -> socket.socket:
    s = socket.create_connection((host, port), timeout=30, source_address=(source, 0))
    s.sendall(b"PUT /scenes/x HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
              b"Content-Length: 1000\r\n\r\n{")
    return s


def test_one_client_cannot_take_every_reading_place() -> None:
    """Bodies trickling from one address: beyond max_reading_per_client that address gets
    429; another address is still served (it got 503 for the whole body time-out)."""
    import httpx

    from service.server import serve_in_thread

    settings = Settings(no_model=True, port=0, max_reading=3, max_reading_per_client=2,
                        body_timeout_s=20.0)
    with serve_in_thread(settings) as url:
        host, port = url.removeprefix("http://").split(":")
        slow = [_trickle(host, int(port)) for _ in range(2)]
        try:
            with httpx.Client(base_url=url, timeout=30) as c:
                wait_for(lambda: c.get("/health").json()["queue"]["reading"] == 2,
                         "the two slow bodies being read")
                r = c.put("/scenes/y", json={"calibration": _cal().to_dict()})
                assert r.status_code == 429 and "max_reading_per_client" in r.text
                assert r.headers["retry-after"]
            other = httpx.Client(base_url=url, timeout=30, transport=httpx.HTTPTransport(
                local_address="127.0.0.2"))
            with other:
                r = other.put("/scenes/y", json={"calibration": _cal().to_dict(),
                                                 "depth": "cardboard"})
                assert r.status_code == 201, r.text
        finally:
            for s in slow:
                s.close()


def test_a_request_head_that_never_ends_is_closed() -> None:
    from service.server import serve_in_thread

    with serve_in_thread(Settings(no_model=True, port=0, header_timeout_s=0.5)) as url:
        host, port = url.removeprefix("http://").split(":")
        for head in (b"", b"GET /health HTTP/1.1\r\nHost: x\r\n", b"GET /he"):
            s = socket.create_connection((host, int(port)), timeout=10)
            with s:
                s.sendall(head)
                assert s.recv(100) == b""  # closed by the server (not the 10 s time-out)
        # A whole head is served, and a kept-alive connection gets a new time for the next.
        s = socket.create_connection((host, int(port)), timeout=10)
        with s:
            s.sendall(b"GET /health HTTP/1.1\r\nHost: x\r\n\r\n")
            assert s.recv(20).startswith(b"HTTP/1.1 200")
            got = b""
            while chunk := s.recv(65536):
                got += chunk
            # closed after the answer by the head time-out (or keep-alive), never hanging


# -- hole 6: event subscribers -----------------------------------------------------------------
def test_events_of_unknown_scenes_are_404_and_subscribers_are_capped(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """404 for a scene never registered; one subscriber more than a cap is 503; a client
    that goes away gives its place back."""
    import httpx

    from service.server import serve_in_thread

    monkeypatch.setenv("DCHM_STREAM_MAX_SUBSCRIBERS_PER_SCENE", "1")
    monkeypatch.setenv("DCHM_STREAM_MAX_SUBSCRIBERS", "2")
    with serve_in_thread(Settings(no_model=True, port=0)) as url, \
            httpx.Client(base_url=url, timeout=30) as c:
        assert c.get("/scenes/never/events?timeout=1").status_code == 404
        for sid in ("a", "b", "c"):
            r = c.put(f"/scenes/{sid}", json={"calibration": _cal().to_dict(),
                                              "depth": "cardboard"})
            assert r.status_code == 201
        opened = []
        try:
            for sid in ("a", "b"):
                resp = c.send(c.build_request("GET", f"/scenes/{sid}/events?timeout=30"),
                              stream=True)
                assert resp.status_code == 200
                opened.append(resp)
            r = c.get("/scenes/a/events?timeout=1")
            assert r.status_code == 503 and "PER_SCENE" in r.json()["detail"]
            assert r.headers["retry-after"]
            r = c.get("/scenes/c/events?timeout=1")
            assert r.status_code == 503 and "DCHM_STREAM_MAX_SUBSCRIBERS" in r.text
        finally:
            for resp in opened:
                resp.close()
        # The clients went away: their places come back (at the next keep-alive, <= 10 s).
        wait_for(lambda: c.get("/scenes/c/events?timeout=0.2").status_code == 200,
                 "a place given back")


# -- hole 8: the access log --------------------------------------------------------------------
def test_a_path_cannot_forge_an_access_log_line(caplog: pytest.LogCaptureFixture) -> None:
    import logging

    with _client() as c, caplog.at_level(logging.INFO, logger="dchm.access"):
        c.get('/scenes/a%0A127.0.0.1%20%22GET%20/admin%22%20200%0D')
    lines = [r.getMessage() for r in caplog.records if r.name == "dchm.access"]
    assert len(lines) == 1
    assert "\n" not in lines[0] and "\r" not in lines[0] and "a\\n127" in lines[0]
    assert lines[0].count('"') == 2  # only the log's own quotes


# -- hole 9: models of another task --------------------------------------------------------------
def test_a_model_of_another_task_is_422_and_not_listed_as_depth() -> None:
    from dchm.models import SHIPPED_MODELS_DIR

    if not (SHIPPED_MODELS_DIR / "person-boxes.json").is_file():
        pytest.skip("the shipped person-box model is not in this checkout")
    with TestClient(create_app(Settings(no_model=True))) as c:
        h = c.get("/health").json()["models"]
        assert "person-boxes" not in h["available"]
        assert h["others"]["person-boxes"] == "person-boxes"
        cal = _cal().to_dict()
        r = c.put("/scenes/m", json={"calibration": cal, "segmenter": "onnx",
                                     "segmentation_model": "person-boxes"})
        assert r.status_code == 422 and "not a segmentation model" in r.json()["detail"]
        r = c.put("/scenes/m", json={"calibration": cal, "depth_model": "person-boxes"})
        assert r.status_code == 422 and "not a depth model" in r.json()["detail"]


# -- hole 10: the bearer scheme ----------------------------------------------------------------
def test_the_bearer_scheme_is_case_insensitive() -> None:
    with TestClient(create_app(Settings(no_model=True, auth_token="s3cret"))) as c:
        for header in ("Bearer s3cret", "bearer s3cret", "BEARER  s3cret"):
            assert c.get("/scenes", headers={"Authorization": header}).status_code == 200
        for header in ("Bearer wrong", "Basic s3cret", "s3cret", "Bearer", ""):
            assert c.get("/scenes", headers={"Authorization": header}).status_code == 401


# -- hole 11: documented statuses --------------------------------------------------------------
def test_stream_routes_document_what_the_request_edge_answers() -> None:
    with _client() as c:
        paths = c.get("/openapi.json").json()["paths"]
    post = set(paths["/scenes/{scene_id}/streams"]["post"]["responses"])
    assert {"400", "401", "404", "408", "409", "413", "422", "429", "503"} <= post
    assert {"404", "503"} <= set(paths["/scenes/{scene_id}/events"]["get"]["responses"])
    for path, method in (("/detect", "post"), ("/scenes/{scene_id}", "put")):
        assert "429" in paths[path][method]["responses"]


# -- hole 12: a scene deleted while its frame set runs -------------------------------------------
def test_a_scene_deleted_mid_frame_set_stops_its_stream_cleanly(
        monkeypatch: pytest.MonkeyPatch) -> None:
    import service.detection as detection

    rt, cal = _runtime_with("g")
    real = detection.detect_parts

    def delete_first(runtime, parts, *more):  # type: ignore[no-untyped-def]
        runtime.store.delete("g")  # the DELETE lands between the check and the detection
        return real(runtime, parts, *more)

    monkeypatch.setattr(detection, "detect_parts", delete_first)

    m = StreamManager(rt, StreamSettings(allow="192.0.2.0/24"))
    s = m.start("g", {cal.names[0]: "http://192.0.2.1/v"}, opener=lambda url: _BlackCamera())
    try:
        wait_for(lambda: not s.running, "the stream to stop")
        assert s.state == "stopped" and s.error == "the scene was deleted"
    finally:
        m.stop_all()


def test_a_deleted_scene_leaves_no_stream_series_or_answer() -> None:
    """Label values do not outlive their scene (hole 4's /metrics growth): DELETE /scenes
    stops its stream at once and drops its figures and newest answer."""
    from service.stream_metrics import STREAM_STATS

    cal = _cal()
    with _client(allow="192.0.2.0/24") as c:
        _register(c, cal, "gone")
        c.app.state.streams.opener = lambda url: _BlackCamera()
        r = c.post("/scenes/gone/streams", json={"sources": {
            n: "http://192.0.2.1/v" for n in cal.names}})
        assert r.status_code == 201, r.text
        wait_for(lambda: c.get("/scenes/gone/streams").json()["frame_sets"] >= 1,
                 "a frame set")
        assert 'scene="gone"' in c.get("/metrics").text
        assert c.delete("/scenes/gone").status_code == 200
        assert c.get("/scenes/gone/streams").status_code == 404
        assert 'scene="gone"' not in c.get("/metrics").text
        assert "gone" not in c.app.state.events.last
        assert not any(k.startswith("gone/") for k in STREAM_STATS.snapshot()["frames_read"])


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl not installed")
def test_https_cameras_connect_to_the_checked_address_with_the_name_for_tls(
        tmp_path: Path) -> None:
    """The checked address is dialled; TLS still names the URL's host (SNI, and the
    certificate is checked against it unless tls_verify is off)."""
    import ssl
    import subprocess

    cert, key = tmp_path / "c.pem", tmp_path / "k.pem"
    subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1",
                    "-subj", "/CN=cam.test", "-addext", "subjectAltName=DNS:cam.test",
                    "-keyout", str(key), "-out", str(cert)], check=True,
                   capture_output=True)
    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    ctx.load_cert_chain(cert, key)
    names: list[str | None] = []
    ctx.sni_callback = lambda sock, name, c: names.append(name)
    from dchm.imageio import encode_image

    jpg = encode_image(np.zeros((H, W, 3), np.uint8), ".jpg")

    def answer(conn: socket.socket) -> None:
        with ctx.wrap_socket(conn, server_side=True) as tls:
            tls.recv(4096)
            tls.sendall(b"HTTP/1.0 200 OK\r\nContent-Type: multipart/x-mixed-replace; "
                        b"boundary=f\r\n\r\n--f\r\nContent-Type: image/jpeg\r\n"
                        b"Content-Length: " + str(len(jpg)).encode() + b"\r\n\r\n" + jpg)

    li = ConnectionRecorder(answer)
    try:
        url = parse_url(f"https://cam.test:{li.port}/v")
        cap = MjpegCapture(url, address="127.0.0.1", host_header="cam.test",
                           max_part_bytes=1 << 20, tls_verify=True)
        assert not cap.isOpened() and "CERTIFICATE_VERIFY_FAILED" in (cap.error or "")
        cap = MjpegCapture(url, address="127.0.0.1", host_header="cam.test",
                           max_part_bytes=1 << 20, tls_verify=False)
        assert cap.isOpened(), cap.error
        ok, img = cap.read()
        assert ok and img.shape == (H, W, 3)
        assert names == ["cam.test", "cam.test"]
    finally:
        li.close()


def test_a_bad_allow_list_is_a_bad_setting() -> None:
    from pydantic import ValidationError

    for bad in ("not a host!", "10.0.0.0/33", "999.1.2.3"):
        with pytest.raises(ValidationError, match="allow list"):
            StreamSettings(allow=bad)
    assert StreamSettings(allow="10.0.0.0/24 cam1.site.lan, ::1").policy().describe() == \
        "10.0.0.0/24, ::1/128, cam1.site.lan"
