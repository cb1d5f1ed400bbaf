"""The live page in a real browser: headless Chromium opens ``/scenes/{id}/view`` of a
service streaming a synthetic scene's videos, waits for detections and saves a screenshot.

Skipped, with the reason, where Chromium is not installed (Debian package ``chromium``;
``.ci/run`` installs it). ``DCHM_VIEW_SCREENSHOT=PATH`` also copies the screenshot there
(how ``docs/live-view.png`` was made).
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import time
from pathlib import Path

import pytest

CHROMIUM = next((p for p in (shutil.which(n) for n in ("chromium", "chromium-browser",
                                                         "google-chrome")) if p), None)
pytestmark = pytest.mark.skipif(
    CHROMIUM is None, reason="Chromium not installed (Debian package 'chromium'); "
    ".ci/run installs it")

FRAMES = 4  # frame sets the page waits for before it stops listening (a still picture)


def _chromium(args: list[str], tmp: Path) -> subprocess.CompletedProcess:
    """Headless Chromium, its own profile folder, bounded to 90 s. ``--virtual-time-budget``
    lets the page run until it has nothing left to fetch (it closes its event stream after
    ``FRAMES`` frame sets), then the DOM is dumped or the screenshot taken."""
    cmd = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
           "--no-first-run", "--hide-scrollbars", f"--user-data-dir={tmp / 'profile'}",
           "--virtual-time-budget=30000", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=90,
                          env={**os.environ, "HOME": str(tmp)})


def test_live_page_shows_detections_and_tracks(tmp_path: Path,
                                               monkeypatch: pytest.MonkeyPatch) -> None:
    import httpx

    from dchm.datasets import Dataset
    from dchm.simulation import SceneConfig, write_scene, write_videos
    from service.core.config import Settings
    from service.replay import HttpBackend, ReplayOptions
    from service.server import serve_in_thread

    root = tmp_path / "site"
    write_scene(root, SceneConfig(cameras=4, people=8, frames=8, width=320, height=180,
                                  seed=3))
    write_videos(root, fps=2.0)
    monkeypatch.setenv("DCHM_STREAM_FILES_DIR", str(root / "videos"))
    ds = Dataset.open(root)
    with serve_in_thread(Settings(port=0, no_model=True)) as url, \
            httpx.Client(base_url=url, timeout=30) as c:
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
        page = f"{url}/scenes/plaza/view?frames={FRAMES}"
        dom = _chromium(["--dump-dom", page], tmp_path)
        body = re.search(r"<body([^>]*)>", dom.stdout)
        assert body, f"no page from Chromium: {dom.stderr[-500:]}"
        attrs = dict(re.findall(r'data-([a-z-]+)="([^"]*)"', body.group(1)))
        assert attrs.get("done") == "1" and int(attrs["frame-sets"]) >= FRAMES, attrs
        assert int(attrs["detections"]) > 0 and int(attrs["tracks"]) > 0, attrs
        assert int(attrs["images"]) > 0, attrs  # camera tiles got their frames
        shot = tmp_path / "view.png"
        res = _chromium([f"--screenshot={shot}", "--window-size=1280,520", page], tmp_path)
        assert shot.is_file() and shot.stat().st_size > 10_000, res.stderr[-500:]
        assert shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert c.delete("/scenes/plaza/streams").status_code == 200
    if os.environ.get("DCHM_VIEW_SCREENSHOT"):
        shutil.copyfile(shot, os.environ["DCHM_VIEW_SCREENSHOT"])
