"""The live page: its security headers, the frames route's one-set rule, and the page in a
real browser (headless Chromium opens ``/scenes/{id}/view?token=...`` of a service with a
bearer token streaming a synthetic scene's videos, waits for detections, checks the legend,
the tiles' frame sets against the map's and the learning badge, and saves a screenshot).

The browser test is skipped, with the reason, where Chromium is not installed (Debian
package ``chromium``; ``.ci/run`` installs it). ``DCHM_VIEW_SCREENSHOT=PATH`` also copies
the screenshot there (how ``docs/live-view.png`` was made).
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import time
from pathlib import Path
from types import MethodType, SimpleNamespace

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.core.config import Settings
from service.main import create_app
from service.streams import StreamSession

CHROMIUM = next((p for p in (shutil.which(n) for n in ("chromium", "chromium-browser",
                                                         "google-chrome")) if p), None)
needs_chromium = pytest.mark.skipif(
    CHROMIUM is None, reason="Chromium not installed (Debian package 'chromium'); "
    ".ci/run installs it")

FRAMES = 4  # frame sets the page shows before it stops listening (a still picture)
TOKEN = "page-token-1234"
#: The learning state the test puts into the events (a scene that is still warming up; the
#: page only shows what the event carries).
LEARNING = {"state": "warming_up", "frames_seen": 3, "frames_needed": 25,
            "trusted": {"C1": 1.0, "C2": 0.5, "C3": 0.25, "C4": 0.0}}
BADGE = "learning the site: 3/25 frame sets; trust C1 1.00 C2 0.50 C3 0.25 C4 0.00"


# -- headers and routes (no browser) ------------------------------------------------------------
def test_page_sends_security_headers_and_a_fresh_nonce() -> None:
    with TestClient(create_app(Settings(no_model=True))) as c:
        a, b = c.get("/scenes/plaza/view"), c.get("/scenes/plaza/view")
    assert a.status_code == 200 and a.headers["content-type"].startswith("text/html")
    for h, v in (("x-content-type-options", "nosniff"), ("x-frame-options", "DENY"),
                 ("referrer-policy", "no-referrer"), ("cache-control", "no-store")):
        assert a.headers[h] == v, h
    csp = a.headers["content-security-policy"]
    nonce = re.search(r"script-src 'nonce-([^']+)'", csp).group(1)
    assert "frame-ancestors 'none'" in csp and "default-src 'none'" in csp
    assert "'unsafe-inline'" not in csp
    # Every inline script and style carries this answer's nonce; the next answer another.
    assert re.findall(r"<script nonce=\"([^\"]+)\"", a.text) == [nonce]
    assert re.findall(r"<style nonce=\"([^\"]+)\"", a.text) == [nonce]
    assert nonce not in b.text and nonce not in b.headers["content-security-policy"]


def test_page_takes_the_token_out_of_its_address() -> None:
    with TestClient(create_app(Settings(no_model=True, auth_token=TOKEN))) as c:
        assert c.get("/scenes/plaza/view").status_code == 401
        page = c.get(f"/scenes/plaza/view?token={TOKEN}")
    assert page.status_code == 200
    # The page takes ?token= out of the address bar; only the event stream's request URL
    # carries it (an EventSource sends no header), every fetch an Authorization header.
    script = re.sub(r"//.*", "", page.text.split("<script", 1)[1])
    assert "history.replaceState" in script and '"Bearer " + TOKEN' in script
    assert re.findall(r"[`\"][^`\"]*token=", script) == ["`?token="]
    assert "new EventSource(url)" in script


def _session_with_sets(kept: dict[int, dict[str, np.ndarray]]) -> SimpleNamespace:
    last = kept[max(kept)]
    s = SimpleNamespace(recent_images=list(kept.items()), last_images=last)
    s.frame_image = MethodType(StreamSession.frame_image, s)
    return s


def test_frames_route_answers_only_the_set_asked_for() -> None:
    red = np.zeros((8, 8, 3), np.uint8)
    red[..., 0] = 255
    blue = np.zeros((8, 8, 3), np.uint8)
    blue[..., 2] = 255
    session = _session_with_sets({5: {"C1": red}, 6: {"C1": blue, "C2": blue}})
    with TestClient(create_app(Settings(no_model=True))) as c:
        c.app.state.streams = SimpleNamespace(get=lambda sid: session, stop_all=lambda: None)
        url = "/scenes/plaza/streams/frames/{}.jpg"

        def colour(r) -> np.ndarray:
            assert r.status_code == 200, r.text
            img = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR)
            return img[4, 4, ::-1].astype(int)  # RGB

        assert colour(c.get(url.format("C1"), params={"fs": 5}))[0] > 200      # set 5: red
        assert colour(c.get(url.format("C1"), params={"fs": 6}))[2] > 200      # set 6: blue
        assert colour(c.get(url.format("C1")))[2] > 200                        # newest
        gone = c.get(url.format("C1"), params={"fs": 4})   # no longer kept: never set 6's
        assert gone.status_code == 404 and "frame set 4" in gone.json()["detail"]
        assert c.get(url.format("C2"), params={"fs": 5}).status_code == 404  # not in set 5


# -- the page in Chromium -----------------------------------------------------------------------
def _chromium(args: list[str], tmp: Path) -> subprocess.CompletedProcess:
    """Headless Chromium, its own profile folder, bounded to 90 s. ``--virtual-time-budget``
    lets the page run until it has nothing left to fetch (it stops listening after
    ``FRAMES`` frame sets are shown), then the DOM is dumped or the screenshot taken."""
    cmd = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
           "--no-first-run", "--hide-scrollbars", f"--user-data-dir={tmp / 'profile'}",
           "--virtual-time-budget=30000", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=90,
                          env={**os.environ, "HOME": str(tmp)})


@needs_chromium
def test_live_page_shows_one_frame_set_legend_and_learning(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import httpx

    from dchm.datasets import Dataset
    from dchm.simulation import SceneConfig, write_scene, write_videos
    from service.replay import HttpBackend, ReplayOptions
    from service.server import serve_in_thread

    root = tmp_path / "site"
    write_scene(root, SceneConfig(cameras=4, people=8, frames=8, width=320, height=180,
                                  seed=3))
    write_videos(root, fps=2.0)
    monkeypatch.setenv("DCHM_STREAM_FILES_DIR", str(root / "videos"))
    # The learning state the page must show, put into every event as the detector would.
    event = StreamSession._event

    def with_learning(self: StreamSession, *args, **kw):  # type: ignore[no-untyped-def]
        self.learning = dict(LEARNING)
        return event(self, *args, **kw)

    monkeypatch.setattr(StreamSession, "_event", with_learning)
    ds = Dataset.open(root)
    auth = {"Authorization": f"Bearer {TOKEN}"}
    with serve_in_thread(Settings(port=0, no_model=True, auth_token=TOKEN)) as url, \
            httpx.Client(base_url=url, timeout=30, headers=auth) as c:
        HttpBackend(c).register("plaza", ds.calibration, ds.backgrounds(),
                                ReplayOptions(depth="cardboard"))
        r = c.post("/scenes/plaza/streams", json={
            "sources": {n: f"{n}.mkv" for n in ds.calibration.names},
            "options": {"loop": True}})  # the newest-set policy, files at their 2 fps
        assert r.status_code == 201, r.text
        deadline = time.monotonic() + 60
        while c.get("/scenes/plaza/streams").json()["frame_sets"] < 2:
            assert time.monotonic() < deadline, "the stream answered no frame sets"
            time.sleep(0.1)
        page = f"{url}/scenes/plaza/view?token={TOKEN}&frames={FRAMES}"
        dom = _chromium(["--dump-dom", page], tmp_path).stdout
        body = re.search(r"<body([^>]*)>", dom)
        assert body, "no page from Chromium"
        attrs = dict(re.findall(r'data-([a-z-]+)="([^"]*)"', body.group(1)))
        assert attrs.get("done") == "1" and int(attrs["frame-sets"]) >= FRAMES, attrs
        assert int(attrs["detections"]) > 0 and int(attrs["tracks"]) > 0, attrs
        assert int(attrs["images"]) > 0, attrs  # camera tiles got their frames
        # Every tile shows the map's frame set, and says so.
        tiles = re.findall(r'<div class="tile[^"]*" data-fs="(\d+)"><canvas[^>]*></canvas>'
                           r'<span class="name"[^>]*>([^<]*)</span>', dom)
        assert len(tiles) == 4, dom[:2000]
        map_fs = attrs["map-fs"]
        assert {fs for fs, _ in tiles} == {map_fs}, (tiles, map_fs)
        assert all(f"set {map_fs}" in label for _, label in tiles), tiles
        assert f"map: frame set {map_fs}<" in dom
        legend = re.search(r'<ul id="legend">(.*?)</ul>', dom, re.S).group(1)
        for item in ("tracked person", "bridged", "tentative", "trail", "camera",
                     "x to the right, y up"):
            assert item in legend, item
        assert re.search(r'<span id="learning" class="warn">([^<]*)</span>', dom).group(1) \
            == BADGE
        assert attrs.get("learning") == "warming_up"
        shot = tmp_path / "view.png"
        res = _chromium([f"--screenshot={shot}", "--window-size=1280,720", page], tmp_path)
        assert shot.is_file(), res.stderr[-500:]
        img = cv2.imread(str(shot), cv2.IMREAD_COLOR)[..., ::-1]
        assert img.shape == (720, 1280, 3)
        # The map (right part) draws the cameras in their blue (#39f) and the tiles (left
        # part) carry the video's pictures, not black.
        blue = np.all(np.abs(img.astype(int) - (51, 153, 255)) < 30, axis=2)
        assert blue[:, 800:].sum() > 50, blue.sum()
        assert img[60:400, :700].mean() > 30
        # Pictures the service no longer holds (here: every odd set's) are never replaced
        # by another set's: those tiles say so and show the markers of their own set.
        keep = StreamSession.frame_image
        monkeypatch.setattr(StreamSession, "frame_image", lambda self, cam, fs:
                            None if fs is not None and fs % 2 else keep(self, cam, fs))
        dom = _chromium(["--dump-dom", page], tmp_path).stdout
        attrs = dict(re.findall(r'data-([a-z-]+)="([^"]*)"', re.search(r"<body([^>]*)>",
                                                                        dom).group(1)))
        assert attrs.get("done") == "1" and int(attrs["gone"]) > 0, attrs
        labels = re.findall(r'data-fs="(\d+)"><canvas[^>]*></canvas><span class="name"'
                            r'[^>]*>([^<]*)</span>', dom)
        assert len(labels) == 4 and {fs for fs, _ in labels} == {attrs["map-fs"]}
        odd = int(attrs["map-fs"]) % 2 == 1
        assert all(("(picture gone)" in label) == odd for _, label in labels), labels
        assert c.delete("/scenes/plaza/streams").status_code == 200
    if os.environ.get("DCHM_VIEW_SCREENSHOT"):
        shutil.copyfile(shot, os.environ["DCHM_VIEW_SCREENSHOT"])
