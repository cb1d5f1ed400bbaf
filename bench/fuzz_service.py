"""Fuzz bench: malformed requests of every kind issues 11 and 22 list, against a real
``dchm serve``.

Starts the service in a subprocess (127.0.0.1, a free port, no model; body time-out 2 s,
request-head time-out 2 s, no camera host allowed, memory-only registry), and two loopback
listeners that record every connection (a "camera" and a redirect to it). Registers small
synthetic scenes, records the answer to one valid ``POST /detect``, then sends
``--requests`` malformed requests (default 1,200), cycling through the kinds below with
seeded random variations. Passes when every answer is a 4xx, none is a 5xx or a client
time-out, the loopback listeners saw no connection, the server's peak memory (VmHWM)
stays under ``--mem-cap-mb``, and the valid request gets the same detections afterwards.
Prints a table of kinds and statuses.

    python bench/fuzz_service.py [--requests 1200] [--mem-cap-mb 512] [--seed 11]

Kinds (issue 11): deep JSON, huge / long / non-finite number literals, wrong JSON types,
decompression bomb headers (PNG, JPEG, 16-bit mask), corrupt JPEG (truncated, bit flip,
garbage scan), float / RGB / JPEG masks, too many cameras or labels, config fields naming
files, model names outside the folder, absurd calibration values, missing / extra / text
parts, bad content types, broken multipart, bad scene ids, oversized Content-Length, slow
bodies. Issue 22: camera URLs aimed at the loopback listener, the service itself, the
metadata address, decimal / hex / IPv6-mapped forms, redirects, HLS, other schemes,
user-info; CR / LF in URLs and paths; stream option bombs (buffer, min_cameras, time
settings, infinity); name bombs (long camera names, scene ids, JSON bodies); events of
unknown scenes; bodies trickling from one client (429 past the per-client cap, 408 at the
body time-out) while another address is served; request heads that never end (closed).
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import socket
import struct
import subprocess
import sys
import tempfile
import time
import zlib
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

W, H = 160, 90


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _vmhwm_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def png_claiming(width: int, height: int, bit_depth: int = 8, colour: int = 2) -> bytes:
    def chunk(kind: bytes, data: bytes) -> bytes:
        return (struct.pack(">I", len(data)) + kind + data
                + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF))
    ihdr = struct.pack(">IIBBBBB", width, height, bit_depth, colour, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr)
            + chunk(b"IDAT", zlib.compress(b"\x00" * 4096)) + chunk(b"IEND", b""))


class Cases:
    """Malformed requests, as ``(kind, method, path, kwargs for httpx)``."""

    def __init__(self, ds, rng: np.random.Generator) -> None:  # type: ignore[no-untyped-def]
        import cv2

        from dchm.imageio import encode_image

        self.rng = rng
        self.cal = ds.calibration.to_dict()
        self.names = ds.calibration.names
        fs = ds.load_frame(ds.frames[0])
        self.png = {n: encode_image(im, ".png") for n, im in fs.images.items()}
        self.jpg = {n: encode_image(im, ".jpg") for n, im in fs.images.items()}
        self.mask = {n: cv2.imencode(".png", m.astype(np.uint16))[1].tobytes()
                     for n, m in fs.masks.items()}
        self.jpeg_tiny = encode_image(np.zeros((8, 8, 3), np.uint8), ".jpg")

    # helpers
    def cal_part(self, text: str | bytes):  # type: ignore[no-untyped-def]
        return ("calibration", ("c.json", text if isinstance(text, bytes) else text.encode(),
                                "application/json"))

    def views(self, kind: str = "png"):  # type: ignore[no-untyped-def]
        src = self.png if kind == "png" else self.jpg
        return [(n, (f"{n}.{kind}", b, f"image/{kind}")) for n, b in src.items()]

    def detect(self, files, data=None):  # type: ignore[no-untyped-def]
        return ("POST", "/detect", {"files": files, "data": data or {}})

    def put_json(self, body: str):  # type: ignore[no-untyped-def]
        return ("PUT", f"/scenes/f{self.rng.integers(1000)}",
                {"content": body.encode(), "headers": {"content-type": "application/json"}})

    # kinds
    def deep_json(self):  # type: ignore[no-untyped-def]
        n = int(self.rng.choice([100, 1000, 5000, 100000]))
        deep = "[" * n + "]" * n if self.rng.random() < 0.5 else '{"a":' * n + "1" + "}" * n
        if self.rng.random() < 0.5:
            return self.detect([self.cal_part(deep), *self.views()])
        return self.put_json(f'{{"calibration": {deep}}}')

    def number_literal(self):  # type: ignore[no-untyped-def]
        lit = str(self.rng.choice(["1" + "0" * 309, "9" * 5000, "1e309", "-1e400", "NaN",
                                   "Infinity", "-Infinity", "1" * 30]))
        d = json.loads(json.dumps(self.cal))
        marker = 98765.25
        where = self.rng.integers(6)
        cam = d["cameras"][int(self.rng.integers(len(d["cameras"])))]
        if where == 0:
            cam["K"][0][0] = marker
        elif where == 1:
            cam["R"][1][2] = marker
        elif where == 2:
            cam["t"][0] = marker
        elif where == 3:
            cam["dist"] = [marker, 0, 0, 0, 0]
        elif where == 4:
            cam["width"] = marker
        else:
            d["ground"]["y_range"][1] = marker
        text = json.dumps(d).replace(str(marker), lit)
        if self.rng.random() < 0.5:
            return self.detect([self.cal_part(text), *self.views()])
        return self.put_json(f'{{"calibration": {text}}}')

    def wrong_types(self):  # type: ignore[no-untyped-def]
        body = str(self.rng.choice(['{"calibration": [1]}', '{"calibration": 5}', "5", "[]",
                                    "null", '"x"', '{"calibration": {"cameras": 5}}',
                                    '{"calibration": {"cameras": [1], "ground": []}}',
                                    '{"calibration": {}, "depth": 5}',
                                    '{"calibration": {}, "config": [1]}']))
        return self.put_json(body)

    def bomb(self):  # type: ignore[no-untyped-def]
        k = self.rng.integers(3)
        name = self.names[int(self.rng.integers(len(self.names)))]
        if k == 0:  # background claiming 8000x4500
            files = [self.cal_part(json.dumps(self.cal))]
            files += [(f"background_{n}", ("b.png", png_claiming(8000, 4500), "image/png"))
                      for n in self.names]
            return ("PUT", "/scenes/bomb", {"files": files, "data": {"depth": "cardboard"}})
        if k == 1:  # 16-bit mask claiming 16384^2
            files = [self.cal_part(json.dumps(self.cal)), *self.views(),
                     (f"mask_{name}", ("m.png", png_claiming(16384, 16384, 16, 0),
                                       "image/png"))]
            return self.detect(files, {"depth": "cardboard"})
        d = json.loads(json.dumps(self.cal))  # JPEG claiming 60000^2 with a matching calibration
        d["cameras"][0]["width"] = d["cameras"][0]["height"] = 60000
        i = self.jpeg_tiny.index(b"\xff\xc0")
        jpg = self.jpeg_tiny[:i + 5] + struct.pack(">HH", 60000, 60000) + self.jpeg_tiny[i + 9:]
        return self.detect([self.cal_part(json.dumps(d)),
                            (d["cameras"][0]["name"], ("a.jpg", jpg, "image/jpeg"))])

    def corrupt_jpeg(self):  # type: ignore[no-untyped-def]
        import simplejpeg

        name = self.names[int(self.rng.integers(len(self.names)))]
        data = self.jpg[name]
        sos = data.index(b"\xff\xda")
        k = self.rng.integers(3)
        if k == 0:
            bad = data[: int(self.rng.integers(sos + 4, len(data) - 2))]
        elif k == 1:
            while True:  # a bit flip the decoder notices (some flips are undetectable)
                d = bytearray(data)
                d[int(self.rng.integers(sos + 20, len(d) - 2))] ^= 1 << int(self.rng.integers(8))
                try:
                    simplejpeg.decode_jpeg(bytes(d), strict=True)
                except ValueError:
                    bad = bytes(d)
                    break
        else:
            bad = (data[:sos + 40] + self.rng.integers(0, 256, len(data) - sos - 42,
                                                       np.uint8).tobytes() + b"\xff\xd9")
        files = [self.cal_part(json.dumps(self.cal))]
        files += [(n, (f"{n}.jpg", bad if n == name else b, "image/jpeg"))
                  for n, b in self.jpg.items()]
        return self.detect(files, {"depth": "cardboard"})

    def bad_masks(self):  # type: ignore[no-untyped-def]
        import cv2

        a = np.full((H, W), np.nan, np.float32)
        a[0, 0] = -1e30
        k = self.rng.integers(3)
        buf = (cv2.imencode(".tiff", a)[1] if k == 0 else
               cv2.imencode(".png", np.ones((H, W, 3), np.uint16))[1] if k == 1 else
               cv2.imencode(".jpg", np.ones((H, W), np.uint8))[1]).tobytes()
        part = "mask_" if self.rng.random() < 0.5 else "depth_"
        files = [self.cal_part(json.dumps(self.cal)), *self.views()]
        files += [(f"{part}{n}", ("x.png", buf, "image/png")) for n in self.names]
        seg, dep = ("given", "cardboard") if part == "mask_" else ("background", "oracle")
        return self.detect(files, {"segmenter": seg, "depth": dep})

    def too_many(self):  # type: ignore[no-untyped-def]
        if self.rng.random() < 0.5:
            d = json.loads(json.dumps(self.cal))
            d["cameras"] = [{**d["cameras"][0], "name": f"K{i}"}
                            for i in range(int(self.rng.integers(17, 1000)))]
            return self.detect([self.cal_part(json.dumps(d))])
        import cv2

        m = (np.arange(W * H) % 60000 + 1).reshape(H, W).astype(np.uint16)
        buf = cv2.imencode(".png", m)[1].tobytes()
        files = [self.cal_part(json.dumps(self.cal)), *self.views()]
        files += [(f"mask_{n}", ("m.png", buf, "image/png")) for n in self.names]
        return self.detect(files, {"segmenter": "given", "depth": "cardboard"})

    def paths(self):  # type: ignore[no-untyped-def]
        k = self.rng.integers(3)
        target = str(self.rng.choice(["/etc/passwd", "/etc/shadow", "../x", "../../models/a",
                                      "C:\\\\x", "x.onnx", "nope"]))
        if k == 0:
            cfg = {"segmentation": {"onnx_model": target}}
        elif k == 1:
            cfg = {"depth": {"model_path": target}}
        else:
            return ("PUT", "/scenes/p", {"files": [self.cal_part(json.dumps(self.cal))],
                                         "data": {"depth_model": target}})
        return ("PUT", "/scenes/p", {"files": [self.cal_part(json.dumps(self.cal))],
                                     "data": {"config": json.dumps(cfg)}})

    def absurd_values(self):  # type: ignore[no-untyped-def]
        d = json.loads(json.dumps(self.cal))
        k = self.rng.integers(4)
        if k == 0:
            d["cameras"][0]["K"][0][0] = 1e308
        elif k == 1:
            d["ground"]["x_range"] = [0, 1e308]
        elif k == 2:
            d["cameras"][0]["t"] = [0, 0, 1e15]
        else:
            d["cameras"][0]["R"] = [[2, 0, 0], [0, 1, 0], [0, 0, 1]]
        return self.put_json(json.dumps({"calibration": d}))

    def parts(self):  # type: ignore[no-untyped-def]
        k = self.rng.integers(4)
        views = self.views()
        cal = self.cal_part(json.dumps(self.cal))
        if k == 0:
            return self.detect([cal, *views[1:]])
        if k == 1:
            return self.detect([cal, *views, ("C99", ("x.png", self.png[self.names[0]],
                                                     "image/png"))])
        if k == 2:
            return self.detect([cal], {n: "text" for n in self.names})
        return self.detect(views, {"scene": "fz", "depth": "onnx"})

    def transport(self):  # type: ignore[no-untyped-def]
        k = self.rng.integers(5)
        if k == 0:
            return ("POST", "/detect", {"content": self.rng.bytes(512),
                                        "headers": {"content-type": "application/octet-stream"}})
        if k == 1:
            return ("POST", "/detect", {"content": b"--b\r\nbroken",
                                        "headers": {"content-type":
                                                    "multipart/form-data; boundary=b"}})
        if k == 2:
            sid = str(self.rng.choice(["bad id", "x" * 65, "a/b", "%00", "..", "é"]))
            return ("GET", f"/scenes/{sid}", {})
        if k == 3:
            return ("POST", "/detect", {"content": b"x" * 100, "headers": {
                "content-type": "multipart/form-data; boundary=zz"}})
        return ("PUT", "/scenes/t", {"content": b"a=1", "headers": {
            "content-type": "text/plain"}})

    # -- issue 22 ----------------------------------------------------------------------
    def stream(self, sources: dict[str, str], options: dict | None = None):  # type: ignore[no-untyped-def]
        body: dict = {"sources": sources}
        if options is not None:
            body["options"] = options
        return ("POST", "/scenes/st/streams", {"json": body})

    def ssrf(self):  # type: ignore[no-untyped-def]
        lp, sp = self.listen_port, self.service_port
        url = str(self.rng.choice([
            f"http://127.0.0.1:{lp}/cam", f"http://2130706433:{lp}/cam",
            f"http://0x7f000001:{lp}/cam", f"http://0177.0.0.1:{lp}/cam",
            f"http://[::1]:{lp}/cam", f"http://[::ffff:127.0.0.1]:{lp}/cam",
            f"http://localhost:{sp}/health", f"http://127.0.0.1:{sp}/scenes",
            f"http://127.0.0.1:{self.redirect_port}/cam", f"rtsp://127.0.0.1:{lp}/s",
            f"rtsps://127.0.0.1:{lp}/s", f"https://127.0.0.1:{lp}/live.m3u8",
            "http://169.254.169.254/latest/meta-data/", "http://metadata.google.internal/",
            "file:///etc/passwd", "gopher://127.0.0.1:25/", "ftp://127.0.0.1/x",
            f"http://user:pw@127.0.0.1:{lp}/", "concat:a.mkv|b.mkv", "/etc/passwd",
            "../../etc/passwd", "http://[::1", "http://:80/"]))
        cams = self.stream_names
        return self.stream({c: url for c in cams})

    def injection(self):  # type: ignore[no-untyped-def]
        k = self.rng.integers(3)
        if k == 0:
            tail = str(self.rng.choice(["\r\nX-Injected: 1", "%0d%0aX-Injected: 1", "%0A",
                                        "\x00", " OPTIONS", "\t", "\u00e9"]))
            return self.stream({c: f"rtsp://10.0.0.1/s{tail}" for c in self.stream_names})
        if k == 1:
            return ("GET", "/scenes/a%0A127.0.0.1%20%22GET%20/x%22%20200", {})
        return ("GET", "/scenes/%0D%0Aforged/events", {})

    def stream_bombs(self):  # type: ignore[no-untyped-def]
        opts = [{"buffer": 256, "min_cameras": 2}, {"min_cameras": 10**9}, {"buffer": 10**6},
                {"reconnect_s": 0.001}, {"stall_s": 1e308}, {"tolerance_s": -1},
                {"late_s": 1e9}, {"buffer": 0}, {"max_frame_sets": 0}, {"policy": "all"},
                {"tracker": {"gate_m": "x"}}, {"sync": "never"}]
        o = opts[int(self.rng.integers(len(opts)))]
        if self.rng.random() < 0.2:  # Infinity as JSON text
            body = ('{"sources": {' + ", ".join(f'"{c}": "http://10.0.0.1/v"'
                                                for c in self.stream_names)
                    + '}, "options": {"stall_s": Infinity}}')
            return ("POST", "/scenes/st/streams", {"content": body.encode(), "headers": {
                "content-type": "application/json"}})
        return self.stream({c: "http://10.0.0.1/v" for c in self.stream_names}, o)

    def name_bombs(self):  # type: ignore[no-untyped-def]
        k = self.rng.integers(4)
        d = json.loads(json.dumps(self.cal))
        if k == 0:
            d["cameras"][0]["name"] = "C" * int(self.rng.choice([65, 4096, 900_000]))
            return self.put_json(json.dumps({"calibration": d}))
        if k == 1:
            d["meta"] = {"pad": "x" * 1_200_000}
            return self.put_json(json.dumps({"calibration": d}))
        if k == 2:
            return ("PUT", "/scenes/" + "s" * int(self.rng.choice([65, 5000])),
                    {"json": {"calibration": d}})
        return self.stream({"C" * 100_000: "http://10.0.0.1/v"})

    def events(self):  # type: ignore[no-untyped-def]
        sid = f"never{self.rng.integers(10**6)}"
        return ("GET", f"/scenes/{sid}/events?timeout=1", {})

    KINDS = ("deep_json", "number_literal", "wrong_types", "bomb", "corrupt_jpeg",
             "bad_masks", "too_many", "paths", "absurd_values", "parts", "transport",
             "ssrf", "injection", "stream_bombs", "name_bombs", "events")


def raw_requests(port: int, n: int, timeout: float, length: int) -> list[int]:
    """``n`` connections that send headers (``Content-Length: length``) and never the body:
    the statuses they get (408 after the body time-out, 413 at once when over the limit)."""
    socks = []
    for _ in range(n):
        s = socket.create_connection(("127.0.0.1", port), timeout=timeout)
        s.sendall(b"POST /detect HTTP/1.1\r\nHost: x\r\nContent-Type: multipart/form-data; "
                  b"boundary=b\r\nContent-Length: " + str(length).encode() + b"\r\n\r\n")
        socks.append(s)
    out = []
    for s in socks:
        try:
            head = s.recv(64)
            out.append(int(head.split()[1]) if head.startswith(b"HTTP/") else -1)
        except (OSError, ValueError, IndexError):
            out.append(-1)
        finally:
            s.close()
    return out


def _status(sock: socket.socket) -> int:
    try:
        head = sock.recv(64)
        return int(head.split()[1]) if head.startswith(b"HTTP/") else -1
    except (OSError, ValueError, IndexError):
        return -1


def trickle(port: int, n: int, seconds: float, during=None) -> list[int]:  # type: ignore[no-untyped-def]
    """``n`` bodies from 127.0.0.1 trickling 10 bytes a second for ``seconds``: the statuses
    (429 at once past the per-client cap, 408 at the body time-out). ``during()`` runs
    while they hold their places (another client's request)."""
    socks = []
    for _ in range(n):
        s = socket.create_connection(("127.0.0.1", port), timeout=30)
        s.sendall(b"PUT /scenes/tr HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                  b"Content-Length: 100000\r\n\r\n{")
        socks.append(s)
    time.sleep(0.3)
    extra = during() if during is not None else None
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        for s in socks:
            try:
                s.sendall(b" ")
            except OSError:
                pass
        time.sleep(0.1)
    out = [_status(s) for s in socks]
    for s in socks:
        s.close()
    return out if extra is None else [*out, extra]


def open_heads(port: int, n: int, wait_s: float) -> list[str]:
    """``n`` connections that send part of a request head and never the rest: ``closed``
    when the server closes them within ``wait_s`` seconds, else ``open``."""
    socks = []
    for k in range(n):
        s = socket.create_connection(("127.0.0.1", port), timeout=wait_s)
        s.sendall([b"", b"GET /health HTTP/1.1\r\nHost: x\r\n", b"POST /det"][k % 3])
        socks.append(s)
    out = []
    for s in socks:
        try:
            out.append("closed" if s.recv(64) == b"" else "answered")
        except OSError:
            out.append("open")
        finally:
            s.close()
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--requests", type=int, default=1200)
    ap.add_argument("--mem-cap-mb", type=float, default=512.0,
                    help="peak server memory (VmHWM) allowed, MiB")
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--timeout", type=float, default=60.0, help="client time-out, seconds")
    args = ap.parse_args(argv)

    import httpx

    from dchm.datasets import Dataset
    from dchm.simulation import SceneConfig, write_scene
    from service.loopback import ConnectionRecorder

    rng = np.random.default_rng(args.seed)
    with tempfile.TemporaryDirectory() as tmp:
        write_scene(Path(tmp) / "site", SceneConfig(cameras=3, people=4, frames=1, width=W,
                                                    height=H, seed=5))
        ds = Dataset.open(Path(tmp) / "site")
        port = _free_port()
        camera = ConnectionRecorder()
        redirect = ConnectionRecorder(f"HTTP/1.0 302 Found\r\nLocation: http://127.0.0.1:{camera.port}"
                            "/cam\r\n\r\n".encode())
        env = {**os.environ, "PYTHONPATH": str(REPO), "DCHM_BODY_TIMEOUT_S": "2",
               "DCHM_ACCESS_LOG": "false", "DCHM_MAX_QUEUE": "16",
               "DCHM_HEADER_TIMEOUT_S": "2", "DCHM_STATE_DIR": ":memory:",
               "DCHM_STREAM_ALLOW": "", "DCHM_MAX_READING_PER_CLIENT": "8"}
        server = subprocess.Popen([sys.executable, "-m", "dchm.cli", "serve", "--no-model",
                                   "--port", str(port)], env=env, cwd=tmp,
                                  stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        url = f"http://127.0.0.1:{port}"
        try:
            from service.server import wait_healthy

            wait_healthy(url, 60)
            cases = Cases(ds, rng)
            cases.listen_port, cases.redirect_port = camera.port, redirect.port
            cases.service_port, cases.stream_names = port, list(cases.names)
            with httpx.Client(base_url=url, timeout=args.timeout) as c:
                r = c.put("/scenes/fz", files=[cases.cal_part(json.dumps(cases.cal))],
                          data={"depth": "cardboard", "segmenter": "given"})
                r.raise_for_status()
                r = c.put("/scenes/st", json={"calibration": cases.cal, "depth": "cardboard"})
                r.raise_for_status()  # a scene that may stream (segmenter background)

                def valid() -> list[dict]:
                    files = [*cases.views(), *[(f"mask_{n}", ("m.png", b, "image/png"))
                                               for n, b in cases.mask.items()]]
                    r = c.post("/detect", files=files, data={"scene": "fz"})
                    r.raise_for_status()
                    return r.json()["detections"]

                before = valid()
                mem0 = _vmhwm_mb(server.pid)
                table: dict[str, collections.Counter] = collections.defaultdict(
                    collections.Counter)
                bad: list[str] = []
                t0 = time.perf_counter()
                for i in range(args.requests):
                    kind = Cases.KINDS[i % len(Cases.KINDS)]
                    method, path, kw = getattr(cases, kind)()
                    try:
                        status = c.request(method, path, **kw).status_code
                    except httpx.TimeoutException:
                        status = -1
                    except Exception as exc:  # noqa: BLE001 - reported, never hidden
                        status = -2
                        bad.append(f"{kind}: {type(exc).__name__}: {exc}")
                    table[kind][status] += 1
                    if not 400 <= status < 500:
                        bad.append(f"{kind} #{i}: status {status}")
                slow = raw_requests(port, 8, args.timeout, 100_000)
                table["slow_body"].update(slow)
                bad += [f"slow_body: status {s}" for s in slow if s != 408]
                huge = raw_requests(port, 4, args.timeout, 10**12)
                table["huge_length"].update(huge)
                bad += [f"huge_length: status {s}" for s in huge if s != 413]

                def other_client() -> int:  # another address, while one client trickles
                    with httpx.Client(base_url=url, timeout=args.timeout,
                                      transport=httpx.HTTPTransport(
                                          local_address="127.0.0.2")) as o:
                        return o.put("/scenes/other", json={
                            "calibration": cases.cal, "depth": "cardboard"}).status_code

                got = trickle(port, 12, 2.5, during=other_client)
                served = got.pop()
                table["trickle"].update(got)
                bad += [f"trickle: status {s}" for s in got if s not in (408, 429)]
                if got.count(429) != 4:
                    bad.append(f"trickle: {got.count(429)} of 12 answered 429, expected 4 "
                               "(per-client cap 8)")
                table["other_client"][served] += 1
                if served not in (200, 201):
                    bad.append(f"other_client: status {served} while one client trickled")
                heads = open_heads(port, 6, 10.0)
                table["open_head"].update(heads)
                bad += [f"open_head: {h}" for h in heads if h != "closed"]
                elapsed = time.perf_counter() - t0
                after = valid()
                peak = _vmhwm_mb(server.pid)
        finally:
            camera.close()
            redirect.close()
            server.terminate()
            try:
                server.wait(10)
            except subprocess.TimeoutExpired:
                server.kill()
    total = sum(sum(v.values()) for k, v in table.items() if k not in ("open_head",
                                                                        "other_client"))
    print(f"{total} malformed requests in {elapsed:.1f} s (seed {args.seed})")
    print(f"{'kind':<16} statuses")
    for kind, counts in table.items():
        print(f"{kind:<16} " + ", ".join(f"{s}: {n}" for s, n in sorted(counts.items())))
    n5 = sum(n for v in table.values() for s, n in v.items() if isinstance(s, int) and s >= 500)
    nto = sum(v.get(-1, 0) for v in table.values())
    print(f"5xx: {n5}; time-outs: {nto}; other failures: {len(bad) - n5 - nto}")
    print(f"server peak memory (VmHWM): {peak:.0f} MiB (after set-up {mem0:.0f} MiB; "
          f"cap {args.mem_cap_mb:.0f} MiB)")
    reached = camera.connections + redirect.connections
    print(f"connections to the loopback listeners (no host allowed): {reached}")
    if reached:
        bad.append(f"ssrf: {reached} connections to hosts not allowed")
    same = before == after
    print(f"valid request before and after: {len(before)} detections, "
          f"{'same answer' if same else 'DIFFERENT answer'}")
    ok = not bad and peak <= args.mem_cap_mb and same and total >= 1000
    for line in bad[:20]:
        print("FAIL", line)
    print("PASS" if ok else "FAIL")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
