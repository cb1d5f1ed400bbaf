"""The replay client: a dataset folder through the detector, over HTTP or in process.

``replay(dataset, backend, options)`` registers the dataset's site (calibration plus
background frames), sends each frame set of a split, collects the detections, writes them in
the MVDet text form (``frame x y``, metres), scores them (MODA / MODP / precision / recall
against the dataset's ground truth, every frame of the split scored, so a failed frame counts
as missed people), splits the errors by cause (:mod:`dchm.errors`) and saves plots: bird's-eye
views, and for the worst frames a diagnosis picture (camera tiles with the masks the detector
segmented, projected detections and GT, beside the bird's-eye view).

Backends:

* :class:`HttpBackend` talks to a running service (``PUT /scenes/{id}``, ``POST /detect``);
  any ``httpx.Client`` works, including FastAPI's ``TestClient``. Image files go as they are on
  disk; masks and depth maps as 16-bit PNGs.
* :class:`LocalBackend` runs the service's own code (registration, decoding, detection) in
  this process on the same file parts, so its answers equal the service's. It also keeps the
  masks of the last frame set (:attr:`LocalBackend.last_masks`), which the diagnosis
  pictures show; over HTTP they are drawn without masks.

A frame that fails is retried ``options.retries`` times by :func:`replay` (the only retry
loop; a 503 first waits its ``Retry-After``) and, if it still fails, reported in
:attr:`ReplayResult.failed`; it is never dropped silently.
"""

from __future__ import annotations

import json
import logging
import re
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Protocol

import cv2
import numpy as np

from dchm.calibration import Calibration
from dchm.datasets import Dataset, ground_truth_rows
from dchm.errors import ErrorSplit, error_split, frame_errors
from dchm.evaluation import ModResult, evaluate_mod, write_points
from dchm.imageio import DEPTH_PNG_SCALE, encode_image

from .choices import DepthKind, Method

__all__ = [
    "ReplayError",
    "ReplayOptions",
    "ReplayResult",
    "FrameFailure",
    "Backend",
    "HttpBackend",
    "LocalBackend",
    "footage_backgrounds",
    "scene_backgrounds",
    "batch_background",
    "gt_views",
    "diagnosis_plot",
    "replay",
]

log = logging.getLogger(__name__)

BackgroundSource = Literal["auto", "dataset", "median", "online"]


class ReplayError(ValueError):
    """The replay cannot go on (service unreachable, scene refused); the message says why."""


@dataclass(frozen=True)
class ReplayOptions:
    """How to replay.

    split: ``"train"``, ``"test"`` or ``"all"`` frames of the dataset.
    segmenter: ``"background"`` or ``"given"`` (the dataset's GT masks, synthetic scenes).
    depth: ``"onnx"``, ``"cardboard"`` or ``"oracle"`` (the dataset's GT depth); ``None`` =
        the service's default.
    method: ``"dchm"`` or ``"footpoint"``.
    background: ``"dataset"`` (the ``background/`` folder), ``"median"`` (the per-camera
        consensus, :func:`footage_backgrounds`, of up to ``median_frames`` frames of the
        dataset: a batch background that looks at the whole split first, what the benches
        name when they mean it), ``"online"`` (none sent: the scene learns it from the first
        replayed frame set on, as a live scene does), ``"auto"`` (dataset if present, else
        online).
    scene_id: scene id to register; default from the dataset folder name.
    config: DetectorConfig overrides (nested JSON).
    plots: folder for plots (``None`` = no plots); plot_frames: how many single-frame BEV
        plots (evenly spaced), besides one of all frames; diagnosis: how many of the worst
        annotated frames (most false positives + misses, :meth:`ErrorSplit.worst`) get a
        diagnosis picture ``diag_<frame>.png``.
    model_name: register the scene with this depth model of the service's model folder
        (by name; ``None`` = the service's default model).
    retries: extra tries per failed frame (503s included: the replay loop is the only
        place that retries).
    max_frames: replay at most this many frames of the split (``None`` = all).
    """

    split: Literal["train", "test", "all"] = "test"
    segmenter: Literal["background", "given"] = "background"
    depth: DepthKind | None = None
    method: Method = "dchm"
    background: BackgroundSource = "auto"
    scene_id: str | None = None
    config: dict[str, Any] = field(default_factory=dict)
    plots: Path | None = None
    plot_frames: int = 3
    diagnosis: int = 3
    retries: int = 1
    model_name: str | None = None
    median_frames: int = 25
    max_frames: int | None = None
    progress: bool = True


@dataclass(frozen=True)
class FrameFailure:
    frame: int
    error: str


@dataclass
class ReplayResult:
    """What a replay produced.

    predictions: (P, 4) float64 ``[frame, x, y, confidence]``, metres.
    ground_truth: (M, 3) float64 ``[frame, x, y]`` of the replayed frames, metres.
    metrics: MOD scores over every replayed frame (``None`` without annotations).
    timings_ms: one dict per frame (the service's per-stage timings, plus ``client``: the
        round trip seen by the client).
    failed: frames that failed after the retries.
    plots: PNG paths written (BEV plots, then the diagnosis pictures, worst frame first).
    errors: false positives and misses by cause over the scored frames (``None`` without
        annotations); ``errors.per_frame`` holds ``(frame, FP, FN)`` per scored frame.
    diagnosed: the frames that got a diagnosis picture, worst first.
    """

    scene_id: str
    frames: list[int]
    predictions: np.ndarray
    ground_truth: np.ndarray
    metrics: ModResult | None
    timings_ms: list[dict[str, float]]
    failed: list[FrameFailure]
    plots: list[Path]
    errors: ErrorSplit | None = None
    diagnosed: list[int] = field(default_factory=list)


class Backend(Protocol):
    """Where frame sets go: a service over HTTP or the detector in this process."""

    def register(self, scene_id: str, calibration: Calibration,
                 backgrounds: Mapping[str, np.ndarray] | None, options: ReplayOptions) -> None:
        ...

    def detect(self, scene_id: str, ds: Dataset, frame: int, options: ReplayOptions
               ) -> tuple[list[dict[str, Any]], dict[str, float]]:
        """Detections ``[{"x", "y", "confidence", "views"}]`` and per-stage timings, ms."""
        ...


def _png16(a: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", np.clip(a, 0, 65535).astype(np.uint16))
    if not ok:
        raise ReplayError("cannot encode a 16-bit PNG")
    return buf.tobytes()


def _depth_png(d: np.ndarray) -> bytes:
    mm = np.where(np.isfinite(d) & (d > 0), d, 0.0) * DEPTH_PNG_SCALE
    return _png16(np.rint(mm))


Files = list[tuple[str, tuple[str, bytes, str]]]


def frame_files(ds: Dataset, frame: int, options: ReplayOptions) -> Files:
    """The ``POST /detect`` file parts of one frame set: each camera's image file as it is
    on disk, plus ``mask_<camera>`` / ``depth_<camera>`` 16-bit PNGs when the options need
    them (``given`` segmenter, ``oracle`` depth)."""
    files: Files = []
    for name in ds.calibration.names:
        p = ds.image_path(name, frame)
        mime = "image/jpeg" if p.suffix.lower() in (".jpg", ".jpeg") else "image/png"
        files.append((name, (p.name, p.read_bytes(), mime)))
    need_masks = options.segmenter == "given"
    need_depth = options.depth == "oracle"
    if need_masks or need_depth:
        fs = ds.load_frame(frame)
        if need_masks:
            if fs.masks is None:
                raise ReplayError(f"{ds.root}: segmenter 'given' needs a masks/ folder")
            files += [(f"mask_{n}", (f"mask_{n}.png", _png16(m), "image/png"))
                      for n, m in fs.masks.items()]
        if need_depth:
            if fs.depths is None:
                raise ReplayError(f"{ds.root}: depth 'oracle' needs a depth/ folder")
            files += [(f"depth_{n}", (f"depth_{n}.png", _depth_png(d), "image/png"))
                      for n, d in fs.depths.items()]
    return files


class HttpBackend:
    """A running service at ``client.base_url`` (an ``httpx.Client``, or a ``TestClient``).

    Time-outs are the client's (``httpx.Client(base_url=..., timeout=...)``).
    """

    def __init__(self, client: Any) -> None:
        self.client = client

    def _call(self, method: str, url: str, **kw: Any) -> Any:
        import httpx

        try:
            return self.client.request(method, url, **kw)
        except httpx.HTTPError as exc:
            raise ReplayError(f"cannot reach the service at {self.client.base_url}: "
                              f"{type(exc).__name__}: {exc}") from None

    @staticmethod
    def _detail(resp: Any) -> str:
        try:
            return str(resp.json().get("detail"))
        except (ValueError, AttributeError):
            return resp.text[:300]

    def register(self, scene_id: str, calibration: Calibration,
                 backgrounds: Mapping[str, np.ndarray] | None, options: ReplayOptions) -> None:
        data = {"segmenter": options.segmenter, "method": options.method,
                "config": json.dumps(options.config)}
        if options.depth:
            data["depth"] = options.depth
        if options.model_name:
            data["depth_model"] = options.model_name
        files: list[tuple[str, tuple[str, bytes, str]]] = [
            ("calibration", ("calibration.json", calibration.to_json().encode(),
                             "application/json"))]
        for name, img in (backgrounds or {}).items():
            files.append((f"background_{name}", (f"{name}.png", encode_image(img, ".png"),
                                                 "image/png")))
        resp = self._call("PUT", f"/scenes/{scene_id}", data=data, files=files)
        if resp.status_code not in (200, 201):
            raise ReplayError(f"scene {scene_id!r} refused ({resp.status_code}): "
                              f"{self._detail(resp)}")

    def detect(self, scene_id: str, ds: Dataset, frame: int, options: ReplayOptions
               ) -> tuple[list[dict[str, Any]], dict[str, float]]:
        files = frame_files(ds, frame, options)
        resp = self._call("POST", "/detect", data={"scene": scene_id, "frame_set": str(frame)},
                          files=files)
        if resp.status_code == 503:  # busy: wait as told; replay's loop retries
            time.sleep(min(30.0, float(resp.headers.get("retry-after", "1") or 1)))
        if resp.status_code != 200:
            raise RuntimeError(f"HTTP {resp.status_code}: {self._detail(resp)}")
        body = resp.json()
        return body["detections"], body["timings_ms"]


class LocalBackend:
    """The service's pipeline in this process, without HTTP.

    Registration and detection go through the same code as the routes
    (:meth:`service.runtime.Runtime.register`, :func:`service.detection.detect_parts`) with
    the same file parts, so the answers equal the service's. ``model``: a loaded ONNX depth
    model (:func:`service.runtime.load_model`) or ``None``.
    """

    def __init__(self, model: Any | None = None, settings: Any | None = None) -> None:
        from .core.config import Settings
        from .runtime import Runtime

        self.runtime = Runtime(settings or Settings(no_model=True), model=model)
        #: camera name -> the label image the detector segmented in the last frame set
        #: (processing resolution); ``None`` before the first frame set or after a failure.
        self.last_masks: dict[str, np.ndarray] | None = None

    def register(self, scene_id: str, calibration: Calibration,
                 backgrounds: Mapping[str, np.ndarray] | None, options: ReplayOptions) -> None:
        from .errors import ServiceInputError
        from .state import SceneState

        try:
            depth = self.runtime.resolve_depth(options.depth, options.model_name)
            self.runtime.register(SceneState(
                scene_id=scene_id, calibration=calibration,
                backgrounds=dict(backgrounds) if backgrounds else None,
                segmenter=options.segmenter, depth=depth,  # type: ignore[arg-type]
                method=options.method, config=dict(options.config),
                depth_model=options.model_name))
        except ServiceInputError as exc:
            raise ReplayError(f"scene {scene_id!r} refused: {exc}") from None

    def detect(self, scene_id: str, ds: Dataset, frame: int, options: ReplayOptions
               ) -> tuple[list[dict[str, Any]], dict[str, float]]:
        from .detection import detect_parts
        from .forms import Parts

        self.last_masks = None
        t0 = time.perf_counter()
        parts = Parts(fields={"scene": scene_id, "frame_set": str(frame)},
                      files={name: data for name, (_, data, _) in frame_files(ds, frame, options)})
        res = detect_parts(self.runtime, parts)
        self.last_masks = dict(res.masks) or None
        dets = [d.to_dict() for d in res.detections]
        return dets, {**res.timings_ms, "total": (time.perf_counter() - t0) * 1000.0}


def footage_backgrounds(ds: Dataset, frames: list[int], max_frames: int = 25,
                        config: Mapping[str, Any] | None = None) -> dict[str, np.ndarray]:
    """Per-camera empty site from up to ``max_frames`` evenly spaced ``frames`` of ``ds``:
    :func:`dchm.backgrounds.backgrounds_from_footage` (the colour most of them agree on,
    with the tolerance and processing size of the DetectorConfig overrides ``config``, as
    the scene will run; overrides that do not parse leave the defaults, and registration
    reports them). Returns camera name -> (H, W, 3) uint8 RGB; :class:`ReplayError` when
    there are no frames."""
    from dchm.backgrounds import BackgroundError, backgrounds_from_footage

    try:
        return backgrounds_from_footage(ds, frames=frames, max_frames=max_frames,
                                        config=config)
    except BackgroundError as exc:
        raise ReplayError(str(exc)) from None


def scene_backgrounds(ds: Dataset, source: BackgroundSource, max_frames: int = 25,
                      config: Mapping[str, Any] | None = None
                      ) -> dict[str, np.ndarray] | None:
    """The background frames to register for ``source`` (``None``: learned online);
    ``auto`` = the dataset's ``background/`` folder when it has one, else online; ``median``
    = :func:`footage_backgrounds`; ``config``: the scene's DetectorConfig overrides."""
    if source == "online":
        return None
    if source in ("dataset", "auto"):
        bgs = ds.backgrounds()
        if bgs is not None:
            return bgs
        if source == "dataset":
            raise ReplayError(f"{ds.root}: --background dataset needs a background/ folder")
        return None
    return footage_backgrounds(ds, ds.frames, max_frames, config)


def batch_background(ds: Dataset) -> BackgroundSource:
    """The batch choice for ``ds``: ``"dataset"`` when it has a ``background/`` folder,
    else ``"median"`` (the consensus of its frames). What ``auto`` meant before it became
    the live choice (online without the folder); the benches name it so that their rows
    keep the background they were taken with."""
    return "dataset" if (Path(ds.root) / "background").is_dir() else "median"


def default_scene_id(ds: Dataset) -> str:
    sid = re.sub(r"[^A-Za-z0-9_-]", "-", ds.root.resolve().name)[:64].strip("-")
    return sid or "replay"


def gt_views(ds: Dataset, frames: list[int]) -> dict[int, np.ndarray]:
    """Per annotated frame, (N,) int: in how many views each GT person has a box, in the
    order of :meth:`Dataset.ground_truth` (the ``gt_views`` of :func:`dchm.errors.error_split`)."""
    out: dict[int, np.ndarray] = {}
    for f in frames:
        g = ds.ground_truth(f)
        seen = [np.all(np.isfinite(b), axis=1) for b in g.boxes.values()]
        out[int(f)] = (np.sum(seen, axis=0).astype(np.int64) if seen
                       else np.zeros(len(g), np.int64))
    return out


def replay(ds: Dataset, backend: Backend, options: ReplayOptions | None = None,
           out: str | Path | None = None) -> ReplayResult:
    """Replay ``options.split`` of ``ds`` through ``backend``; write ``out`` (``frame x y``)."""
    from tqdm import tqdm

    opts = options or ReplayOptions()
    frames = ds.split(opts.split)
    if opts.max_frames is not None:
        frames = frames[: opts.max_frames]
    if not frames:
        raise ReplayError(f"{ds.root}: split {opts.split!r} has no frames")
    scene_id = opts.scene_id or default_scene_id(ds)
    backgrounds = (scene_backgrounds(ds, opts.background, opts.median_frames, opts.config)
                   if opts.segmenter == "background" else None)
    backend.register(scene_id, ds.calibration, backgrounds, opts)
    annotated = set(ds.annotated_frames)
    worst = _WorstMasks(opts.diagnosis if opts.plots is not None else 0)
    rows: list[tuple[float, float, float, float]] = []
    timings: list[dict[str, float]] = []
    failed: list[FrameFailure] = []
    bar = tqdm(frames, desc=f"replay {scene_id}", unit="frame", disable=not opts.progress)
    for frame in bar:
        for attempt in range(opts.retries + 1):
            t0 = time.perf_counter()
            try:
                dets, tm = backend.detect(scene_id, ds, frame, opts)
            except ReplayError:
                raise
            except Exception as exc:  # a failed frame: retry, then report
                log.warning("frame %d failed (try %d): %s", frame, attempt + 1, exc)
                if attempt == opts.retries:
                    failed.append(FrameFailure(frame, f"{type(exc).__name__}: {exc}"))
                continue
            tm = dict(tm)
            tm["client"] = (time.perf_counter() - t0) * 1000.0
            timings.append(tm)
            rows += [(float(frame), float(d["x"]), float(d["y"]), float(d["confidence"]))
                     for d in dets]
            if worst.n and frame in annotated:
                worst.offer(ds, frame, dets, getattr(backend, "last_masks", None))
            bar.set_postfix(people=len(dets))
            break
    bar.close()
    pred = np.array(rows, dtype=np.float64).reshape(-1, 4)
    if out is not None:
        write_points(out, pred[:, :3])
    scored = [f for f in frames if f in annotated]
    gt = ground_truth_rows(ds, scored) if scored else np.zeros((0, 3))
    metrics = evaluate_mod(gt, pred[:, :3], frames=scored) if scored else None
    errors = (error_split(gt, pred[:, :3], scored, ground=ds.calibration.ground,
                          gt_views=gt_views(ds, scored)) if scored else None)
    plots: list[Path] = []
    diagnosed: list[int] = []
    if opts.plots is not None:
        plots = _plots(ds, frames, gt, pred, opts, metrics)
        if errors is not None and opts.diagnosis > 0:
            diagnosed = errors.worst(opts.diagnosis)
            plots += [diagnosis_plot(ds, f, gt, pred, Path(opts.plots) / f"diag_{f:05d}.png",
                                     masks=worst.masks.get(f))
                      for f in diagnosed]
    return ReplayResult(scene_id, frames, pred, gt, metrics, timings, failed, plots, errors,
                        diagnosed)


class _WorstMasks:
    """The masks of the ``n`` worst frames seen so far, ranked as :meth:`ErrorSplit.worst`
    ranks them (most FP + FN first, then the lower frame number), so the frames that end up
    worst still have their masks when the replay is done, with at most ``n`` kept."""

    def __init__(self, n: int) -> None:
        self.n = max(0, int(n))
        self.masks: dict[int, dict[str, np.ndarray] | None] = {}
        self._key: dict[int, tuple[int, int]] = {}

    def offer(self, ds: Dataset, frame: int, dets: list[dict[str, Any]],
              masks: Mapping[str, np.ndarray] | None) -> None:
        pred = np.array([[d["x"], d["y"]] for d in dets], np.float64).reshape(-1, 2)
        _, fp, fn = frame_errors(ds.ground_truth(frame).positions, pred,
                                 frame=frame).per_frame[0]
        if fp + fn == 0:
            return
        self._key[frame] = (-(fp + fn), frame)
        self.masks[frame] = dict(masks) if masks else None
        if len(self._key) > self.n:
            drop = max(self._key, key=self._key.__getitem__)
            del self._key[drop], self.masks[drop]


def _causes(counts: Mapping[str, int]) -> str:
    parts = [f"{k} {v}" for k, v in counts.items() if v]
    return f" ({', '.join(parts)})" if parts else ""


def diagnosis_plot(ds: Dataset, frame: int, gt: np.ndarray, pred: np.ndarray, path: Path, *,
                   masks: Mapping[str, np.ndarray] | None = None,
                   label: str | None = None) -> Path:
    """The diagnosis picture of one frame (:func:`dchm.plotting.plot_diagnosis`).

    gt, pred: ``[frame, x, y, ...]`` rows, metres (this frame's are picked); masks: the
    detector's label images of this frame (``None``: tiles without masks); label: a title
    prefix. An annotated frame's title counts its false positives and misses by cause.
    """
    from dchm.imageio import read_image
    from dchm.plotting import plot_diagnosis

    images = {n: read_image(ds.image_path(n, frame)) for n in ds.calibration.names}
    g, p = gt[gt[:, 0] == frame, 1:3], pred[pred[:, 0] == frame, 1:3]
    title = f"{label + ': ' if label else ''}frame {frame}"
    if frame in set(ds.annotated_frames):
        one = frame_errors(g, p, frame=frame, ground=ds.calibration.ground,
                           gt_views=gt_views(ds, [frame]).get(frame))
        title += (f"; FP {sum(one.fp.values())}{_causes(one.fp)}, "
                  f"FN {sum(one.fn.values())}{_causes(one.fn)}")
    if masks is None:
        title += " (no masks)"
    return plot_diagnosis(images, ds.calibration, p, path, gt_xy=g, masks=masks, title=title)


def _plots(ds: Dataset, frames: list[int], gt: np.ndarray, pred: np.ndarray,
           opts: ReplayOptions, metrics: ModResult | None) -> list[Path]:
    from dchm.plotting import plot_bev

    assert opts.plots is not None
    folder = Path(opts.plots)
    folder.mkdir(parents=True, exist_ok=True)
    paths: list[Path] = []
    n = min(opts.plot_frames, len(frames))
    pick = sorted({frames[i] for i in np.linspace(0, len(frames) - 1, n).astype(int)}) if n else []
    for f in pick:
        p = folder / f"bev_{f:05d}.png"
        plot_bev(gt[gt[:, 0] == f], pred[pred[:, 0] == f, :3], ds.calibration.ground, p,
                 title=f"frame {f}", cameras=ds.calibration)
        paths.append(p)
    p = folder / "bev_all.png"
    title = f"{len(frames)} frames" + (f"; {metrics.summary()}" if metrics else "")
    plot_bev(gt, pred[:, :3], ds.calibration.ground, p, title=title, cameras=ds.calibration)
    paths.append(p)
    return paths
