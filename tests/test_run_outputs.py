"""``dchm run``'s outputs: the dataset's frame numbers, MODA / MOTA where the dataset has
annotations, tracks as rows, MOT Challenge text and JSON lines, the annotated video
(``--save-video``, FFmpeg) and the live page served by the run itself (``--serve``)."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from dchm.cli import main as cli_main
from dchm.datasets import Dataset, ground_truth_rows
from dchm.evaluation import evaluate_mod, read_points
from dchm.simulation import write_videos
from dchm.track_files import read_mot

STEP = 5  # the test dataset's frames are 0, 5, 10, 15 (as Wildtrack's are 0, 5, ...)


@pytest.fixture(scope="module")
def stepped(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A synthetic site (4 cameras, 4 people, 4 frames) whose frame numbers are 0, 5, 10,
    15, with its videos."""
    root = tmp_path_factory.mktemp("stepped") / "site"
    assert cli_main(["simulate", "--out", str(root), "--cameras", "4", "--people", "4",
                     "--frames", "4", "--width", "240", "--height", "136", "--seed", "8",
                     "--no-progress"]) == 0
    for name in ("masks", "depth"):
        shutil.rmtree(root / name, ignore_errors=True)
    for folder in (root / "Image_subsets").iterdir():
        for p in sorted(folder.iterdir(), reverse=True):
            p.rename(p.with_name(f"{int(p.stem) * STEP:04d}{p.suffix}"))
    for p in sorted((root / "annotations_positions").iterdir(), reverse=True):
        p.rename(p.with_name(f"{int(p.stem) * STEP:05d}.json"))
    write_videos(root, fps=2.0)
    assert Dataset.open(root).frames == [0, 5, 10, 15]
    return root


def _sources(root: Path, tmp: Path) -> Path:
    p = tmp / "sources.json"
    p.write_text(json.dumps({f"C{k}": str(root / "videos" / f"C{k}.mkv")
                             for k in range(1, 5)}))
    return p


def test_run_numbers_by_dataset_frame_scores_and_writes_tracks(
        stepped: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out, rows, mot, jl = (tmp_path / n for n in ("pred.txt", "t.txt", "mot.txt", "t.jsonl"))
    rc = cli_main(["run", "--dataset", str(stepped), "--sources", str(_sources(stepped,
                   tmp_path)), "--depth", "cardboard", "--out", str(out), "--tracks",
                   str(rows), "--tracks-mot", str(mot), "--tracks-jsonl", str(jl),
                   "--no-progress"])
    text = capsys.readouterr().out
    assert rc == 0, text
    pred = read_points(out)
    assert len(pred) and set(pred[:, 0].astype(int)) <= {0, 5, 10, 15}
    # The printed MODA is the one of the written predictions against the dataset's GT.
    ds = Dataset.open(stepped)
    want = evaluate_mod(ground_truth_rows(ds, ds.frames), pred, frames=ds.frames)
    assert f"score (4 of 4 annotated frames): {want.summary()}" in text
    assert re.search(r"tracks \(4 of 4 annotated frames\): MOTA -?\d+\.\d\d  MOTP", text)
    # The three track files hold the same points.
    plain = np.loadtxt(rows, ndmin=2)
    m = read_mot(mot)
    assert len(plain) and np.allclose(m[:, :4], plain)
    assert set(m[:, 0].astype(int)) <= {0, 5, 10, 15}
    lines = [json.loads(s) for s in jl.read_text().splitlines()]
    assert [r["frame"] for r in lines] == [0, 5, 10, 15]
    assert sum(len(r["tracks"]) for r in lines) == len(plain)
    assert all({"id", "x", "y", "bridged", "confidence", "age", "how", "association"}
               <= set(t) for r in lines for t in r["tracks"])


def test_run_stream_numbers_on_request(stepped: Path, tmp_path: Path,
                                       capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "pred.txt"
    assert cli_main(["run", "--dataset", str(stepped), "--sources",
                     str(_sources(stepped, tmp_path)), "--depth", "cardboard", "--out",
                     str(out), "--frame-numbers", "stream", "--no-progress"]) == 0
    assert set(read_points(out)[:, 0].astype(int)) <= {0, 1, 2, 3}
    assert "MODA" not in capsys.readouterr().out  # stream numbers: not the GT's frames
    # Videos of a part of the dataset: counted from --first-frame, on at its step past
    # the end (frame 20 is not in the dataset, so 3 of its 4 annotated frames are scored).
    jl = tmp_path / "t.jsonl"
    assert cli_main(["run", "--dataset", str(stepped), "--sources",
                     str(_sources(stepped, tmp_path)), "--depth", "cardboard",
                     "--tracks-jsonl", str(jl), "--first-frame", "5", "--no-progress"]) == 0
    assert [json.loads(s)["frame"] for s in jl.read_text().splitlines()] == [5, 10, 15, 20]
    assert "score (3 of 4 annotated frames)" in capsys.readouterr().out
    assert cli_main(["run", "--dataset", str(stepped), "--sources",
                     str(_sources(stepped, tmp_path)), "--first-frame", "7"]) == 2
    assert "--first-frame 7: not a frame of" in capsys.readouterr().err


@pytest.mark.skipif(shutil.which("ffmpeg") is None or shutil.which("ffprobe") is None,
                    reason="ffmpeg / ffprobe not installed (Debian package 'ffmpeg')")
def test_run_saves_an_annotated_video(stepped: Path, tmp_path: Path,
                                      capsys: pytest.CaptureFixture[str]) -> None:
    video = tmp_path / "run.mp4"
    assert cli_main(["run", "--dataset", str(stepped), "--sources",
                     str(_sources(stepped, tmp_path)), "--depth", "cardboard",
                     "--save-video", str(video), "--no-progress"]) == 0
    assert f"video: {video} (4 frame sets)" in capsys.readouterr().out
    probe = subprocess.run(["ffprobe", "-v", "error", "-count_frames", "-select_streams",
                            "v:0", "-show_entries", "stream=codec_name,nb_read_frames,width,"
                            "height", "-of", "json", str(video)], capture_output=True,
                           text=True, timeout=60, check=True)
    st = json.loads(probe.stdout)["streams"][0]
    assert st["codec_name"] == "h264" and int(st["nb_read_frames"]) == 4
    # Two rows of 480-px tiles beside the map: wider than the tiles, as tall as them.
    assert int(st["width"]) > 960 and int(st["height"]) >= 2 * 272
    cap = cv2.VideoCapture(str(video))
    ok, frame = cap.read()
    cap.release()
    assert ok and frame[40:300, 20:940].mean() > 30  # the camera pictures are in it


def test_run_serve_opens_the_live_page(stepped: Path, tmp_path: Path) -> None:
    cmd = [sys.executable, "-m", "dchm.cli", "run", "--dataset", str(stepped), "--sources",
           str(_sources(stepped, tmp_path)), "--depth", "cardboard", "--serve", "0",
           "--loop", "--max-frame-sets", "6", "--no-progress"]
    import httpx

    with subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                          text=True) as proc:
        try:
            line = ""
            for _ in range(50):  # bounded: the address is among the first lines
                line = proc.stdout.readline()
                if line.startswith("live page: ") or not line:
                    break
            assert line.startswith("live page: "), proc.stderr.read()[-2000:]
            url = line.split(": ", 1)[1].strip()
            page = httpx.get(url, timeout=10)
            assert page.status_code == 200 and "content-security-policy" in page.headers
            base = url.rsplit("/scenes/", 1)[0]
            st = httpx.get(f"{base}/scenes/site/streams", timeout=10).json()
            assert st["scene"] == "site" and st["state"] in ("running", "finished")
            rest, err = proc.communicate(timeout=120)
        finally:
            if proc.poll() is None:
                proc.kill()
    assert proc.returncode == 0, err[-2000:]
    assert "6 frame sets" in rest
