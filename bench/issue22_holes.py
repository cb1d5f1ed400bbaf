"""Issue 22's thirteen holes, each tried against the service code on ``sys.path``.

Run it on this tree and on an older one to get the before / after table of the issue:

    python bench/issue22_holes.py                         # this checkout
    PYTHONPATH=OLD_TREE python bench/issue22_holes.py --repo OLD_TREE

It uses only what every version has (``create_app``, ``Settings``, ``serve_in_thread``,
``StreamManager``, ``dchm serve``) and settings an older version ignores. Every server
listens on 127.0.0.1 (one client from 127.0.0.2); nothing leaves the machine. Prints one
row per hole: what was tried and what the service did.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _recorder() -> tuple[socket.socket, list[int]]:
    """A loopback listener counting connections (answers a bare 200)."""
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    sock.listen(64)
    sock.settimeout(0.2)
    count = [0]

    def serve() -> None:
        while sock.fileno() != -1:
            try:
                conn, _ = sock.accept()
            except OSError:
                if sock.fileno() == -1:
                    return
                continue
            count[0] += 1
            with conn:
                try:
                    conn.recv(4096)
                    conn.sendall(b"HTTP/1.0 200 OK\r\n\r\n")
                except OSError:
                    pass

    threading.Thread(target=serve, daemon=True).start()
    return sock, count


def _cal(cameras: int = 2, width: int = 64, height: int = 48):  # type: ignore[no-untyped-def]
    from dchm.calibration import Calibration
    from dchm.simulation import SceneConfig, generate_scene

    cal = generate_scene(SceneConfig(cameras=max(2, cameras), people=0, frames=1,
                                     width=width, height=height)).calibration
    return Calibration(cal.cameras[:cameras], cal.ground, {})


def _client(**settings: object):  # type: ignore[no-untyped-def]
    from fastapi.testclient import TestClient

    from service.core.config import Settings
    from service.main import create_app

    return TestClient(create_app(Settings(no_model=True, **settings)),
                      raise_server_exceptions=False)


def _put(c, sid: str, cal) -> int:  # type: ignore[no-untyped-def]
    return c.put(f"/scenes/{sid}", json={"calibration": cal.to_dict(),
                                         "depth": "cardboard"}).status_code


def hole1() -> str:
    sock, count = _recorder()
    port = sock.getsockname()[1]
    cal = _cal()
    with _client() as c:
        _put(c, "s", cal)
        codes = []
        for url in (f"http://127.0.0.1:{port}/cam", f"http://2130706433:{port}/cam"):
            r = c.post("/scenes/s/streams", json={"sources": {n: url for n in cal.names}})
            codes.append(r.status_code)
            c.delete("/scenes/s/streams")
        time.sleep(2.0)
    sock.close()
    return f"POST streams to loopback / decimal IP: {codes}; connections {count[0]}"


def hole2() -> str:
    cal = _cal()
    with _client() as c:
        _put(c, "s", cal)
        r = c.post("/scenes/s/streams", json={"sources": {
            n: "rtsp://192.0.2.1/a\r\nX-Injected: 1" for n in cal.names}})
        c.delete("/scenes/s/streams")
    return f"rtsp URL with CR LF: {r.status_code}"


def hole3() -> str:
    cal = _cal(cameras=1, width=1920, height=1080)
    with _client() as c:
        _put(c, "s", cal)
        src = {cal.names[0]: "http://192.0.2.1/v"}
        a = c.post("/scenes/s/streams", json={"sources": src, "options": {
            "buffer": 256, "min_cameras": 2}}).status_code
        c.delete("/scenes/s/streams")
        b = c.post("/scenes/s/streams", json={"sources": src, "options": {
            "min_cameras": 10**9}}).status_code
        c.delete("/scenes/s/streams")
    return f"1080p camera buffer 256 min_cameras 2: {a}; min_cameras 10**9: {b}"


def hole4() -> str:
    d = _cal().to_dict()
    d["cameras"][0]["name"] = "C" * 1_000_000
    with _client() as c:
        t0 = time.perf_counter()
        a = c.put("/scenes/n", json={"calibration": d, "depth": "cardboard"}).status_code
        ms = (time.perf_counter() - t0) * 1000
        d = _cal().to_dict()
        d["meta"] = {"pad": "x" * 1_200_000}
        b = c.put("/scenes/m", json={"calibration": d, "depth": "cardboard"}).status_code
    return f"1 MB camera name: {a} ({ms:.0f} ms); 1.2 MB JSON PUT body: {b}"


def hole5() -> str:
    import httpx

    from service.core.config import Settings
    from service.server import serve_in_thread

    settings = Settings(no_model=True, port=0, max_reading=3, max_reading_per_client=2,
                        body_timeout_s=15.0, header_timeout_s=1.0, access_log=False)
    with serve_in_thread(settings) as url:
        host, port = url.removeprefix("http://").split(":")
        slow = []
        for _ in range(3):
            s = socket.create_connection((host, int(port)), timeout=20)
            s.sendall(b"PUT /scenes/x HTTP/1.1\r\nHost: x\r\nContent-Type: application/json"
                      b"\r\nContent-Length: 1000\r\n\r\n{")
            slow.append(s)
        time.sleep(0.5)
        with httpx.Client(base_url=url, timeout=20, transport=httpx.HTTPTransport(
                local_address="127.0.0.2")) as other:
            served = other.put("/scenes/y", json={"calibration": _cal().to_dict(),
                                                  "depth": "cardboard"}).status_code
        third = b""
        slow[2].settimeout(0.5)
        try:
            third = slow[2].recv(20)
        except OSError:
            pass
        for s in slow:
            s.close()
        head = socket.create_connection((host, int(port)), timeout=5)
        head.sendall(b"GET /health HTTP/1.1\r\nHost: x\r\n")
        try:
            state = "closed" if head.recv(10) == b"" else "answered"
        except OSError:
            state = "still open after 5 s"
        head.close()
    return (f"3 trickling bodies from 127.0.0.1 (max_reading 3): the 3rd got "
            f"{third[:12].decode() or 'nothing yet'}; 127.0.0.2's PUT: {served}; "
            f"an unfinished head: {state}")


def hole6() -> str:
    with _client() as c:
        a = c.get("/scenes/never/events?timeout=0.5").status_code
    return f"GET /scenes/never/events: {a}"


def hole7() -> str:
    cal = _cal()
    with _client() as c:
        _put(c, "s", cal)
        src = json.dumps({n: "http://192.0.2.1/v" for n in cal.names})
        out = []
        for opts in ('{"reconnect_s": 0.001}', '{"stall_s": Infinity}'):
            r = c.post("/scenes/s/streams", content=f'{{"sources": {src}, "options": {opts}}}',
                       headers={"content-type": "application/json"})
            out.append(r.status_code)
            c.delete("/scenes/s/streams")
    return f"reconnect_s 0.001, stall_s Infinity: {out}"


def hole8() -> str:
    records: list[str] = []

    class Keep(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            records.append(record.getMessage())

    log = logging.getLogger("dchm.access")
    h = Keep()
    log.addHandler(h)
    log.setLevel(logging.INFO)
    try:
        with _client() as c:
            c.get("/scenes/a%0A127.0.0.1%20%22GET%20/admin%22%20200")
    finally:
        log.removeHandler(h)
    lines = sum(r.count("\n") + 1 for r in records)
    return f"a path with %0A: {len(records)} record, {lines} log lines"


def hole9() -> str:
    with _client() as c:
        avail = c.get("/health").json()["models"]["available"]
        cal = _cal().to_dict()
        a = c.put("/scenes/m", json={"calibration": cal, "segmenter": "onnx",
                                     "segmentation_model": "person-boxes"})
        b = c.put("/scenes/m", json={"calibration": cal, "depth_model": "person-boxes"})
    return (f"segmentation_model person-boxes: {a.status_code}; depth_model person-boxes: "
            f"{b.status_code} {b.json().get('detail', '')[:60]!r}; /health depth models "
            f"{avail}")


def hole10() -> str:
    with _client(auth_token="s3cret") as c:
        a = c.get("/scenes", headers={"Authorization": "bearer s3cret"}).status_code
    return f"'bearer <token>': {a}"


def hole11() -> str:
    with _client() as c:
        post = c.get("/openapi.json").json()["paths"]["/scenes/{scene_id}/streams"]["post"]
    return f"POST streams documents {sorted(post['responses'])}"


def hole12() -> str:
    """Through the API: the stream's frame set is being detected when the scene goes."""
    import numpy as np

    import service.detection as detection

    shape = (48, 64, 3)

    class Camera:
        def isOpened(self) -> bool:  # noqa: N802
            return True

        def read(self):  # type: ignore[no-untyped-def]
            time.sleep(0.02)
            return True, np.zeros(shape, np.uint8)

        def get(self, prop: int) -> float:
            return 0.0

        def release(self) -> None:
            pass

    os.environ["DCHM_STREAM_ALLOW"] = "192.0.2.0/24"  # an older tree ignores it
    real = detection.detect_parts
    logging.getLogger("service.streams").setLevel(logging.CRITICAL)
    try:
        with _client() as c:
            cal = _cal(cameras=1)
            _put(c, "g", cal)
            store = c.app.state.runtime.store
            detection.detect_parts = lambda rt, parts, *more: (
                store.delete("g"), real(rt, parts, *more))[1]
            c.app.state.streams.opener = lambda url: Camera()
            c.post("/scenes/g/streams", json={"sources": {cal.names[0]: "http://192.0.2.1/v"}})
            st: dict = {}
            for _ in range(500):
                st = c.get("/scenes/g/streams").json()
                if st.get("state") not in ("starting", "running"):
                    break
                time.sleep(0.02)
    finally:
        detection.detect_parts = real
        os.environ.pop("DCHM_STREAM_ALLOW", None)
    return (f"scene deleted during a frame set: stream {st.get('state')} "
            f"({(st.get('error') or '')[:50]})")


def hole13(repo: Path) -> str:
    import httpx

    from service.server import wait_healthy

    with tempfile.TemporaryDirectory() as tmp:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        env = {**os.environ, "PYTHONPATH": str(repo), "DCHM_STATE_DIR": str(Path(tmp) / "st"),
               "DCHM_ACCESS_LOG": "false"}
        cmd = [sys.executable, "-m", "dchm.cli", "serve", "--no-model", "--port", str(port)]
        url = f"http://127.0.0.1:{port}"
        p = subprocess.Popen(cmd, env=env, cwd=tmp, stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL)
        try:
            wait_healthy(url, 60)
            a = httpx.put(f"{url}/scenes/k", json={"calibration": _cal().to_dict(),
                                                   "depth": "cardboard"}).status_code
            p.send_signal(signal.SIGKILL)
            p.wait(10)
            p = subprocess.Popen(cmd, env=env, cwd=tmp, stdout=subprocess.DEVNULL,
                                 stderr=subprocess.DEVNULL)
            wait_healthy(url, 60)
            b = httpx.get(f"{url}/scenes/k").status_code
        finally:
            p.kill()
            p.wait(10)
    return f"PUT scene {a}, kill -9, start again, GET scene: {b}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repo", type=Path, default=REPO, help="the tree `dchm serve` runs from")
    args = ap.parse_args(argv)
    sys.path.insert(0, str(args.repo))
    logging.getLogger("service").setLevel(logging.ERROR)
    holes = [hole1, hole2, hole3, hole4, hole5, hole6, hole7, hole8, hole9, hole10, hole11,
             hole12, lambda: hole13(args.repo)]
    for k, fn in enumerate(holes, 1):
        try:
            out = fn()
        except Exception as exc:  # noqa: BLE001 - a row says what happened
            out = f"error {type(exc).__name__}: {str(exc)[:120]}"
        print(f"{k:>2}  {out}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
