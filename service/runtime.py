"""What the service loads once and shares between requests.

* :class:`Runtime`: settings, the ONNX depth model (loaded in the app's lifespan), the
  scene store, a detector cache per scene revision, and admission control.
* :class:`Admission`: a bounded in-flight counter (``workers + max_queue``; beyond it the
  request is refused with 503 before its body is read) plus a capacity limiter that runs at
  most ``workers`` detections at once in worker threads, so the event loop stays free.
* :class:`ModelRegistry`: the model folder; each model loaded once (by name, never by
  path), checked against its card, shared by every scene that names it.
* :func:`build_detector`: the one place that knows how to turn a scene's choices into a
  :class:`dchm.pipeline.Detector` (the seam to the detector core).
"""

from __future__ import annotations

import hashlib
import json
import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import anyio
import anyio.to_thread
import numpy as np

from dchm.calibration import Calibration
from dchm.models import ModelNameError, available_models, card_task, model_file

from .core.config import Settings
from .errors import CapacityFull, ServiceInputError, UnknownModel
from .learning import LearningOrder, LearnRequest, Verdict
from .persistence import open_store
from .state import SceneState, SceneStore
from .validation import scene_memory_bytes

if TYPE_CHECKING:
    from dchm.pipeline import Detection, Detector

__all__ = [
    "Admission",
    "ModelInfo",
    "ModelLoadError",
    "ModelRegistry",
    "Runtime",
    "ServiceInputError",
    "DetectionOutput",
    "Prepared",
    "decode_factors",
    "reduced_calibration",
    "detector_config",
    "build_detector",
    "detector_learns",
    "run_detector",
    "preload_person_boxes",
    "load_model",
]

log = logging.getLogger(__name__)
T = TypeVar("T")


# -- admission control ---------------------------------------------------------------------
class Admission:
    """Bounded admission: at most ``workers`` detections run, ``max_queue`` more wait.

    :meth:`try_enter` is called (by the request-limits middleware) before the request body
    is read; it returns ``False`` when ``workers + max_queue`` requests are already in flight,
    and the caller answers 503 with ``Retry-After``. Every successful ``try_enter`` must be
    paired with one :meth:`leave`. Thread-safe (tests may hold a slot from another thread).
    """

    def __init__(self, workers: int, max_queue: int) -> None:
        if workers < 1 or max_queue < 0:
            raise ValueError(f"admission: need workers >= 1 and max_queue >= 0, got "
                             f"{workers}, {max_queue}")
        self.workers = int(workers)
        self.max_queue = int(max_queue)
        self._lock = threading.Lock()
        self._in_flight = 0
        self._running = 0
        self._refused = 0
        self._served = 0
        self._reading = 0
        self._limiter: anyio.CapacityLimiter | None = None

    @property
    def capacity(self) -> int:
        return self.workers + self.max_queue

    def try_enter(self) -> bool:
        with self._lock:
            if self._in_flight >= self.capacity:
                self._refused += 1
                return False
            self._in_flight += 1
            return True

    def leave(self) -> None:
        with self._lock:
            if self._in_flight <= 0:
                raise RuntimeError("admission: leave() without try_enter()")
            self._in_flight -= 1

    def reading_enter(self, limit: int | None = None) -> bool:
        """A request body starts being read (before admission; no slot held). ``False``
        (and nothing counted) when ``limit`` bodies are already being read."""
        with self._lock:
            if limit is not None and self._reading >= limit:
                self._refused += 1
                return False
            self._reading += 1
            return True

    def reading_leave(self) -> None:
        with self._lock:
            self._reading -= 1

    @property
    def ready(self) -> bool:
        """Whether a request would be admitted now."""
        with self._lock:
            return self._in_flight < self.capacity

    async def run(self, fn: Callable[..., T], *args: Any) -> tuple[T, float]:
        """Run ``fn(*args)`` in a worker thread once one of ``workers`` is free.

        Returns ``(result, queue_ms)``: the result and how long it waited for a worker.
        """
        if self._limiter is None:  # created on the event loop that uses it
            self._limiter = anyio.CapacityLimiter(self.workers)
        t0 = time.perf_counter()
        waited: list[float] = []

        def call() -> T:
            waited.append((time.perf_counter() - t0) * 1000.0)
            with self._lock:
                self._running += 1
            try:
                return fn(*args)
            finally:
                with self._lock:
                    self._running -= 1
                    self._served += 1

        result = await anyio.to_thread.run_sync(call, limiter=self._limiter)
        return result, waited[0]

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return {
                "workers": self.workers,
                "max_queue": self.max_queue,
                "in_flight": self._in_flight,
                "running": self._running,
                "waiting": max(0, self._in_flight - self._running),
                "served": self._served,
                "refused": self._refused,
                "reading": self._reading,
            }


# -- the depth model -----------------------------------------------------------------------
@dataclass(frozen=True)
class ModelInfo:
    """The loaded ONNX depth model: its path, its card's name and a card summary."""

    path: str
    name: str
    card: dict[str, Any]
    provider: Any = field(repr=False, compare=False, default=None)

    def summary(self) -> dict[str, Any]:
        keys = ("name", "format_version", "input_size", "output", "extra_channels",
                "architecture", "parameters", "metrics")
        return {k: self.card[k] for k in keys if k in self.card}


class ModelLoadError(ValueError):
    """A model file that cannot serve: unreadable, not ONNX, or not matching its card."""


def _check_against_card(provider: Any, path: Path) -> None:
    """The network's input must be (1, 3 + len(extra_channels), H, W) with the card's
    ``input_size``, and one run on zeros must give a finite (1, 1, H, W) depth."""
    card = provider.card
    inputs = provider.session.get_inputs()
    shape = list(inputs[0].shape) if inputs else []
    h, w = (int(v) for v in card["input_size"])
    channels = 3 + len(card["extra_channels"])
    if len(shape) != 4:
        raise ModelLoadError(f"{path.name}: network input has shape {shape}, expected "
                             f"(1, {channels}, {h}, {w})")
    for axis, want, what in ((1, channels, "channels (3 + extra_channels of the card)"),
                             (2, h, "height (card input_size)"),
                             (3, w, "width (card input_size)")):
        if isinstance(shape[axis], int) and shape[axis] != want:
            raise ModelLoadError(f"{path.name}: network input has {shape[axis]} {what.split()[0]}"
                                 f" but the card says {want} {what}")
    x = np.zeros((1, channels, h, w), dtype=np.float32)
    (y,) = provider.session.run([provider.output_name], {provider.input_name: x})
    if y.ndim != 4 or y.shape[1] != 1 or not np.isfinite(y).all():
        raise ModelLoadError(f"{path.name}: network output on a test input has shape "
                             f"{tuple(y.shape)} or non-finite values; expected (1, 1, H, W)")


def load_model(path: Path) -> ModelInfo:
    """Load the ONNX depth model at ``path`` (its card ``<stem>.json`` beside it), once,
    and check it against its card (input channels and size, one test run).

    Raises ``FileNotFoundError`` when it is missing and :class:`ModelLoadError` (one line,
    naming the file) when it cannot serve.
    """
    from dchm.depth import OnnxDepth

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"depth model not found: {path}")
    try:
        provider = OnnxDepth(path)
        _check_against_card(provider, path)
    except ModelLoadError:
        raise
    except Exception as exc:  # onnxruntime raises its own types for corrupt files
        first = str(exc).strip().splitlines()[0][:300] if str(exc).strip() else ""
        raise ModelLoadError(f"depth model {path} cannot be loaded: "
                             f"{type(exc).__name__}: {first}") from None
    return ModelInfo(str(path), provider.name, dict(provider.card), provider)


class ModelRegistry:
    """The model folder: models chosen by name, each loaded once and shared.

    ``default`` is the model scenes get when they name none (``Settings.model_path`` or
    the folder's first model), loaded at start-up. Others load on first use by a scene;
    a name that is malformed or not in the folder is :class:`UnknownModel` (422) and
    opens nothing.
    """

    def __init__(self, folder: Path, default: ModelInfo | None = None) -> None:
        self.folder = Path(folder)
        self.default = default
        self._loaded: dict[str, ModelInfo] = {}
        self._lock = threading.Lock()
        if default is not None:
            self._loaded[Path(default.path).stem] = default

    def available(self, task: str | None = None) -> list[str]:
        """Model names of the folder; ``task``: only those whose card names it."""
        names = available_models(self.folder)
        if task is None:
            return names
        return [n for n in names if card_task(self.folder / f"{n}.json") == task]

    def _file(self, name: str, task: str, field: str) -> Path:
        """The ONNX file of a model of ``task`` (its card says so), or :class:`UnknownModel`
        naming ``field``; nothing is loaded."""
        try:
            path = model_file(self.folder, name)
        except ModelNameError as exc:
            raise UnknownModel(f"field {field!r}: {exc}") from None
        got = card_task(path.with_suffix(".json"))
        if got != task:
            raise UnknownModel(f"field {field!r}: model {name!r} is a {got or 'unreadable'} "
                               f"model, not a {task} model; {task} models of the folder: "
                               f"{self.available(task)}")
        return path

    def loaded(self) -> dict[str, ModelInfo]:
        with self._lock:
            return dict(self._loaded)

    def get(self, name: str | None) -> ModelInfo | None:
        """The model named ``name`` (``None``: the default), loading it once."""
        if name is None:
            return self.default
        path = self._file(name, "depth", "depth_model")
        with self._lock:
            info = self._loaded.get(name)
            if info is None:
                try:
                    info = load_model(path)
                except (ModelLoadError, FileNotFoundError) as exc:
                    raise UnknownModel(f"field 'depth_model': {exc}") from None
                self._loaded[name] = info
            return info

    def segmentation_file(self, name: str) -> Path:
        """An ONNX segmentation model of the folder by name (``<name>.onnx``, its card
        naming ``"task": "segmentation"``)."""
        return self._file(name, "segmentation", "segmentation_model")


# -- the seam to the detector core ---------------------------------------------------------
@dataclass
class DetectionOutput:
    """The detector's detections (:class:`dchm.pipeline.Detection`, the one detection type
    until the JSON edge), its per-stage milliseconds, and the label image it segmented per
    view (processing resolution; empty when the detector returns none). The routes send no
    masks; :class:`service.replay.LocalBackend` keeps them for diagnosis pictures."""

    detections: list[Detection]
    timings_ms: dict[str, float]
    masks: dict[str, np.ndarray] = field(default_factory=dict)
    #: the background model's learning state after this frame set
    #: (:meth:`dchm.segmentation.LearningState.to_dict`), ``None`` for segmenters that do
    #: not learn
    learning: dict[str, Any] | None = None
    #: whether this frame set was learned from, and why not (:data:`service.learning.NotLearned`)
    learned: bool = False
    not_learned: str | None = None


def detector_config(config: Mapping[str, Any] | None, *, segmenter: str, depth: str,
                    method: str, model: ModelInfo | None,
                    segmentation_model: str | None = None) -> Any:
    """The :class:`dchm.config.DetectorConfig` for a scene: JSON overrides + the choices.

    Raises :class:`ServiceInputError` naming the bad field.
    """
    from dchm.config import DetectorConfig

    if config is not None and not isinstance(config, Mapping):
        raise ServiceInputError(f"config: expected a JSON object, got {type(config).__name__}")
    try:
        cfg = DetectorConfig.from_dict(dict(config or {}))
        depth_over: dict[str, Any] = {"kind": depth}
        if depth == "onnx":
            if model is None:
                raise ServiceInputError(
                    "depth 'onnx' asked for but no ONNX depth model is loaded; use depth "
                    "'cardboard' or start the service with --model")
            depth_over["model_path"] = model.path
        seg_over: dict[str, Any] = {"kind": segmenter}
        if segmenter == "onnx":
            if segmentation_model is None:
                raise ServiceInputError("segmenter 'onnx' needs a 'segmentation_model' field "
                                        "naming a model of the service's model folder")
            seg_over["onnx_model"] = segmentation_model
        return cfg.replace(method=method, segmentation=seg_over, depth=depth_over)
    except ServiceInputError:
        raise
    except (TypeError, ValueError, OverflowError) as exc:
        raise ServiceInputError(f"config: {exc}") from None


def preload_person_boxes() -> str | None:
    """Load the shipped person-box detector once for the process (the detectors of every
    scene share it, :func:`dchm.person_boxes.shared_person_boxes`; ``box_feet`` uses it on
    noisy footage). Returns its name, or ``None`` with a warning when it cannot be loaded
    (detection then keeps the masks' feet)."""
    from dchm.person_boxes import PersonBoxError, shared_person_boxes

    try:
        det = shared_person_boxes()
    except PersonBoxError as exc:
        log.warning("person boxes unavailable, box feet off: %s", exc)
        return None
    log.info("loaded person-box model %s (%s)", det.name, det.path)
    return det.name


def build_detector(
    calibration: Calibration,
    *,
    segmenter: str,
    depth: str,
    method: str,
    backgrounds: Mapping[str, np.ndarray] | None,
    config: Mapping[str, Any] | None,
    model: ModelInfo | None,
    segmentation_model: str | None = None,
) -> Detector:
    """A ready :class:`dchm.pipeline.Detector` for these choices (the seam to the core).

    ``segmentation_model``: the path of an ONNX segmentation model the runtime resolved
    from the model folder (segmenter ``onnx``). Raises :class:`ServiceInputError` when the
    choice cannot be served (``onnx`` depth without a loaded model, an unknown
    DetectorConfig field, ...).
    """
    from dchm.pipeline import Detector
    from dchm.segmentation import BackgroundSegmenter

    cfg = detector_config(config, segmenter=segmenter, depth=depth, method=method, model=model,
                          segmentation_model=segmentation_model)
    try:
        seg = None
        if segmenter == "background":
            seg = BackgroundSegmenter(cfg.segmentation)
            if backgrounds:
                seg.fit(dict(backgrounds))
        provider = model.provider if (depth == "onnx" and model is not None) else None
        return Detector(calibration, config=cfg, segmenter=seg, depth=provider)
    except (TypeError, ValueError, OverflowError) as exc:
        raise ServiceInputError(f"detector: {exc}") from None


def run_detector(detector: Detector, images: Mapping[str, np.ndarray],
                 masks: Mapping[str, np.ndarray] | None,
                 depths: Mapping[str, np.ndarray] | None,
                 lock: threading.Lock | None = None, *,
                 request: LearnRequest | None = None,
                 order: LearningOrder | None = None) -> DetectionOutput:
    """Call ``detector.detect`` (under ``lock`` if given) and return plain data.

    ``lock`` is the scene's (``None`` when its detector does not learn): the order check of
    ``request`` against ``order`` (:mod:`service.learning`), the detection and the record
    of the learned key happen under it as one step. A frame set that is not to be learned
    from (older, a repeat, ``learn=false``) is detected with ``learn=False``.

    A frame set the detector refuses (:class:`dchm.pipeline.FrameSetError`) becomes a
    :class:`ServiceInputError`.
    """
    from dchm.pipeline import FrameSetError

    order = order or LearningOrder()
    learns = masks is None and detector_learns(detector)

    def call() -> tuple[Any, Verdict]:
        verdict = order.judge(request, learns=learns)
        if verdict.learn:
            res = detector.detect(dict(images), masks=masks, depths=depths)
            order.commit(request)
        else:  # (detectors that do not learn need not know the keyword)
            kw = {"learn": False} if learns else {}
            res = detector.detect(dict(images), masks=masks, depths=depths, **kw)
        return res, verdict

    try:
        if lock is not None:
            with lock:
                res, verdict = call()
        else:
            res, verdict = call()
    except FrameSetError as exc:
        raise ServiceInputError(str(exc)) from None
    state = getattr(res, "learning", None)
    return DetectionOutput(list(res.detections),
                           {str(k): float(v) for k, v in res.timings_ms.items()},
                           dict(getattr(res, "masks", None) or {}),
                           state.to_dict() if state is not None else None,
                           verdict.learn, verdict.reason)


def detector_learns(detector: Any) -> bool:
    """Whether ``detector.detect`` learns from the frame sets it is given: a background
    segmenter with a camera that is online or adapts (``bg_adapt``)."""
    from dchm.segmentation import BackgroundSegmenter

    seg = getattr(detector, "segmenter", None)
    return isinstance(seg, BackgroundSegmenter) and any(
        seg.learns(n) for n in getattr(detector, "names", ()))


def calibration_key(calibration: Calibration) -> str:
    """A stable hash of a calibration's JSON (ad-hoc detector cache key)."""
    text = json.dumps(calibration.to_dict(), sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


#: Decode-time reductions tried, largest first (JPEG DCT scaling in OpenCV).
DECODE_FACTORS = (8, 4, 2)


def decode_factors(calibration: Calibration, cfg: Any) -> dict[str, int]:
    """Per camera, how much smaller than calibrated its views may be decoded, losslessly
    for the detector.

    The detector scales every view to ``cfg.fusion.max_side`` (and its ID render to
    ``cfg.matching.render_max_side``) anyway, so a 1920 x 1080 view decoded at half size
    (960 x 540) reaches the same processing cameras. A factor ``f`` is used when it divides
    the image size and both processing sizes computed from the reduced image equal those of
    the full one. ``cfg``: a :class:`dchm.config.DetectorConfig`.
    """
    from dchm.pipeline import processing_size

    out: dict[str, int] = {}
    sides = (cfg.fusion.max_side, cfg.matching.render_max_side)
    for cam in calibration.cameras:
        out[cam.name] = 1
        full = [processing_size(cam.width, cam.height, m) for m in sides]
        for f in DECODE_FACTORS:
            if cam.width % f or cam.height % f:
                continue
            w, h = cam.width // f, cam.height // f
            if all(processing_size(w, h, m) == fs for m, fs in zip(sides, full, strict=True)):
                out[cam.name] = f
                break
    return out


def reduced_calibration(calibration: Calibration, factors: Mapping[str, int]) -> Calibration:
    """The calibration of views decoded at ``1 / factors[name]`` (intrinsics scaled)."""
    if all(f == 1 for f in factors.values()):
        return calibration
    cams = tuple(c if factors.get(c.name, 1) == 1 else
                 c.resized(c.width // factors[c.name], c.height // factors[c.name])
                 for c in calibration.cameras)
    return Calibration(cams, calibration.ground, dict(calibration.meta))


# -- the runtime ----------------------------------------------------------------------------
@dataclass
class Prepared:
    """A detector ready for requests.

    detector: built on the calibration reduced by ``factors``; factors: camera -> decode
    the views at ``1 / factor`` (see :func:`decode_factors`); lock: held around ``detect``
    when the detector learns per request (an online background model), ``None`` when
    ``detect`` is a pure function and may run in several threads; revision: the scene's.
    """

    detector: Detector
    factors: dict[str, int]
    lock: threading.Lock | None
    revision: int = 0
    model: str | None = None  # the depth model's name when ONNX depth serves it
    #: the last learned order key per clock (:mod:`service.learning`), used under ``lock``
    order: LearningOrder = field(default_factory=LearningOrder)


def _needs_lock(segmenter: str, depth: str,
                backgrounds: Mapping[str, np.ndarray] | None, adapt: bool = True) -> bool:
    """Whether ``detect`` changes the detector's state, so calls must not overlap.

    A background segmenter learns from every frame set it is not told to skip: an online
    one (no registered frames) always, one with registered frames while ``adapt``
    (``segmentation.bg_adapt``, the default) lets it follow the light. Masks and depths
    travel with each ``detect`` call; given masks and YOLO-seg learn nothing.
    """
    return segmenter == "background" and (not backgrounds or adapt)


class Runtime:
    """Everything loaded once per process and handed to routes through a dependency.

    models: the model folder (:class:`ModelRegistry`); store: per-scene state; admission:
    the detection (and registration) slots; a detector cache per scene revision and a
    small LRU of ad-hoc detectors; the memory those detectors keep, estimated before they
    are built and bounded by ``max_scene_mb`` / ``max_total_scene_mb``.
    """

    #: Ad-hoc (calibration-part) detectors kept, least recently used dropped first.
    ADHOC_CACHE = 8

    def __init__(self, settings: Settings, model: ModelInfo | None = None,
                 store: SceneStore | None = None, model_error: str | None = None,
                 detector_factory: Callable[..., Any] | None = None,
                 models: ModelRegistry | None = None) -> None:
        self.settings = settings
        #: ``build_detector`` unless replaced (same keyword signature).
        self.detector_factory = detector_factory or build_detector
        self.models = models or ModelRegistry(settings.resolved_model_dir(), model)
        if model is not None and self.models.default is None:
            self.models.default = model
        self.model_error = model_error
        #: name of the person-box model preloaded by :meth:`start` (``None``: not loaded
        #: yet; detectors then load it at first need)
        self.person_boxes: str | None = None
        self.store: SceneStore = store if store is not None else \
            open_store(settings.state_dir, settings.max_scenes)
        self.admission = Admission(settings.workers, settings.max_queue)
        self._detectors: dict[str, Prepared] = {}
        self._adhoc: OrderedDict[str, Prepared] = OrderedDict()
        self._memory: dict[str, int] = {}  # "scene:<id>" / "adhoc:<key>" -> bytes kept
        self._lock = threading.Lock()
        self.started = time.time()

    @property
    def model(self) -> ModelInfo | None:
        """The default depth model (scenes that name none), or ``None``."""
        return self.models.default

    @classmethod
    def start(cls, settings: Settings) -> Runtime:
        """Load the default depth model (``model_path`` or the model folder's first), once.

        A model that is missing or cannot serve raises (``FileNotFoundError``,
        :class:`ModelLoadError`): ``dchm serve`` prints it as one line and exits 2.
        """
        model = None
        path = settings.resolved_model_path()
        if path is not None:
            model = load_model(path)
            log.info("loaded depth model %s (%s)", model.name, path)
        runtime = cls(settings, model)
        log.info("model folder %s: %s", runtime.models.folder, runtime.models.available())
        if len(runtime.store):
            log.info("scenes restored from %s: %s", settings.state_dir, runtime.restore())
        runtime.person_boxes = preload_person_boxes()
        return runtime

    @property
    def depth_default(self) -> str:
        """The depth provider used when a scene does not choose one."""
        d = self.settings.depth_default
        return "cardboard" if d == "onnx" and self.model is None else d

    def resolve_depth(self, depth: str | None, depth_model: str | None = None) -> str:
        if depth is None:
            return "onnx" if depth_model is not None else self.depth_default
        if depth == "onnx" and self.model is None and depth_model is None:
            raise ServiceInputError("depth 'onnx' asked for but no ONNX depth model is loaded; "
                                    "use depth 'cardboard', name a model of the model folder "
                                    "in 'depth_model', or start the service with --model")
        if depth != "onnx" and depth_model is not None:
            raise ServiceInputError(f"field 'depth_model' needs depth 'onnx', got {depth!r}")
        return depth

    # -- memory -----------------------------------------------------------------------
    def memory_bytes(self) -> int:
        with self._lock:
            return sum(self._memory.values())

    def _reserve(self, key: str, calibration: Calibration, cfg: Any, backgrounds: bool) -> None:
        """Count what a detector for ``key`` will keep, or refuse before building it."""
        need = scene_memory_bytes(calibration, backgrounds=backgrounds,
                                  bg_history=int(cfg.segmentation.bg_history),
                                  max_side=int(cfg.fusion.max_side))
        mib = 1024 * 1024
        if need > self.settings.max_scene_mb * mib:
            raise ServiceInputError(
                f"this scene would keep about {need / mib:.0f} MiB (background frames and "
                f"history), more than the limit of {self.settings.max_scene_mb:g} MiB "
                "(setting max_scene_mb)")
        with self._lock:
            others = sum(v for k, v in self._memory.items() if k != key)
            if others + need > self.settings.max_total_scene_mb * mib:
                raise CapacityFull(
                    f"scene memory budget full: {others / mib:.0f} MiB kept + {need / mib:.0f} "
                    f"MiB > {self.settings.max_total_scene_mb:g} MiB (setting "
                    "max_total_scene_mb); delete a scene first")
            self._memory[key] = need

    # -- detectors --------------------------------------------------------------------
    def _build(self, calibration: Calibration, *, segmenter: str, depth: str, method: str,
               backgrounds: Mapping[str, np.ndarray] | None,
               config: Mapping[str, Any] | None, revision: int = 0,
               depth_model: str | None = None, segmentation_model: str | None = None,
               memory_key: str | None = None) -> Prepared:
        model = self.models.get(depth_model) if depth == "onnx" else None
        seg_path = (str(self.models.segmentation_file(segmentation_model))
                    if segmenter == "onnx" and segmentation_model else None)
        cfg = detector_config(config, segmenter=segmenter, depth=depth, method=method,
                              model=model, segmentation_model=seg_path)
        if memory_key is not None:
            self._reserve(memory_key, calibration, cfg, bool(backgrounds))
        factors = {c.name: 1 for c in calibration.cameras}
        if self.settings.reduced_decode:
            factors = decode_factors(calibration, cfg)
        kw: dict[str, Any] = {}
        if seg_path is not None:
            kw["segmentation_model"] = seg_path
        try:
            det = self.detector_factory(reduced_calibration(calibration, factors),
                                        segmenter=segmenter, depth=depth, method=method,
                                        backgrounds=backgrounds, config=config, model=model,
                                        **kw)
        except BaseException:
            if memory_key is not None:
                with self._lock:
                    self._memory.pop(memory_key, None)
            raise
        adapt = bool(cfg.segmentation.bg_adapt)
        lock = threading.Lock() if _needs_lock(segmenter, depth, backgrounds, adapt) else None
        return Prepared(det, factors, lock, revision, model.name if model else None)

    def _build_scene(self, scene: SceneState, memory_key: str | None = None) -> Prepared:
        return self._build(scene.calibration, segmenter=scene.segmenter, depth=scene.depth,
                           method=scene.method, backgrounds=scene.backgrounds,
                           config=scene.config, revision=scene.revision,
                           depth_model=scene.depth_model,
                           segmentation_model=scene.segmentation_model,
                           memory_key=memory_key)

    def register(self, scene: SceneState) -> SceneState:
        """Build the scene's detector (so a bad choice fails now, with 422, and memory is
        counted before anything is kept), then store it."""
        key = f"scene:{scene.scene_id}"
        with self._lock:
            previous = self._memory.pop(key, None)
        try:
            prepared = self._build_scene(scene, memory_key=key)
            stored = self.store.put(scene)
        except BaseException:
            with self._lock:
                self._memory.pop(key, None)
                if previous is not None:
                    self._memory[key] = previous
            raise
        prepared.revision = stored.revision
        with self._lock:
            self._detectors[stored.scene_id] = prepared
        return stored

    def restore(self) -> list[str]:
        """Build the detectors of the scenes the store brought back (a restart), counting
        their memory as a registration would; a scene that cannot be built now (its model
        gone) is logged and built, or refused, at first use. Returns the scenes built."""
        built = []
        for sid in self.store.ids():
            scene = self.store.get(sid)
            if scene is None:
                continue
            try:
                prepared = self._build_scene(scene, memory_key=f"scene:{sid}")
            except Exception as exc:  # noqa: BLE001 - one bad scene must not stop the start
                log.warning("stored scene %s not rebuilt: %s", sid, exc)
                continue
            with self._lock:
                self._detectors[sid] = prepared
            built.append(sid)
        return built

    def detector_for(self, scene: SceneState) -> Prepared:
        """The scene's detector, built on first use and cached per scene revision."""
        with self._lock:
            cached = self._detectors.get(scene.scene_id)
            if cached is not None and cached.revision == scene.revision:
                return cached
        prepared = self._build_scene(scene)
        with self._lock:
            self._detectors[scene.scene_id] = prepared
        return prepared

    def learning_state(self, scene: SceneState) -> dict[str, Any] | None:
        """The scene's learning state now (:meth:`dchm.segmentation.LearningState.to_dict`)
        from its prepared detector, or, before one is built, what it starts with
        (``warming_up`` with 0 frames seen online; ``ready`` / ``fixed`` with registered
        backgrounds). ``None`` for segmenters that do not learn (given masks, YOLO-seg)."""
        with self._lock:
            prepared = self._detectors.get(scene.scene_id)
        if prepared is not None and prepared.revision == scene.revision:
            fn = getattr(prepared.detector, "learning", None)
            state = fn() if callable(fn) else None
            return state.to_dict() if state is not None else None
        if scene.segmenter != "background":
            return None
        from dchm.config import DetectorConfig
        from dchm.segmentation import LearningState

        try:
            seg = DetectorConfig.from_dict(dict(scene.config or {})).segmentation
        except (TypeError, ValueError):
            return None
        names = scene.calibration.names
        if scene.backgrounds:
            return LearningState("ready" if seg.bg_adapt else "fixed", 0, int(seg.bg_warmup),
                                 dict.fromkeys(names, 1.0)).to_dict()
        return LearningState("warming_up", 0, int(seg.bg_warmup),
                             dict.fromkeys(names, 0.0)).to_dict()

    def learned_keys(self, scene_id: str) -> dict[str, float]:
        """Clock -> the last learned order key of the scene's detector (empty before any)."""
        with self._lock:
            prepared = self._detectors.get(scene_id)
        return prepared.order.snapshot() if prepared is not None else {}

    def adhoc_detector(self, calibration: Calibration, *, segmenter: str, depth: str,
                       method: str, backgrounds: Mapping[str, np.ndarray] | None,
                       depth_model: str | None = None) -> Prepared:
        """A detector for a request that carries its own calibration (no scene state).

        Cached by (calibration hash, choices) when no background frames come with the
        request, so repeated requests skip the set-up (and an online background model
        learns across them); with background parts it is built fresh, since the request
        is then a pure function of its parts. Cached ones count against the memory budget.
        """
        if backgrounds:
            return self._build(calibration, segmenter=segmenter, depth=depth, method=method,
                               backgrounds=backgrounds, config=None, depth_model=depth_model)
        key = f"{calibration_key(calibration)}:{segmenter}:{depth}:{method}:{depth_model}"
        with self._lock:
            cached = self._adhoc.get(key)
            if cached is not None:
                self._adhoc.move_to_end(key)
                return cached
            while len(self._adhoc) >= self.ADHOC_CACHE:
                old, _ = self._adhoc.popitem(last=False)
                self._memory.pop(f"adhoc:{old}", None)
        prepared = self._build(calibration, segmenter=segmenter, depth=depth, method=method,
                               backgrounds=None, config=None, depth_model=depth_model,
                               memory_key=f"adhoc:{key}")
        with self._lock:
            self._adhoc[key] = prepared
            while len(self._adhoc) > self.ADHOC_CACHE:
                old, _ = self._adhoc.popitem(last=False)
                self._memory.pop(f"adhoc:{old}", None)
        return prepared

    def forget(self, scene_id: str) -> None:
        with self._lock:
            self._detectors.pop(scene_id, None)
            self._memory.pop(f"scene:{scene_id}", None)
