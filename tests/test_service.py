"""The FastAPI service over HTTP (FastAPI's TestClient, lifespan run): every refusal the
issue lists, the happy paths on a tiny synthetic scene, the OpenAPI schema and the slim
service Dockerfile."""

from __future__ import annotations

import json
import re
import shlex
from pathlib import Path

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient

from dchm.datasets import Dataset
from dchm.imageio import decode_image, encode_image, shrink_image
from dchm.simulation import SceneConfig, write_scene
from service.core.config import Settings, find_shipped_model
from service.main import create_app
from service.runtime import Admission, build_detector, run_detector

REPO = Path(__file__).resolve().parents[1]
W, H = 240, 135  # W != H: a transposed size check cannot pass


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Dataset:
    root = tmp_path_factory.mktemp("svc") / "scene"
    write_scene(root, SceneConfig(cameras=4, people=4, frames=2, width=W, height=H, seed=0))
    return Dataset.open(root)


def make_client(**settings: object) -> TestClient:
    base: dict[str, object] = {"no_model": True}
    base.update(settings)
    return TestClient(create_app(Settings(**base)))


@pytest.fixture()
def client():
    with make_client() as c:
        yield c


def png(img: np.ndarray) -> bytes:
    return encode_image(img, ".png")


def png16(a: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", a.astype(np.uint16))
    assert ok
    return buf.tobytes()


def cal_json(ds: Dataset) -> bytes:
    return ds.calibration.to_json().encode()


def register(c: TestClient, ds: Dataset, scene_id: str = "site", *, backgrounds: bool = True,
             **fields: str):
    files = [("calibration", ("calibration.json", cal_json(ds), "application/json"))]
    if backgrounds:
        files += [(f"background_{n}", (f"{n}.png", png(img), "image/png"))
                  for n, img in ds.backgrounds().items()]
    return c.put(f"/scenes/{scene_id}", files=files, data=fields)


def frame_files(ds: Dataset, frame: int, *, masks: bool = False, depths: bool = False,
                skip: str | None = None) -> list[tuple[str, tuple[str, bytes, str]]]:
    fs = ds.load_frame(frame)
    files = [(n, (f"{n}.png", png(img), "image/png")) for n, img in fs.images.items()
             if n != skip]
    if masks:
        files += [(f"mask_{n}", ("m.png", png16(m), "image/png")) for n, m in fs.masks.items()]
    if depths:
        files += [(f"depth_{n}", ("d.png", png16(np.rint(d * 1000)), "image/png"))
                  for n, d in fs.depths.items()]
    return files


def detail(resp) -> str:
    d = resp.json()["detail"]
    return d if isinstance(d, str) else json.dumps(d)


# -- health, OpenAPI, scenes -------------------------------------------------------------
def test_health_without_model_says_depth_falls_back(client: TestClient) -> None:
    r = client.get("/health")
    assert r.status_code == 200
    h = r.json()
    assert h["status"] == "ok" and h["model"] is None
    assert h["depth_default"] == "cardboard" and "cardboard" in h["model_note"]
    assert h["segmenter_default"] == "background"
    assert h["scenes"] == 0
    assert h["queue"]["workers"] == 2 and h["queue"]["max_queue"] == 4
    assert h["queue"]["in_flight"] == 0
    # the shipped person-box model is loaded once in the lifespan and shared by all scenes
    from dchm.person_boxes import shared_person_boxes

    assert h["person_boxes"] == shared_person_boxes().name == "person-boxes"


def test_openapi_lists_every_route_with_schemas(client: TestClient) -> None:
    spec = client.get("/openapi.json").json()
    paths = spec["paths"]
    expected = {("/health", "get"), ("/scenes/{scene_id}", "put"), ("/scenes/{scene_id}", "get"),
                ("/scenes/{scene_id}", "delete"), ("/scenes", "get"), ("/detect", "post"),
                ("/ready", "get")}
    live = {("/scenes/{scene_id}/streams", m) for m in ("post", "get", "delete")}
    pages = {("/scenes/{scene_id}/events", "get"), ("/scenes/{scene_id}/view", "get"),
             ("/scenes/{scene_id}/streams/frames/{camera}.jpg", "get")}  # not JSON
    assert {(p, m) for p, ops in paths.items() for m in ops} == (
        expected | live | pages | {("/metrics", "get")})
    for p, m in live:
        ok = paths[p][m]["responses"]["201" if m == "post" else "200"]
        assert "$ref" in ok["content"]["application/json"]["schema"], (p, m)
    for p, m in expected:
        ok = paths[p][m]["responses"]["200"]["content"]["application/json"]["schema"]
        assert "$ref" in ok, (p, m)
    body = paths["/detect"]["post"]["requestBody"]["content"]["multipart/form-data"]["schema"]
    assert {"scene", "calibration"} <= set(body["properties"])
    assert body["additionalProperties"]["format"] == "binary"
    assert {"404", "413", "422", "503"} <= set(paths["/detect"]["post"]["responses"])
    put = paths["/scenes/{scene_id}"]["put"]["requestBody"]["content"]
    assert "calibration" in put["multipart/form-data"]["schema"]["required"]
    det = spec["components"]["schemas"]["DetectResponse"]["properties"]
    assert {"detections", "timings_ms", "scene"} <= set(det)


def test_put_and_get_scene(client: TestClient, scene: Dataset) -> None:
    r = register(client, scene, "site_A-1", segmenter="background", depth="cardboard")
    assert r.status_code == 201, r.text
    s = r.json()
    assert s["scene"] == "site_A-1" and s["background"] == "frames"
    assert [c["name"] for c in s["cameras"]] == scene.calibration.names
    assert all((c["width"], c["height"]) == (W, H) and c["has_background"] for c in s["cameras"])
    got = client.get("/scenes/site_A-1").json()
    assert got == s
    assert np.allclose(got["cameras"][1]["center"], scene.calibration.cameras[1].center, atol=1e-3)
    # Replacing: 200 and a new revision; no backgrounds -> online model.
    r2 = register(client, scene, "site_A-1", backgrounds=False)
    assert r2.status_code == 200 and r2.json()["revision"] > s["revision"]
    assert r2.json()["background"] == "online"
    assert client.get("/scenes").json() == {"scenes": ["site_A-1"]}
    assert client.get("/health").json()["scenes"] == 1
    assert client.delete("/scenes/site_A-1").status_code == 200
    assert client.get("/scenes/site_A-1").status_code == 404


def test_put_scene_json_body_and_config(client: TestClient, scene: Dataset) -> None:
    body = {"calibration": scene.calibration.to_dict(), "segmenter": "given",
            "depth": "oracle", "config": {"clustering": {"eps": 0.3}}}
    r = client.put("/scenes/j1", json=body)
    assert r.status_code == 201, r.text
    assert r.json()["config"] == {"clustering": {"eps": 0.3}}
    assert r.json()["background"] == "none"
    bad = dict(body, config={"clustering": {"epsilon": 0.3}})
    r = client.put("/scenes/j2", json=bad)
    assert r.status_code == 422 and "epsilon" in detail(r)
    assert client.get("/scenes/j2").status_code == 404


@pytest.mark.parametrize("scene_id", ["bad.id", "a" * 65, "sp ace"])
def test_bad_scene_id_is_422(client: TestClient, scene: Dataset, scene_id: str) -> None:
    r = register(client, scene, scene_id, backgrounds=False)
    assert r.status_code == 422
    assert client.get(f"/scenes/{scene_id}").status_code == 422


def test_bad_calibration_json_is_422(client: TestClient, scene: Dataset) -> None:
    r = client.put("/scenes/x", files=[("calibration", ("c.json", b"{not json", "text/plain"))])
    assert r.status_code == 422 and "not valid JSON" in detail(r)
    d = scene.calibration.to_dict()
    d["cameras"][2]["R"] = [[1, 0, 0], [0, 2, 0], [0, 0, 1]]
    r = client.put("/scenes/x", files=[("calibration", ("c.json", json.dumps(d).encode(),
                                                        "application/json"))])
    assert r.status_code == 422
    assert "'C3'" in detail(r) and "'R'" in detail(r)
    r = client.put("/scenes/x", data={"segmenter": "background"})
    assert r.status_code == 422 and "calibration" in detail(r)
    # Ad-hoc calibration on /detect too.
    r = client.post("/detect", files=[("calibration", ("c.json", b"[1, 2]", "application/json")),
                                      *frame_files(scene, 0)])
    assert r.status_code == 422 and "calibration" in detail(r)


def test_scene_refusals(client: TestClient, scene: Dataset) -> None:
    bgs = scene.backgrounds()
    files = [("calibration", ("c.json", cal_json(scene), "application/json")),
             ("background_C1", ("C1.png", png(bgs["C1"]), "image/png"))]
    r = client.put("/scenes/x", files=files)
    assert r.status_code == 422 and "background_C2" in detail(r)
    r = client.put("/scenes/x", files=files[:1], data={"depth": "onnx"})
    assert r.status_code == 422 and "no ONNX depth model" in detail(r)
    r = client.put("/scenes/x", files=files[:1], data={"segmenter": "magic"})
    assert r.status_code == 422 and "magic" in detail(r)


# -- /detect refusals ----------------------------------------------------------------------
def test_unknown_scene_is_404(client: TestClient, scene: Dataset) -> None:
    r = client.post("/detect", data={"scene": "nowhere"}, files=frame_files(scene, 0))
    assert r.status_code == 404 and "nowhere" in detail(r)


def test_missing_camera_is_422(client: TestClient, scene: Dataset) -> None:
    register(client, scene)
    r = client.post("/detect", data={"scene": "site"}, files=frame_files(scene, 0, skip="C3"))
    assert r.status_code == 422
    assert "missing camera parts ['C3']" in detail(r)


def test_extra_camera_is_422(client: TestClient, scene: Dataset) -> None:
    register(client, scene)
    files = frame_files(scene, 0) + [("C9", ("C9.png", png(np.zeros((H, W, 3), np.uint8)),
                                             "image/png"))]
    r = client.post("/detect", data={"scene": "site"}, files=files)
    assert r.status_code == 422 and "'C9'" in detail(r) and "C1" in detail(r)


def test_undecodable_image_is_422(client: TestClient, scene: Dataset) -> None:
    register(client, scene)
    files = [f if f[0] != "C2" else ("C2", ("C2.png", b"this is no PNG", "image/png"))
             for f in frame_files(scene, 0)]
    r = client.post("/detect", data={"scene": "site"}, files=files)
    assert r.status_code == 422
    assert "'C2'" in detail(r) and "not a PNG or JPEG" in detail(r)


def test_image_size_mismatch_is_422(client: TestClient, scene: Dataset) -> None:
    register(client, scene)
    small = png(np.zeros((W, H, 3), np.uint8))  # transposed: H x W swapped
    files = [f if f[0] != "C4" else ("C4", ("C4.png", small, "image/png"))
             for f in frame_files(scene, 0)]
    r = client.post("/detect", data={"scene": "site"}, files=files)
    assert r.status_code == 422
    assert f"is {H}x{W}" in detail(r) and f"calibrated for {W}x{H}" in detail(r)


def test_given_segmenter_needs_masks(client: TestClient, scene: Dataset) -> None:
    register(client, scene, "g", backgrounds=False, segmenter="given", depth="cardboard")
    r = client.post("/detect", data={"scene": "g"}, files=frame_files(scene, 0))
    assert r.status_code == 422 and "mask_C1" in detail(r)
    r = client.post("/detect", data={"scene": "g", "method": "footpoint"},
                    files=frame_files(scene, 0, masks=True))
    assert r.status_code == 422 and "method" in detail(r)


def test_scene_and_calibration_together_or_neither(client: TestClient, scene: Dataset) -> None:
    register(client, scene)
    files = [("calibration", ("c.json", cal_json(scene), "application/json")),
             *frame_files(scene, 0)]
    r = client.post("/detect", data={"scene": "site"}, files=files)
    assert r.status_code == 422 and "not both" in detail(r)
    r = client.post("/detect", files=frame_files(scene, 0))
    assert r.status_code == 422 and "scene" in detail(r)


def test_not_multipart_is_415(client: TestClient) -> None:
    r = client.post("/detect", content=b"{}", headers={"content-type": "application/json"})
    assert r.status_code == 415


def test_oversized_request_is_413(scene: Dataset) -> None:
    limit = 50_000
    with make_client(max_request_bytes=limit) as c:
        files = [("big", ("big.bin", b"\0" * (limit + 1), "application/octet-stream"))]
        r = c.post("/detect", data={"scene": "x"}, files=files)
        assert r.status_code == 413 and str(limit) in detail(r)

        # No Content-Length (chunked): counted while streaming.
        def chunks():
            for _ in range(8):
                yield b"x" * 10_000

        r = c.post("/detect", content=chunks(),
                   headers={"content-type": "multipart/form-data; boundary=zzz"})
        assert r.status_code == 413 and str(limit) in detail(r)
        assert c.get("/health").json()["queue"]["in_flight"] == 0
        # A small request still goes through the same app.
        assert c.post("/detect", data={"scene": "x"}).status_code == 404


def test_busy_is_503_with_retry_after(scene: Dataset) -> None:
    with make_client(workers=1, max_queue=0, retry_after_s=3) as c:
        register(c, scene)
        adm = c.app.state.runtime.admission
        assert adm.try_enter()  # hold the only slot, as a running detection would
        try:
            r = c.post("/detect", data={"scene": "site"}, files=frame_files(scene, 0))
            assert r.status_code == 503
            assert r.headers["retry-after"] == "3"
            assert "busy" in detail(r)
            assert c.get("/health").json()["queue"]["refused"] == 1
        finally:
            adm.leave()
        r = c.post("/detect", data={"scene": "site"}, files=frame_files(scene, 0))
        assert r.status_code == 200, r.text


def test_admission_bounds() -> None:
    a = Admission(workers=2, max_queue=1)
    assert [a.try_enter() for _ in range(4)] == [True, True, True, False]
    a.leave()
    assert a.try_enter() and not a.try_enter()
    assert a.snapshot()["refused"] == 2
    with pytest.raises(ValueError):
        Admission(workers=0, max_queue=1)


# -- /detect happy paths -------------------------------------------------------------------
def _matches(gt: np.ndarray, pred: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    d = np.linalg.norm(gt[:, None, :] - pred[None, :, :], axis=2)
    return d.min(axis=1), d.min(axis=0)


def test_detect_given_masks_oracle_depth_finds_the_people(client: TestClient,
                                                            scene: Dataset) -> None:
    r = register(client, scene, "gt", backgrounds=False, segmenter="given", depth="oracle")
    assert r.status_code == 201, r.text
    for frame in scene.frames:
        r = client.post("/detect", data={"scene": "gt"},
                        files=frame_files(scene, frame, masks=True, depths=True))
        assert r.status_code == 200, r.text
        body = r.json()
        assert body["scene"] == "gt" and body["cameras"] == scene.calibration.names
        assert body["segmenter"] == "given" and body["depth"] == "oracle"
        pred = np.array([[d["x"], d["y"]] for d in body["detections"]])
        gt = scene.ground_truth(frame).positions
        assert len(pred) == len(gt) == 4
        gt_err, pred_err = _matches(gt, pred)
        assert gt_err.max() < 0.5 and pred_err.max() < 0.5
        assert all(set(d["views"]) <= set(scene.calibration.names) and d["views"]
                   for d in body["detections"])
        t = body["timings_ms"]
        for stage in ("parse", "queue", "decode", "segment", "depth", "match", "cluster",
                      "total"):
            assert t[stage] >= 0.0, stage
        assert t["total"] >= t["decode"] + t["detector_total"] - 1e-6


def test_detect_adhoc_calibration_equals_scene(client: TestClient, scene: Dataset) -> None:
    register(client, scene, "gt2", backgrounds=False, segmenter="given", depth="oracle")
    files = frame_files(scene, 1, masks=True, depths=True)
    a = client.post("/detect", data={"scene": "gt2"}, files=files).json()
    adhoc = [("calibration", ("c.json", cal_json(scene), "application/json")), *files]
    b = client.post("/detect", data={"segmenter": "given", "depth": "oracle"}, files=adhoc)
    assert b.status_code == 200, b.text
    assert b.json()["scene"] is None
    assert b.json()["detections"] == a["detections"]


def test_detect_background_cardboard_matches_in_process_detector(client: TestClient,
                                                                  scene: Dataset) -> None:
    """Over HTTP the service gives exactly what the in-process detector gives (lossless
    PNG parts), and it finds people near the truth."""
    register(client, scene, "bg", segmenter="background", depth="cardboard")
    det = build_detector(scene.calibration, segmenter="background", depth="cardboard",
                         method="dchm", backgrounds=scene.backgrounds(), config={}, model=None)
    found = 0
    for frame in scene.frames:
        r = client.post("/detect", data={"scene": "bg"}, files=frame_files(scene, frame))
        assert r.status_code == 200, r.text
        got = [(d["x"], d["y"], d["confidence"]) for d in r.json()["detections"]]
        local = run_detector(det, scene.load_frame(frame).images, None, None)
        want = [(d.x, d.y, d.confidence) for d in local.detections]
        assert np.allclose(np.array(got).reshape(-1, 3), np.array(want).reshape(-1, 3))
        if got:
            gt_err, _ = _matches(scene.ground_truth(frame).positions,
                                 np.array([g[:2] for g in got]))
            found += int((gt_err < 0.5).sum())
    assert found >= 1


# -- settings and the Dockerfile -----------------------------------------------------------
def test_shipped_model_needs_a_card(tmp_path: Path) -> None:
    assert find_shipped_model(tmp_path) is None
    (tmp_path / "a.onnx").write_bytes(b"x")
    assert find_shipped_model(tmp_path) is None  # no card beside it
    (tmp_path / "b.onnx").write_bytes(b"x")
    (tmp_path / "b.json").write_text(json.dumps({"name": "b"}))
    assert find_shipped_model(tmp_path) == tmp_path / "b.onnx"
    assert Settings(no_model=True).resolved_model_path() is None
    assert Settings(model_path=tmp_path / "b.onnx").resolved_model_path() == tmp_path / "b.onnx"


def test_env_settings(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("DCHM_WORKERS", "2")
    monkeypatch.setenv("DCHM_MAX_QUEUE", "0")
    s = Settings()
    assert (s.workers, s.max_queue) == (2, 0)
    monkeypatch.setenv("DCHM_WORKERS", "0")
    with pytest.raises(ValueError):
        Settings()


def _dockerfile_instructions(path: Path) -> list[tuple[str, str]]:
    text = re.sub(r"\\\n", " ", path.read_text())
    out = []
    for line in text.splitlines():
        s = line.strip()
        if s and not s.startswith("#"):
            op, _, rest = s.partition(" ")
            out.append((op.upper(), rest.strip()))
    return out


def test_service_dockerfile_is_slim_and_copies_existing_files() -> None:
    ins = _dockerfile_instructions(REPO / "docker" / "service.Dockerfile")
    assert ins[0] == ("FROM", "python:3.11-slim")
    runs = " ".join(rest for op, rest in ins if op == "RUN").lower()
    assert "torch" not in runs and "training" not in runs
    assert ".[service]" in runs
    copies = [shlex.split(rest) for op, rest in ins if op == "COPY"]
    assert copies
    for args in copies:
        for src in args[:-1]:
            assert (REPO / src).exists(), f"COPY source {src} missing"
        assert not any(a.startswith("training") for a in args[:-1])
    assert any(op == "HEALTHCHECK" and "/health" in rest for op, rest in ins)
    cmd = [rest for op, rest in ins if op == "CMD"][-1]
    assert json.loads(cmd)[:2] == ["dchm", "serve"] and "0.0.0.0" in cmd


# -- decoding at reduced scale ----------------------------------------------------------------
def test_image_header_size_png_and_jpeg() -> None:
    from dchm.imageio import image_info

    def image_header_size(data: bytes) -> tuple[int, int] | None:
        info = image_info(data)
        return None if info is None else (info.width, info.height)

    img = np.random.default_rng(0).integers(0, 255, (37, 91, 3), np.uint8)  # H != W
    assert image_header_size(encode_image(img, ".png")) == (91, 37)
    assert image_header_size(encode_image(img, ".jpg")) == (91, 37)
    assert image_header_size(b"GIF89a....") is None


def test_decode_factors_follow_the_processing_resolution() -> None:
    from dchm.calibration import Calibration, Camera, GroundArea
    from dchm.config import DetectorConfig
    from service.runtime import decode_factors

    def cam(name: str, w: int, h: int) -> Camera:
        K = [[0.8 * w, 0, w / 2], [0, 0.7 * w, h / 2], [0, 0, 1]]
        return Camera(name, w, h, K, None, np.eye(3), [0.0, 0.0, 5.0])

    cal = Calibration((cam("A", 1920, 1080), cam("B", 240, 135), cam("C", 1280, 720)),
                      GroundArea((0, 1), (0, 1)))
    assert decode_factors(cal, DetectorConfig()) == {"A": 2, "B": 1, "C": 2}
    small = DetectorConfig.from_dict({"fusion": {"max_side": 320},
                                      "matching": {"render_max_side": 160}})
    assert decode_factors(cal, small) == {"A": 4, "B": 1, "C": 4}


def test_reduced_decode_gives_the_full_size_answer(client: TestClient,
                                                   tmp_path: Path) -> None:
    root = tmp_path / "s320"
    write_scene(root, SceneConfig(cameras=3, people=3, frames=1, width=320, height=180, seed=2))
    ds = Dataset.open(root)
    config = {"fusion": {"max_side": 160}, "matching": {"render_max_side": 80}}
    r = register(client, ds, "red", backgrounds=False, segmenter="given", depth="oracle",
                 config=json.dumps(config))
    assert r.status_code == 201, r.text
    prepared = client.app.state.runtime.detector_for(client.app.state.runtime.store.get("red"))
    assert prepared.factors == {"C1": 2, "C2": 2, "C3": 2}
    assert prepared.detector.calibration.cameras[0].shape == (90, 160)
    r = client.post("/detect", data={"scene": "red"},
                    files=frame_files(ds, 0, masks=True, depths=True))
    assert r.status_code == 200, r.text
    got = np.array([[d["x"], d["y"]] for d in r.json()["detections"]]).reshape(-1, 2)
    det = build_detector(ds.calibration, segmenter="given", depth="oracle", method="dchm",
                         backgrounds=None, config=config, model=None)
    fs = ds.load_frame(0)
    want = np.array([[d.x, d.y] for d in
                     run_detector(det, fs.images, fs.masks, fs.depths).detections])
    assert got.shape == want.shape and len(got) >= 1
    assert np.allclose(got, want, atol=1e-6)


def test_a_reduced_decode_and_a_full_one_reach_the_same_processing_pixels() -> None:
    # a 1920 x 1080 view processed at 640 x 360: the service decodes its JPEG at 1/2, a
    # background registered as a full-size array is shrunk from 1920; both must meet
    rng = np.random.default_rng(4)
    base = cv2.resize(rng.integers(0, 256, (68, 120, 3), dtype=np.uint8), (1920, 1080),
                      interpolation=cv2.INTER_CUBIC)
    data = encode_image(base, ".jpg", quality=92)
    full = decode_image(data, "v", size=(1920, 1080))
    half = decode_image(data, "v", size=(1920, 1080), factor=2)
    assert half.shape == (540, 960, 3)
    a = shrink_image(full, 640, 360).astype(np.float32)
    b = shrink_image(half, 640, 360).astype(np.float32)
    d = np.abs(a - b)
    assert d.mean() < 0.8 and np.percentile(d, 99) <= 3
    # one INTER_AREA step from each size is what differed before: about twice as far here
    # (6 x on a MultiviewX view)
    direct = cv2.resize(full, (640, 360), interpolation=cv2.INTER_AREA).astype(np.float32)
    assert np.abs(direct - b).mean() > 1.6 * d.mean()
    assert shrink_image(half, 960, 540) is half  # already there: no copy, no change


# -- an ONNX depth model loaded once at start-up --------------------------------------------
def _tiny_depth_model(folder: Path) -> Path:
    """A 'relative' ONNX depth net that answers 1 everywhere, plus its card."""
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper

    h, w = 36, 64
    nodes = [
        helper.make_node("ReduceMean", ["input"], ["m"], axes=[1], keepdims=1),
        helper.make_node("Mul", ["m", "zero"], ["z"]),
        helper.make_node("Add", ["z", "one"], ["depth"]),
    ]
    graph = helper.make_graph(
        nodes, "tiny-depth",
        [helper.make_tensor_value_info("input", TensorProto.FLOAT, [1, 3, h, w])],
        [helper.make_tensor_value_info("depth", TensorProto.FLOAT, [1, 1, h, w])],
        initializer=[helper.make_tensor("zero", TensorProto.FLOAT, [], [0.0]),
                     helper.make_tensor("one", TensorProto.FLOAT, [], [1.0])])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    model.ir_version = 8
    path = folder / "tiny-depth.onnx"
    onnx.save(model, str(path))
    card = {"name": "tiny-depth", "format_version": 1, "input_size": [h, w],
            "mean": [0.5, 0.5, 0.5], "std": [0.25, 0.25, 0.25], "extra_channels": [],
            "depth_scale": 1.0, "output": "relative", "architecture": "constant",
            "parameters": 0, "training": {}, "metrics": {}}
    path.with_suffix(".json").write_text(json.dumps(card))
    return path


def test_onnx_depth_model_is_loaded_once_and_used(tmp_path: Path, scene: Dataset) -> None:
    path = _tiny_depth_model(tmp_path)
    with TestClient(create_app(Settings(model_path=path))) as c:
        runtime = c.app.state.runtime
        h = c.get("/health").json()
        assert h["model"]["name"] == "tiny-depth" and h["model"]["path"] == str(path)
        assert h["model"]["card"]["output"] == "relative" and h["model_note"] is None
        assert h["depth_default"] == "onnx"
        r = register(c, scene, "m", backgrounds=False, segmenter="given")
        assert r.status_code == 201 and r.json()["depth"] == "onnx"
        r = c.post("/detect", data={"scene": "m"}, files=frame_files(scene, 0, masks=True))
        assert r.status_code == 200, r.text
        assert r.json()["model"] == "tiny-depth" and r.json()["depth"] == "onnx"
        # The scene's detector uses the session loaded at start-up, not a new one.
        assert runtime.detector_for(runtime.store.get("m")).detector.depth is runtime.model.provider


def test_missing_explicit_model_fails_start_up(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="nowhere.onnx"):
        with TestClient(create_app(Settings(model_path=tmp_path / "nowhere.onnx"))):
            pass


def test_event_loop_stays_free_while_a_detection_runs(scene: Dataset) -> None:
    """A detection runs in a worker thread: /health answers meanwhile and counts it."""
    import threading

    from service.runtime import Runtime

    started, release = threading.Event(), threading.Event()

    class Blocking:
        def __init__(self, inner) -> None:  # type: ignore[no-untyped-def]
            self.inner = inner

        def detect(self, images, masks=None, depths=None):  # type: ignore[no-untyped-def]
            started.set()
            release.wait(30)
            return self.inner.detect(images, masks=masks, depths=depths)

    def factory(*a, **k):  # type: ignore[no-untyped-def]
        return Blocking(build_detector(*a, **k))

    settings = Settings(no_model=True, workers=1, max_queue=1)
    runtime = Runtime(settings, detector_factory=factory)
    with TestClient(create_app(settings, runtime=runtime)) as c:
        register(c, scene, "b", backgrounds=False, segmenter="given", depth="oracle")
        files = frame_files(scene, 0, masks=True, depths=True)
        result: dict[str, int] = {}
        t = threading.Thread(target=lambda: result.update(
            code=c.post("/detect", data={"scene": "b"}, files=files).status_code))
        t.start()
        try:
            assert started.wait(30)
            q = c.get("/health").json()["queue"]
            assert (q["in_flight"], q["running"]) == (1, 1)
        finally:
            release.set()
            t.join(30)
        assert result["code"] == 200
        # served: admitted work, the registration included
        assert c.get("/health").json()["queue"]["served"] == 2


def test_serve_arguments_map_to_settings() -> None:
    from dchm.cli import build_parser
    from service.commands.serve import settings_from_args

    args = build_parser().parse_args(["serve", "--port", "0", "--workers", "2", "--max-queue",
                                      "0", "--max-request-mb", "1.5", "--no-model"])
    s = settings_from_args(args)
    assert (s.port, s.workers, s.max_queue, s.no_model) == (0, 2, 0, True)
    assert s.max_request_bytes == int(1.5 * 1024 * 1024)


def test_two_workers_run_two_detections_at_once(scene: Dataset) -> None:
    """With workers=2 both detections must be inside ``detect`` together (a barrier of 2
    that a single worker could never pass), and a third waits in the queue."""
    import threading

    from service.runtime import Runtime

    barrier = threading.Barrier(2, timeout=30)

    class Meeting:
        def __init__(self, inner) -> None:  # type: ignore[no-untyped-def]
            self.inner = inner

        def detect(self, images, masks=None, depths=None):  # type: ignore[no-untyped-def]
            barrier.wait()
            return self.inner.detect(images, masks=masks, depths=depths)

    def factory(*a, **k):  # type: ignore[no-untyped-def]
        return Meeting(build_detector(*a, **k))

    settings = Settings(no_model=True, workers=2, max_queue=0)
    with TestClient(create_app(settings, runtime=Runtime(settings,
                                                          detector_factory=factory))) as c:
        register(c, scene, "p", backgrounds=False, segmenter="given", depth="oracle")
        files = frame_files(scene, 0, masks=True, depths=True)
        codes: list[int] = []
        threads = [threading.Thread(target=lambda: codes.append(
            c.post("/detect", data={"scene": "p"}, files=files).status_code))
            for _ in range(2)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(60)
        assert codes == [200, 200]
        assert c.get("/health").json()["queue"]["served"] == 3  # + the registration
