"""Regression tests for issue 11's findings, at the HTTP level: every one of these
requests was answered 200, 500 or held a slot before; now each is a 4xx naming the field,
refused before anything large is decoded or built."""

from __future__ import annotations

import json
import socket
import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient

from dchm.datasets import Dataset
from dchm.imageio import encode_image
from dchm.simulation import SceneConfig, write_scene
from service.core.config import Settings
from service.main import create_app

W, H = 240, 135


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Dataset:
    root = tmp_path_factory.mktemp("hard") / "scene"
    write_scene(root, SceneConfig(cameras=3, people=3, frames=1, width=W, height=H, seed=1))
    return Dataset.open(root)


@pytest.fixture(scope="module")
def frame_png(scene: Dataset) -> list[tuple[str, tuple[str, bytes, str]]]:
    """The first frame's views as PNG parts (made before any test patches the decoders)."""
    return images(scene)


def client(**settings: object) -> TestClient:
    return TestClient(create_app(Settings(**{"no_model": True, **settings})))


def png(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", img)
    assert ok
    return buf.tobytes()


def png_claiming(width: int, height: int, bit_depth: int = 8, colour: int = 2) -> bytes:
    """A tiny PNG whose header claims ``width x height`` (a decompression bomb's header)."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return (struct.pack(">I", len(data)) + kind + data
                + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF))
    ihdr = struct.pack(">IIBBBBB", width, height, bit_depth, colour, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr)
            + chunk(b"IDAT", zlib.compress(b"\x00" * 1024)) + chunk(b"IEND", b""))


def jpeg_claiming(width: int, height: int) -> bytes:
    """A few hundred bytes of JPEG whose frame header claims ``width x height``."""
    real = encode_image(np.zeros((8, 8, 3), np.uint8), ".jpg")
    i = real.index(b"\xff\xc0")
    return real[:i + 5] + struct.pack(">HH", height, width) + real[i + 9:]


def cal_dict(ds: Dataset) -> dict:
    return ds.calibration.to_dict()


def cal_part(d: dict | str) -> tuple[str, tuple[str, bytes, str]]:
    text = d if isinstance(d, str) else json.dumps(d)
    return ("calibration", ("c.json", text.encode(), "application/json"))


def images(ds: Dataset, frame: int | None = None, ext: str = ".png"
           ) -> list[tuple[str, tuple[str, bytes, str]]]:
    fs = ds.load_frame(frame if frame is not None else ds.frames[0])
    return [(n, (f"{n}{ext}", encode_image(im, ext), "image/png")) for n, im in fs.images.items()]


def register(c: TestClient, ds: Dataset, sid: str = "s", **fields: str):
    return c.put(f"/scenes/{sid}", files=[cal_part(cal_dict(ds))],
                 data={"depth": "cardboard", **fields})


def detail(r) -> str:  # type: ignore[no-untyped-def]
    d = r.json()["detail"]
    assert isinstance(d, str), d  # always a string, as the schema says
    return d


@pytest.fixture()
def no_decode(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """Fails the test if any image is decoded; returns the list of attempted decodes."""
    import simplejpeg

    import dchm.imageio as imageio

    calls: list[int] = []

    def refuse(*a, **k):  # type: ignore[no-untyped-def]
        calls.append(1)
        raise AssertionError("decoded an image that its header should have refused")

    monkeypatch.setattr(imageio.cv2, "imdecode", refuse)
    monkeypatch.setattr(simplejpeg, "decode_jpeg", refuse)
    return calls


# -- finding 1: slow bodies hold no detection slot ---------------------------------------
def test_slow_bodies_hold_no_slot_and_time_out(scene: Dataset) -> None:
    """Connections that send headers and no body are read before admission: a valid
    detection is served meanwhile (not 503), /health counts them as 'reading', and each is
    answered 408 after the body time-out."""
    from service.server import serve_in_thread

    # a body time-out long enough that a loaded CI machine still sees the three reading
    settings = Settings(no_model=True, port=0, workers=1, max_queue=0, body_timeout_s=8.0)
    with serve_in_thread(settings) as url:
        import httpx

        host, port = url.removeprefix("http://").split(":")
        slow = []
        for _ in range(3):  # more than workers + max_queue = 1
            s = socket.create_connection((host, int(port)), timeout=30)
            s.sendall(b"POST /detect HTTP/1.1\r\nHost: x\r\nContent-Type: multipart/form-data;"
                      b" boundary=b\r\nContent-Length: 100000\r\n\r\n")
            slow.append(s)
        try:
            with httpx.Client(base_url=url, timeout=30) as c:
                for _ in range(250):  # until the server has seen all three
                    if c.get("/health").json()["queue"]["reading"] == 3:
                        break
                    import time
                    time.sleep(0.02)
                assert c.get("/health").json()["queue"]["reading"] == 3
                assert c.get("/ready").status_code == 200
                files = [cal_part(cal_dict(scene)), *images(scene)]
                r = c.post("/detect", files=files, data={"depth": "cardboard"})
                assert r.status_code == 200, r.text
            for s in slow:
                answer = b""
                while chunk := s.recv(4096):   # headers and body may come apart
                    answer += chunk
                assert answer.startswith(b"HTTP/1.1 408"), answer[:80]
                assert b"body_timeout_s" in answer
        finally:
            for s in slow:
                s.close()


def test_bodies_read_at_once_are_bounded() -> None:
    with client(max_reading=2) as c:
        rt = c.app.state.runtime
        assert rt.admission.reading_enter() and rt.admission.reading_enter()
        try:
            r = c.put("/scenes/x", json={})
            assert r.status_code == 503 and "max_reading" in detail(r)
            assert c.get("/health").status_code == 200  # no body: not limited
        finally:
            rt.admission.reading_leave()
            rt.admission.reading_leave()
        assert c.put("/scenes/x", json={}).status_code == 422


def test_ready_is_503_when_every_slot_is_taken() -> None:
    with client(workers=1, max_queue=0) as c:
        rt = c.app.state.runtime
        assert rt.admission.try_enter()
        try:
            r = c.get("/ready")
            assert r.status_code == 503 and r.json()["ready"] is False
            assert c.get("/health").json()["ready"] is False
        finally:
            rt.admission.leave()
        assert c.get("/ready").status_code == 200


# -- finding 2: memory chosen by the caller ----------------------------------------------
def test_huge_background_header_is_refused_before_decoding(scene: Dataset,
                                                          no_decode: list[int]) -> None:
    with client() as c:
        files = [cal_part(cal_dict(scene))]
        files += [(f"background_{n}", (f"{n}.png", png_claiming(8000, 4500), "image/png"))
                  for n in scene.calibration.names]
        r = c.put("/scenes/big", files=files, data={"depth": "cardboard"})
        assert r.status_code == 422
        assert "8000x4500" in detail(r) and "background_" in detail(r)
        assert no_decode == []


def test_huge_mask_header_is_refused_before_decoding(scene: Dataset, frame_png: list,
                                                    no_decode: list[int]) -> None:
    with client() as c:
        files = [cal_part(cal_dict(scene)), *frame_png]
        name = scene.calibration.names[0]
        files.append((f"mask_{name}", ("m.png", png_claiming(16384, 16384, 16, 0),
                                       "image/png")))
        r = c.post("/detect", files=files, data={"depth": "cardboard"})
        assert r.status_code == 422
        assert f"mask_{name}" in detail(r) and "16384x16384" in detail(r)
        assert no_decode == []


@pytest.mark.parametrize("size", [(60000, 60000), (16000, 9000)])
def test_calibration_with_huge_cameras_is_refused(scene: Dataset, size: tuple[int, int],
                                                  no_decode: list[int]) -> None:
    """A camera larger than max_image_pixels is refused from the calibration alone, so a
    689-byte JPEG that claims 60000x60000 is never decoded."""
    d = cal_dict(scene)
    d["cameras"][0]["width"], d["cameras"][0]["height"] = size
    with client() as c:
        name = d["cameras"][0]["name"]
        files = [cal_part(d), (name, ("a.jpg", jpeg_claiming(*size), "image/jpeg"))]
        r = c.post("/detect", files=files)
        assert r.status_code == 422
        assert "max_image_pixels" in detail(r) and name in detail(r)
        assert no_decode == []


def test_image_header_larger_than_calibrated_is_refused_before_decoding(
        scene: Dataset, no_decode: list[int]) -> None:
    with client() as c:
        files = [cal_part(cal_dict(scene))]
        files += [(n, (f"{n}.jpg", jpeg_claiming(16000, 9000), "image/jpeg"))
                  for n in scene.calibration.names]
        r = c.post("/detect", files=files, data={"depth": "cardboard"})
        assert r.status_code == 422 and "16000x9000" in detail(r)
        assert no_decode == []


def test_bg_history_is_bounded(scene: Dataset) -> None:
    with client(max_bg_history=64) as c:
        cfg = json.dumps({"segmentation": {"bg_history": 100000}})
        r = register(c, scene, config=cfg)
        assert r.status_code == 422 and "bg_history" in detail(r)
        assert register(c, scene, config=json.dumps(
            {"segmentation": {"bg_history": 20}})).status_code == 201


def test_scene_memory_is_capped_per_scene_and_in_total(scene: Dataset) -> None:
    with client(max_scene_mb=0.001) as c:
        r = register(c, scene)
        assert r.status_code == 422 and "max_scene_mb" in detail(r)
        assert c.get("/scenes").json()["scenes"] == []
    with client() as c:  # one scene's estimate sets the total budget for the next client
        assert register(c, scene).status_code == 201
        one = c.get("/health").json()["memory_mb"]
        assert one > 0
    with client(max_total_scene_mb=one * 1.5) as c:
        assert register(c, scene, "a").status_code == 201
        r = register(c, scene, "b")
        assert r.status_code == 409 and "max_total_scene_mb" in detail(r)
        assert register(c, scene, "a").status_code == 200  # replacing frees its share first
        assert c.delete("/scenes/a").status_code == 200
        assert c.get("/health").json()["memory_mb"] == 0
        assert register(c, scene, "b").status_code == 201


# -- finding 3: work chosen by the caller ------------------------------------------------
def test_too_many_cameras_is_refused_and_nothing_is_cached(scene: Dataset) -> None:
    d = cal_dict(scene)
    cam = d["cameras"][0]
    d["cameras"] = [{**cam, "name": f"K{i}"} for i in range(1000)]
    with client(max_cameras=16) as c:
        r = c.post("/detect", files=[cal_part(d)])
        assert r.status_code == 422 and "1000 cameras" in detail(r)
        r = c.put("/scenes/many", json={"calibration": d})
        assert r.status_code == 422 and "max_cameras" in detail(r)
        rt = c.app.state.runtime
        assert len(rt._adhoc) == 0 and rt.memory_bytes() == 0


def test_adhoc_request_missing_images_builds_nothing(scene: Dataset) -> None:
    with client() as c:
        r = c.post("/detect", files=[cal_part(cal_dict(scene)), images(scene)[0]])
        assert r.status_code == 422 and "missing camera parts" in detail(r)
        assert len(c.app.state.runtime._adhoc) == 0


def test_mask_with_too_many_labels_is_refused(scene: Dataset) -> None:
    with client(max_mask_labels=100) as c:
        files = [cal_part(cal_dict(scene)), *images(scene)]
        for n in scene.calibration.names:
            m = (np.arange(W * H) % 5000 + 1).reshape(H, W).astype(np.uint16)
            files.append((f"mask_{n}", ("m.png", png(m), "image/png")))
        r = c.post("/detect", files=files, data={"segmenter": "given", "depth": "cardboard"})
        assert r.status_code == 422
        assert "distinct labels" in detail(r) and "max_mask_labels" in detail(r)


def test_scene_registration_is_admitted_like_detection(scene: Dataset) -> None:
    with client(workers=1, max_queue=0) as c:
        rt = c.app.state.runtime
        assert rt.admission.try_enter()
        try:
            r = register(c, scene)
            assert r.status_code == 503 and r.headers["retry-after"]
        finally:
            rt.admission.leave()
        assert register(c, scene).status_code == 201


# -- finding 4: no 500s ------------------------------------------------------------------
def _deep(n: int) -> str:
    return "[" * n + "]" * n


BIG = "1" + "0" * 309     # 1e309 as an integer literal: OverflowError as a float
HUGE = "9" * 5000        # past Python's 4,300-digit int conversion limit


def _with_literal(ds: Dataset, where: str, literal: str) -> str:
    d = cal_dict(ds)
    cam = d["cameras"][0]
    marker = 123456.5
    if where == "K":
        cam["K"][0][0] = marker
    elif where == "R":
        cam["R"][0][0] = marker
    elif where == "t":
        cam["t"][0] = marker
    elif where == "dist":
        cam["dist"] = [marker, 0, 0, 0, 0]
    elif where == "width":
        cam["width"] = marker
    elif where == "ground":
        d["ground"]["x_range"][1] = marker
    return json.dumps(d).replace(str(marker), literal)


@pytest.mark.parametrize("where", ["K", "R", "t", "dist", "width", "ground"])
@pytest.mark.parametrize("literal", [BIG, HUGE, "1e309", "NaN", "-Infinity"])
def test_absurd_number_literals_are_422(scene: Dataset, where: str, literal: str) -> None:
    with client() as c:
        text = _with_literal(scene, where, literal)
        r = c.post("/detect", files=[cal_part(text), *images(scene)])
        assert r.status_code == 422, r.text
        assert "calibration" in detail(r)
        r = c.put("/scenes/x", content=f'{{"calibration": {text}}}',
                  headers={"content-type": "application/json"})
        assert r.status_code == 422, r.text


@pytest.mark.parametrize("body", [
    '{"calibration": [1]}', '{"calibration": 5}', "5", "[]", '"x"', "null",
    '{"calibration": ' + _deep(1000) + "}", _deep(100000),
    '{"calibration": {"cameras": 5, "ground": 1}}',
    '{"calibration": {"cameras": [5], "ground": {"x_range": [0, 1], "y_range": [0, 1]}}}',
    '{"calibration": {"cameras": [{"name": "C1", "width": "w", "height": 2, "K": "k", '
    '"R": [1], "t": {}}], "ground": {"x_range": [0, 1], "y_range": [0, 1]}}}',
])
def test_malformed_json_scene_bodies_are_422(body: str) -> None:
    with client() as c:
        r = c.put("/scenes/x", content=body, headers={"content-type": "application/json"})
        assert r.status_code == 422, r.text
        detail(r)
        assert c.get("/health").status_code == 200  # and the service goes on


@pytest.mark.parametrize("config", [
    _deep(1000), '{"segmentation": {"bg_history": "x"}}', '{"clustering": 5}',
    '{"fusion": {"max_side": ' + BIG + "}}", '{"fusion": {"max_side": ' + HUGE + "}}",
    '{"segmentation": {"fg_threshold": 1e309}}', "[1]", '{"nope": {}}',
])
def test_malformed_config_is_422(scene: Dataset, config: str) -> None:
    with client() as c:
        r = register(c, scene, config=config)
        assert r.status_code == 422, r.text
        assert "config" in detail(r)


def test_bad_scene_id_detail_is_a_string(scene: Dataset) -> None:
    with client() as c:
        r = register(c, scene, "bad id!")
        assert r.status_code == 422 and "scene_id" in detail(r)


# -- finding 5: no request field names a file --------------------------------------------
@pytest.fixture()
def nothing_opened(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    import onnxruntime

    opened: list[str] = []

    def refuse(path, *a, **k):  # type: ignore[no-untyped-def]
        opened.append(str(path))
        raise AssertionError(f"onnxruntime asked to open {path}")

    monkeypatch.setattr(onnxruntime, "InferenceSession", refuse)
    return opened


@pytest.mark.parametrize("config", [
    {"segmentation": {"onnx_model": "/etc/shadow"}},
    {"segmentation": {"kind": "onnx", "onnx_model": "/etc/passwd"}},
    {"depth": {"model_path": "/etc/passwd"}},
])
def test_config_fields_naming_files_are_refused(scene: Dataset, config: dict,
                                                nothing_opened: list[str]) -> None:
    with client() as c:
        r = register(c, scene, config=json.dumps(config), segmenter="onnx")
        assert r.status_code == 422 and "name a file" in detail(r)
        r = c.put("/scenes/j", json={"calibration": cal_dict(scene), "config": config})
        assert r.status_code == 422 and "name a file" in detail(r)
    assert nothing_opened == []


@pytest.mark.parametrize("name", ["../x", "/etc/passwd", "..", "a/b", "nope", "x.onnx", ""])
def test_model_names_outside_the_folder_are_4xx_and_open_nothing(
        scene: Dataset, tmp_path: Path, name: str, nothing_opened: list[str]) -> None:
    (tmp_path / "x.onnx").write_bytes(b"not opened")  # beside the folder, never opened
    folder = tmp_path / "models"
    folder.mkdir()
    with client(model_dir=folder) as c:
        r = register(c, scene, depth="onnx", depth_model=name)
        if name == "":  # no name: the default model, and there is none
            assert r.status_code == 422 and "no ONNX depth model" in detail(r)
        else:
            assert r.status_code == 422 and "depth_model" in detail(r)
        files = [cal_part(cal_dict(scene)), *images(scene)]
        r = c.post("/detect", files=files, data={"depth_model": name} if name else {})
        assert r.status_code in (200, 422)
        if name:
            assert r.status_code == 422 and "depth_model" in detail(r)
    assert nothing_opened == []


def test_onnx_segmenter_takes_a_model_name_only(scene: Dataset, tmp_path: Path,
                                                nothing_opened: list[str]) -> None:
    with client(model_dir=tmp_path) as c:
        r = register(c, scene, segmenter="onnx")
        assert r.status_code == 422 and "segmentation_model" in detail(r)
        r = register(c, scene, segmenter="onnx", segmentation_model="../../etc/passwd")
        assert r.status_code == 422 and "segmentation_model" in detail(r)
    assert nothing_opened == []


# -- finding 7: accepted garbage ---------------------------------------------------------
def _jpeg_frame(ds: Dataset) -> dict[str, bytes]:
    fs = ds.load_frame(ds.frames[0])
    return {n: encode_image(im, ".jpg") for n, im in fs.images.items()}


def _corrupted(data: bytes) -> bytes:
    """The first single bit flip in the scan data that libjpeg-turbo itself notices."""
    import simplejpeg

    sos = data.index(b"\xff\xda")
    for pos in range(sos + 20, len(data) - 2):
        for bit in range(8):
            d = bytearray(data)
            d[pos] ^= 1 << bit
            try:
                simplejpeg.decode_jpeg(bytes(d), strict=True)
            except ValueError:
                return bytes(d)
    raise AssertionError("no detectable bit flip")


@pytest.mark.parametrize("kind", ["truncated", "bitflip", "garbage-scan"])
def test_corrupt_jpeg_is_422(scene: Dataset, kind: str) -> None:
    jpgs = _jpeg_frame(scene)
    name = scene.calibration.names[1]
    data = jpgs[name]
    sos = data.index(b"\xff\xda")
    if kind == "truncated":
        bad = data[: (sos + len(data)) // 2]
    elif kind == "bitflip":
        bad = _corrupted(data)
    else:
        rng = np.random.default_rng(0)
        bad = data[:sos + 40] + rng.integers(0, 256, len(data) - sos - 42, np.uint8).tobytes() \
            + b"\xff\xd9"
    jpgs[name] = bad
    with client() as c:
        files = [cal_part(cal_dict(scene))]
        files += [(n, (f"{n}.jpg", b, "image/jpeg")) for n, b in jpgs.items()]
        r = c.post("/detect", files=files, data={"depth": "cardboard"})
        assert r.status_code == 422, r.text
        assert repr(name) in detail(r) and "JPEG" in detail(r)
        jpgs[name] = data
        files = [cal_part(cal_dict(scene))]
        files += [(n, (f"{n}.jpg", b, "image/jpeg")) for n, b in jpgs.items()]
        assert c.post("/detect", files=files, data={"depth": "cardboard"}).status_code == 200


@pytest.mark.parametrize("kind", ["float32-tiff", "rgb16-png", "jpeg"])
@pytest.mark.parametrize("part", ["mask_", "depth_"])
def test_masks_and_depths_must_be_grey_integer_png(scene: Dataset, kind: str,
                                                   part: str) -> None:
    """NaN / -1e30 cannot arrive: masks and depths are one-channel 8/16-bit PNG only."""
    a = np.full((H, W), np.nan, np.float32)
    a[0, 0] = -1e30
    if kind == "float32-tiff":
        ok, buf = cv2.imencode(".tiff", a)
    elif kind == "rgb16-png":
        ok, buf = cv2.imencode(".png", np.ones((H, W, 3), np.uint16))
    else:
        ok, buf = cv2.imencode(".jpg", np.ones((H, W), np.uint8))
    assert ok
    with client() as c:
        files = [cal_part(cal_dict(scene)), *images(scene)]
        files += [(f"{part}{n}", ("x", buf.tobytes(), "image/png"))
                  for n in scene.calibration.names]
        seg = "given" if part == "mask_" else "background"
        dep = "oracle" if part == "depth_" else "cardboard"
        r = c.post("/detect", files=files, data={"segmenter": seg, "depth": dep})
        assert r.status_code == 422, r.text
        assert part in detail(r) and "PNG" in detail(r)


@pytest.mark.parametrize("edit,field", [
    (lambda d: d["cameras"][0]["K"][0].__setitem__(0, 1e308), "'K'"),
    (lambda d: d["cameras"][0]["K"][0].__setitem__(2, -1e9), "'K'"),
    (lambda d: d["cameras"][0]["t"].__setitem__(2, 1e12), "'t'"),
    (lambda d: d["cameras"][0].__setitem__("dist", [1e30, 0, 0, 0, 0]), "'dist'"),
    (lambda d: d["ground"].__setitem__("x_range", [0, 1e308]), "ground.x_range"),
    (lambda d: d["ground"].__setitem__("y_range", [-1e308, 1e308]), "ground.y_range"),
])
def test_absurd_calibration_values_are_422(scene: Dataset, edit, field: str) -> None:  # type: ignore[no-untyped-def]
    d = cal_dict(scene)
    edit(d)
    with client() as c:
        r = c.put("/scenes/x", json={"calibration": d})
        assert r.status_code == 422, r.text
        assert field in detail(r)
