"""Person segmentation per view: instance label images out (DESIGN.md step 2).

Every segmenter implements :class:`Segmenter`: ``segment(image, camera_name) -> labels``
with ``image`` a (H, W, 3) uint8 RGB view and ``labels`` a (H, W) int32 instance image
(0 = background, ids > 0). Merged people may share one blob; the 3D stages split them.

* :class:`BackgroundSegmenter` (default, no weights): a per-camera background model from
  empty frames (:meth:`~BackgroundSegmenter.fit`) or learned online (running median or
  MOG2), per-frame gain correction, brightness / chromaticity distortion so that cast
  shadows drop out while dark clothing stays, morphology, connected components.
* :class:`OnnxSegmenter` + :class:`YoloSegDecoder`: an Ultralytics YOLO-seg ONNX export.
* :class:`GivenSegmenter`: masks supplied with the request or read from a dataset.
"""

from __future__ import annotations

import logging
import threading
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Protocol, runtime_checkable

import cv2
import numpy as np

from .config import FusionConfig, SegmentationConfig
from .imageio import shrink_image

__all__ = [
    "SegmentationError",
    "Segmenter",
    "BackgroundSegmenter",
    "GivenSegmenter",
    "YoloSegDecoder",
    "OnnxSegmenter",
    "letterbox",
    "nms",
    "components",
    "noise_floor",
    "consensus_background",
    "ghost_labels",
    "edge_strength",
    "LearningState",
    "make_segmenter",
]

log = logging.getLogger(__name__)


class SegmentationError(ValueError):
    """A segmenter cannot segment this view (no background model, no mask, bad shape)."""


@runtime_checkable
class Segmenter(Protocol):
    """``segment((H, W, 3) uint8 RGB, camera_name) -> (H, W) int32 labels``."""

    def segment(self, image: np.ndarray, camera_name: str) -> np.ndarray: ...


def _check_rgb(image: np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(image)
    if a.ndim != 3 or a.shape[2] != 3 or a.dtype != np.uint8:
        raise SegmentationError(f"{name}: expected (H, W, 3) uint8 RGB, got {a.shape} {a.dtype}")
    return a


def _disk(radius: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))


def components(foreground: np.ndarray, min_area_px: int = 0) -> np.ndarray:
    """Connected components (8-connectivity) of a (H, W) bool mask -> (H, W) int32 labels
    numbered 1..n, blobs smaller than ``min_area_px`` pixels dropped."""
    fg = np.ascontiguousarray(foreground, dtype=np.uint8)
    n, lab, stats, _ = cv2.connectedComponentsWithStats(fg, connectivity=8, ltype=cv2.CV_32S)
    if n <= 1:
        return np.zeros(fg.shape, np.int32)
    keep = stats[:, cv2.CC_STAT_AREA] >= max(int(min_area_px), 1)
    keep[0] = False
    remap = np.zeros(n, np.int32)
    remap[keep] = np.arange(1, int(keep.sum()) + 1, dtype=np.int32)
    return remap[lab]


# -- background model ---------------------------------------------------------------------
class BackgroundSegmenter:
    """Background subtraction with shadow suppression, per camera, learned from the stream.

    The model of each camera is the per-pixel median of a time window: ``bg_history``
    samples, one taken every ``bg_sample_every`` frames (so the window spans
    ``bg_history * bg_sample_every`` frames; light that drifts over minutes is followed,
    people who walk through vanish), recomputed every ``bg_update_every`` frames.

    * **Seeding.** ``fit({name: RGB or [RGB, ...]})`` (empty frames, or a median of footage;
      a stack is reduced to its per-pixel median) fills the window with that image. With
      ``bg_adapt`` the window then keeps learning from the frames it is shown; without, a
      fitted camera is frozen. An unfitted camera starts from its first frame.
    * **Selective update.** :meth:`observe` pushes a sample with the pixels of the people
      found in it (dilated by ``bg_mask_dilation``) replaced by the current background, so a
      person who stands still for long is not learned into the background. What was judged
      not a person (a lit floor patch, a wall, see :mod:`dchm.plausibility`) is learned, and
      so is a pixel kept out of more than ``bg_max_masked`` samples in a row.
      The :class:`~dchm.pipeline.Detector` calls it with its final masks; used on its own,
      :meth:`segment` observes with its own foreground (``auto_observe``).

    The model is kept at the resolution it was given and resized (and cached) to the size of
    the frames it is asked to segment.

    Foreground test per pixel, after dividing the frame by its gain (median brightness ratio
    to the background): candidate if ``|I - B|`` exceeds the threshold (``fg_threshold``, or
    ``noise_k`` times the frame's median difference when larger); a candidate is a shadow
    or a change of light (background) when its chromaticity distortion ``|I - a B| / |B|`` is
    below ``shadow_chroma`` and its brightness ratio ``a = I.B / B.B`` lies in
    ``[shadow_low, shadow_high]``. Darker than ``shadow_low`` (dark clothing) stays.
    """

    def __init__(self, config: SegmentationConfig | None = None, *,
                 auto_observe: bool = True) -> None:
        self.config = config or SegmentationConfig()
        self.auto_observe = auto_observe
        self._bg: dict[str, np.ndarray] = {}            # float32 (H, W, 3), the model
        self._bg_sized: dict[tuple[str, int, int], _BgStats] = {}
        self._history: dict[str, deque[np.ndarray]] = {}
        self._frames_seen: dict[str, int] = {}
        self._since_update: dict[str, int] = {}
        self._masked_run: dict[str, np.ndarray] = {}    # consecutive samples kept out
        self._mog: dict[str, cv2.BackgroundSubtractor] = {}
        self._lock = threading.Lock()    # concurrent frame sets of one scene
        self._noise: dict[str, float] = {}     # running noise floor per camera
        self._noise_n: dict[str, int] = {}     # frames in it
        self._trust: dict[str, np.ndarray] = {}     # uint8 (h, w): frames seen as background
        self._kept: dict[str, deque[np.ndarray]] = {}   # online: bool (h, w) per sample
        self._box_cover: dict[str, float] = {}   # running share of people inside boxes
        self.fitted: set[str] = set()

    # model -----------------------------------------------------------------------------
    def fit(self, backgrounds: Mapping[str, np.ndarray | Sequence[np.ndarray]]
            ) -> BackgroundSegmenter:
        """Seed the background of each named camera from one frame (H, W, 3) uint8 RGB or
        several (a sequence or (T, H, W, 3) stack of footage, reduced by
        :func:`consensus_background` with ``bg_seed_tolerance``). Returns self."""
        for name, bg in backgrounds.items():
            arr = np.asarray(bg)
            if arr.ndim == 4:
                arr = consensus_background(arr, self.config.bg_seed_tolerance,
                                           max_candidates=self.config.bg_seed_candidates)
            arr = _check_rgb(arr, f"background {name!r}")
            self.set_background(name, arr)
            self._history[name] = deque([arr] * self.config.bg_history,
                                        maxlen=self.config.bg_history)
            self._frames_seen[name] = 0
            self._trust.pop(name, None)
            self.fitted.add(name)
        return self

    def seed(self, name: str, frame: np.ndarray, unknown: np.ndarray | None = None) -> None:
        """Start camera ``name``'s online model from its first frame (H, W, 3) uint8 RGB.

        unknown: optional (H, W) bool, the pixels whose background the frame does not show
        (people found in it, e.g. their person boxes): they are filled in from the pixels
        around them (OpenCV's Telea inpainting, radius ``bg_seed_inpaint`` pixels) and start
        untrusted, so a person standing in the first frame is foreground from the start
        instead of being learned as floor. A camera that already has a model is left alone.
        """
        frame = _check_rgb(frame, f"frame {name!r}")
        with self._lock:
            if name in self._bg:
                return
            cfg = self.config
            seed = frame
            trust = np.ones(frame.shape[:2], np.uint8)
            if unknown is not None and cfg.bg_seed_inpaint > 0:
                hole = np.asarray(unknown, bool)
                if hole.shape != frame.shape[:2]:
                    raise SegmentationError(f"seed {name!r}: unknown mask {hole.shape} does "
                                            f"not match the frame {frame.shape[:2]}")
                if hole.any():
                    seed = cv2.inpaint(frame, hole.astype(np.uint8), cfg.bg_seed_inpaint,
                                       cv2.INPAINT_TELEA)
                    trust[hole] = 0
            self._history[name] = deque([seed], maxlen=cfg.bg_history)
            self._kept[name] = deque([trust == 0], maxlen=cfg.bg_history)
            self.set_background(name, seed)
            self._frames_seen[name] = 0
            self._since_update[name] = 0
            self._trust[name] = trust

    def learning(self, names: Sequence[str]) -> LearningState:
        """The learning state of the cameras ``names`` (:class:`LearningState`)."""
        cfg = self.config
        with self._lock:
            trusted: dict[str, float] = {}
            for n in names:
                if n in self.fitted:
                    trusted[n] = 1.0
                elif n in self._trust:
                    trusted[n] = float(np.mean(self._trust[n] >= cfg.bg_trust_frames))
                else:
                    trusted[n] = 0.0
            seen = min((self._frames_seen.get(n, 0) for n in names), default=0)
            online = [n for n in names if n not in self.fitted]
        if not online:
            state = "ready" if cfg.bg_adapt else "fixed"
        elif seen >= cfg.bg_warmup and min(trusted[n] for n in online) >= cfg.bg_ready_trust:
            state = "ready"
        else:
            state = "warming_up"
        return LearningState(state, int(seen), int(cfg.bg_warmup), trusted)

    def set_background(self, name: str, background: np.ndarray) -> None:
        """Replace camera ``name``'s background with a (H, W, 3) RGB image."""
        self._bg[name] = np.asarray(background, np.float32)
        for key in [k for k in self._bg_sized if k[0] == name]:
            del self._bg_sized[key]

    def has_background(self, name: str) -> bool:
        return name in self._bg

    def background(self, name: str, height: int, width: int) -> np.ndarray:
        """Camera ``name``'s background at (height, width): (H, W, 3) float32 RGB 0-255."""
        return self._stats(name, height, width).B

    def _stats(self, name: str, height: int, width: int) -> _BgStats:
        if name not in self._bg:
            raise SegmentationError(f"camera {name!r}: no background model yet")
        key = (name, height, width)
        if key not in self._bg_sized:
            bg = self._bg[name]
            if bg.shape[:2] != (height, width):
                bg = shrink_image(bg, width, height)
            self._bg_sized[key] = _bg_stats(bg)
        return self._bg_sized[key]

    def learns(self, camera_name: str) -> bool:
        """Whether camera ``camera_name``'s model still learns from frames."""
        return camera_name not in self.fitted or self.config.bg_adapt

    def observe(self, frame: np.ndarray, camera_name: str,
                foreground: np.ndarray | None = None, *,
                people: np.ndarray | None = None) -> None:
        """Feed one frame (H, W, 3) uint8 RGB to camera ``camera_name``'s online model.

        foreground: optional (h, w) bool or labels (> 0) of the people found in the frame
        (any size; resized): those pixels, dilated by ``bg_mask_dilation``, take the
        current background's values in the sample, so people are not learned.
        people: optional (h, w) bool, where people are by another cue than the background
            model (person boxes): on an online camera's unseen pixels (never yet seen as
            background, such as the filled-in first-frame boxes) only these are kept out,
            so the floor there is learned as soon as nobody stands on it; elsewhere too once
            the boxes have covered ``bg_box_trust`` of the confirmed people
            (:meth:`note_box_coverage`).
        Frozen (fitted, ``bg_adapt`` off) cameras are left alone.
        """
        if not self.learns(camera_name):
            return
        frame = _check_rgb(frame, f"frame {camera_name!r}")
        with self._lock:
            if (foreground is not None and np.mean(np.asarray(foreground) > 0)
                    > self.config.bg_max_foreground) or self._blank(frame):
                return   # a covered, blanked or grey view: answered, not learned
            if (foreground is not None and camera_name not in self.fitted
                    and camera_name in self._bg and self.config.bg_method == "median"):
                foreground = self._online_update(frame, camera_name, foreground, people)
            self._observe(frame, camera_name, foreground)

    def _blank(self, frame: np.ndarray) -> bool:
        """Whether a (H, W, 3) frame is uniform (``bg_min_contrast``): a blanked feed."""
        return float(np.std(frame[::4, ::4])) < self.config.bg_min_contrast

    def learns_online(self, name: str) -> bool:
        """Whether camera ``name`` has an online model (no registered background)."""
        return name not in self.fitted

    def note_box_coverage(self, name: str, fraction: float) -> None:
        """Record that person boxes covered ``fraction`` of the confirmed people's pixels in
        camera ``name``'s frame (running mean, weight ``noise_smoothing``)."""
        old = self._box_cover.get(name)
        a = self.config.noise_smoothing
        self._box_cover[name] = fraction if old is None else (1 - a) * old + a * fraction

    def unseen_outside(self, name: str, people: np.ndarray) -> np.ndarray | None:
        """(H, W) bool: online camera ``name``'s pixels never yet seen as background (trust
        0) that no person box covers (``people``: (H, W) bool, the frame's boxes), while
        ``bg_unseen_boxes`` is on and its boxes are trusted (``bg_box_trust``); ``None``
        when there are no such pixels (or the rule does not apply)."""
        cfg = self.config
        with self._lock:
            trust = self._trust.get(name)
            pm = np.asarray(people, bool)
            if (not cfg.bg_unseen_boxes or name in self.fitted or trust is None
                    or trust.shape != pm.shape      # a resized stream: not yet re-seen
                    or not self.boxes_trusted(name)):
                return None
            out = (trust == 0) & ~pm
        return out if out.any() else None

    def boxes_trusted(self, name: str) -> bool:
        """Whether camera ``name``'s person boxes have covered ``bg_box_trust`` of the
        people its detections stood on (:meth:`note_box_coverage`)."""
        return self._box_cover.get(name, 0.0) >= self.config.bg_box_trust

    def _masked_limit(self, name: str, shape: tuple[int, ...]) -> int | np.ndarray:
        """How many samples in a row a pixel of camera ``name`` may be kept out before it is
        learned: ``bg_max_masked``, or per pixel ``bg_unseen_max_masked`` on the pixels never
        seen as background of an online view whose person boxes are not trusted."""
        cfg = self.config
        trust = self._trust.get(name)
        if (cfg.bg_unseen_max_masked <= 0 or name in self.fitted or trust is None
                or trust.shape != shape
                or self.boxes_trusted(name)):
            return cfg.bg_max_masked
        return np.where(trust == 0, min(cfg.bg_unseen_max_masked, cfg.bg_max_masked),
                        cfg.bg_max_masked)

    def untrusted(self, name: str, shape: tuple[int, int]) -> np.ndarray | None:
        """(H, W) bool at ``shape``: online camera ``name``'s pixels whose background has
        been seen (as background) in fewer than ``bg_trust_frames`` frames, the pixels whose
        foreground may still be the model's error; ``None`` for a fitted camera or one with
        no such pixels."""
        with self._lock:
            trust = self._trust.get(name)
            if name in self.fitted or trust is None:
                return None
            low = trust < self.config.bg_trust_frames
        if not low.any():
            return None
        if low.shape != tuple(shape):
            low = cv2.resize(low.astype(np.uint8), (shape[1], shape[0]),
                             interpolation=cv2.INTER_NEAREST) > 0
        return low

    def needs_people(self, name: str) -> bool:
        """Whether camera ``name`` is online with pixels never seen yet (then the
        :class:`~dchm.pipeline.Detector` finds person boxes for :meth:`observe`)."""
        trust = self._trust.get(name)
        return (name not in self.fitted and trust is not None
                and bool((trust == 0).any()))

    def ghosts(self, frame: np.ndarray, name: str, labels: np.ndarray) -> np.ndarray:
        """The ghost blobs of ``labels`` on online camera ``name``: label ids (K,) int32 of
        the blobs :func:`ghost_labels` calls ghosts against this camera's model (none on a
        fitted camera, or with ``bg_ghost_min_edge`` 0). frame: (H, W, 3) RGB at the
        labels' size."""
        lab = np.asarray(labels, np.int32)
        if (name in self.fitted or self.config.bg_ghost_min_edge <= 0 or name not in self._bg
                or not (lab > 0).any()):
            return np.zeros(0, np.int32)
        B = self._bg[name]
        if B.shape[:2] != lab.shape:
            B = shrink_image(B, lab.shape[1], lab.shape[0])
        if frame.shape[:2] != lab.shape:
            frame = shrink_image(frame, lab.shape[1], lab.shape[0])
        return ghost_labels(lab, _grey(frame), _grey(B), min_edge=self.config.bg_ghost_min_edge)

    def _online_update(self, frame: np.ndarray, name: str, foreground: np.ndarray,
                       people: np.ndarray | None = None) -> np.ndarray:
        """What an online camera learns before its sample is taken: ghosts are absorbed
        at once (their pixels written into the model and its whole window), the trust of
        the pixels seen as background grows. Returns the pixels to keep out of the sample
        (the foreground without its ghosts, or the person boxes where they are trusted)."""
        cfg = self.config
        lab = np.asarray(foreground)
        if lab.shape != frame.shape[:2]:
            lab = cv2.resize(lab.astype(np.int32), (frame.shape[1], frame.shape[0]),
                             interpolation=cv2.INTER_NEAREST)
        lab = lab.astype(np.int32, copy=False)
        fg = lab > 0
        B = self._bg[name]
        if B.shape != frame.shape:
            B = shrink_image(B, frame.shape[1], frame.shape[0])
        if fg.any():
            ghosts = self.ghosts(frame, name, lab)
            if ghosts.size:
                gm = np.isin(lab, ghosts)
                if cfg.bg_mask_dilation > 0:
                    gm = cv2.dilate(gm.astype(np.uint8), _disk(cfg.bg_mask_dilation)) > 0
                gm &= ~(fg & ~np.isin(lab, ghosts))     # not onto the real people beside
                B = B.copy()
                B[gm] = frame[gm]
                self.set_background(name, B)
                hist = self._history.get(name)
                kept = self._kept.get(name)
                if hist is not None:
                    for i, h in enumerate(hist):
                        if h.shape == frame.shape:
                            h = h.copy()
                            h[gm] = frame[gm]
                            hist[i] = h
                            if kept is not None and i < len(kept) and \
                                    kept[i].shape == gm.shape:
                                kept[i] = kept[i] & ~gm
                lab = np.where(np.isin(lab, ghosts), 0, lab)
                fg = lab > 0
        trust = self._trust.get(name)
        if trust is None or trust.shape != fg.shape:
            trust = np.ones(fg.shape, np.uint8)
        keep_out = fg
        if people is not None:
            pm = np.asarray(people, bool)
            if pm.shape != fg.shape:
                pm = cv2.resize(pm.astype(np.uint8), (fg.shape[1], fg.shape[0]),
                                interpolation=cv2.INTER_NEAREST) > 0
            trusted = self.boxes_trusted(name)
            seen = pm if trusted else fg
            # boxes alone keep people out where the model has never seen the floor and, in a
            # view's first bg_vote_frames frames while its boxes are not trusted, wherever
            # the floor is not yet trusted: there the model still holds the first frame
            early = not trusted and self._frames_seen.get(name, 0) < cfg.bg_vote_frames
            unsure = trust < cfg.bg_trust_frames if early else trust == 0
            keep_out = np.where(unsure, pm, seen)
        d = frame.astype(np.float32) - B
        calm = _chsum(cv2.multiply(d, d)) < cfg.fg_threshold ** 2
        grow = calm & ~keep_out
        trust = np.where(grow, np.minimum(trust.astype(np.int16) + 1, 255), trust)
        self._trust[name] = trust.astype(np.uint8)
        return keep_out

    def _observe(self, frame: np.ndarray, camera_name: str,
                 foreground: np.ndarray | None) -> None:
        cfg = self.config
        if cfg.bg_method == "mog2":
            mog = self._mog.get(camera_name)
            if mog is None:
                mog = cv2.createBackgroundSubtractorMOG2(history=cfg.bg_history,
                                                         detectShadows=True)
                self._mog[camera_name] = mog
            mog.apply(frame)
            self.set_background(camera_name, mog.getBackgroundImage())
            return
        seen = self._frames_seen.get(camera_name, 0)
        self._frames_seen[camera_name] = seen + 1
        hist = self._history.get(camera_name)
        if hist is None or camera_name not in self._bg:
            self._history[camera_name] = deque([frame], maxlen=cfg.bg_history)
            self.set_background(camera_name, frame)
            self._since_update[camera_name] = -(len(self._since_update) % cfg.bg_update_every)
            return
        warming = camera_name not in self.fitted and seen < cfg.bg_warmup
        every = 1 if warming else cfg.bg_sample_every
        if seen % every:
            return
        sample = frame
        if hist and hist[-1].shape != frame.shape:
            # seeded at another size (full-size empty frames, frames at processing size), or
            # a resized stream: the window moves to the size of the frames it now sees
            h, w = frame.shape[:2]
            for i in range(len(hist)):
                hist[i] = shrink_image(hist[i], w, h)
            self.set_background(camera_name, shrink_image(self._bg[camera_name], w, h))
            self._masked_run.pop(camera_name, None)
        if foreground is not None and camera_name in self._bg:
            fg = np.asarray(foreground)
            if fg.shape != frame.shape[:2]:
                fg = cv2.resize(fg.astype(np.uint8), (frame.shape[1], frame.shape[0]),
                                interpolation=cv2.INTER_NEAREST)
            fg = fg > 0
            if cfg.bg_mask_dilation > 0 and fg.any():
                fg = cv2.dilate(fg.astype(np.uint8), _disk(cfg.bg_mask_dilation)) > 0
            # a pixel kept out of too many samples in a row is learned all the same: what
            # stays "foreground" for minutes (a changed wall, a parked object) is scenery
            run = self._masked_run.get(camera_name)
            if run is None or run.shape != fg.shape:
                run = np.zeros(fg.shape, np.uint16)
            run = np.where(fg, np.minimum(run + 1, 65535), 0).astype(np.uint16)
            self._masked_run[camera_name] = run
            fg &= run <= self._masked_limit(camera_name, fg.shape)
            if fg.any() and camera_name in self.fitted:
                B = self._bg[camera_name]
                if B.shape != frame.shape:
                    B = shrink_image(B, frame.shape[1], frame.shape[0])
                sample = frame.copy()
                sample[fg] = np.clip(B[fg], 0, 255).astype(np.uint8)
            kept_out = fg
        else:
            kept_out = np.zeros(frame.shape[:2], bool)
        online = camera_name not in self.fitted
        if online:
            # an online window keeps its samples whole with what was kept out of each: the
            # median is taken over the pixels each sample saw, so floor seen once between
            # passers-by counts at once instead of fighting the old guess for half a window
            kept = self._kept.get(camera_name)
            if kept is None or len(kept) != len(hist) or (
                    kept and kept[-1].shape != kept_out.shape):
                kept = deque([np.zeros(kept_out.shape, bool) for _ in hist],
                             maxlen=cfg.bg_history)
            kept.append(kept_out)
            self._kept[camera_name] = kept
        hist.append(sample)
        n = self._since_update.get(camera_name, 0) + 1
        if warming or n >= max(1, cfg.bg_update_every // cfg.bg_sample_every):
            if online:
                self.set_background(camera_name, masked_median(
                    list(hist), list(self._kept[camera_name]), self._bg[camera_name],
                    cfg.bg_min_seen))
            else:
                self.set_background(camera_name, np.median(np.stack(hist), axis=0))
            n = 0
        self._since_update[camera_name] = n

    def update(self, frame: np.ndarray, camera_name: str) -> None:
        """Feed one frame with no foreground known (:meth:`observe` without a mask)."""
        self.observe(frame, camera_name)

    # segmentation ----------------------------------------------------------------------
    def foreground(self, image: np.ndarray, camera_name: str, *, learn: bool = True
                   ) -> np.ndarray:
        """(H, W, 3) uint8 RGB -> (H, W) bool foreground before morphology (a camera with
        no model yet starts one from this frame). learn: off, the frame leaves the running
        noise floor alone too (a frame set answered but not learned from)."""
        image = _check_rgb(image, f"image {camera_name!r}")
        if camera_name not in self._bg:
            self.observe(image, camera_name)
        h, w = image.shape[:2]
        st = self._stats(camera_name, h, w)
        seeded_now = camera_name not in self.fitted and self._frames_seen.get(camera_name, 0) == 0
        level = noise_floor(image, st) if learn and not self._blank(image) else float("nan")
        if np.isfinite(level) and not seeded_now:
            # (a model seeded from this very frame says nothing of the camera's noise); the
            # first frames are averaged evenly, then the running mean takes over
            n = self._noise_n.get(camera_name, 0) + 1
            self._noise_n[camera_name] = n
            old = self._noise.get(camera_name)
            a = self.config.noise_smoothing
            if camera_name not in self.fitted:
                a = max(a, 1.0 / n)
            self._noise[camera_name] = level if old is None else (1.0 - a) * old + a * level
        return foreground_mask(image, st, self.config)

    def noise_floor(self) -> float:
        """Median over the cameras of each one's running noise floor (RGB units, see
        :func:`noise_floor`); NaN before any frame was segmented."""
        return float(np.median(list(self._noise.values()))) if self._noise else float("nan")

    def segment(self, image: np.ndarray, camera_name: str) -> np.ndarray:
        """(H, W, 3) uint8 RGB -> (H, W) int32 instance labels (connected components).

        With ``auto_observe`` the frame then feeds the online model, its own foreground
        kept out of the sample."""
        labels = clean_foreground(self.foreground(image, camera_name), self.config)
        if self.auto_observe:
            self.observe(image, camera_name, labels)
        return labels


@dataclass(frozen=True)
class LearningState:
    """How far a scene's background model has learned its site.

    state: ``"warming_up"`` (an online model that has seen fewer than ``frames_needed``
        frame sets, or a view with less than ``bg_ready_trust`` of its pixels trusted: its
        answers may miss people or hold ghosts), ``"ready"``, or ``"fixed"`` (registered
        backgrounds that do not adapt).
    frames_seen: frame sets learned from (the fewest over the cameras).
    frames_needed: ``bg_warmup``.
    trusted: per camera, the fraction of its pixels whose background has been seen (as
        background) in at least ``bg_trust_frames`` frames (1.0 for registered backgrounds).
    """

    state: Literal["warming_up", "ready", "fixed"]
    frames_seen: int
    frames_needed: int
    trusted: dict[str, float]

    def to_dict(self) -> dict[str, Any]:
        return {"state": self.state, "frames_seen": self.frames_seen,
                "frames_needed": self.frames_needed,
                "trusted": {k: round(v, 4) for k, v in self.trusted.items()}}


_BIG = np.float32(1e6)


def masked_median(samples: Sequence[np.ndarray], kept_out: Sequence[np.ndarray],
                  fallback: np.ndarray, min_seen: int = 1) -> np.ndarray:
    """Per-pixel median of ``samples`` over the samples that saw each pixel.

    samples: T x (H, W, 3) uint8 RGB; kept_out: T x (H, W) bool, the pixels each sample did
    not see (people). A pixel fewer than ``min_seen`` samples saw keeps ``fallback``
    ((H, W, 3) float; one frame in which a person detector missed a standing person does
    not make them floor). The kept-out
    values are replaced by +-1e6 in turn along time, so they cancel in one ``np.median``
    (with an odd count the result is off by half a rank). Returns (H, W, 3) float32.
    """
    S = np.stack(samples).astype(np.float32)
    M = np.stack(kept_out)
    if not M.any():
        return np.median(S, axis=0)
    sign = np.where(np.cumsum(M, axis=0, dtype=np.int32) % 2 == 1, _BIG, -_BIG)
    S = np.where(M[..., None], sign[..., None], S)
    med = np.median(S, axis=0)
    unseen = (~M).sum(axis=0) < max(1, min(int(min_seen), len(M)))
    if unseen.any():
        fb = np.asarray(fallback, np.float32)
        if fb.shape != med.shape:
            fb = shrink_image(fb, med.shape[1], med.shape[0])
        med[unseen] = fb[unseen]
    return np.clip(med, 0, 255)


def _grey(rgb: np.ndarray) -> np.ndarray:
    """(H, W, 3) RGB (uint8 or float) -> (H, W) float32 grey."""
    a = np.asarray(rgb)
    if a.dtype != np.uint8:
        a = np.clip(a, 0, 255).astype(np.uint8)
    return cv2.cvtColor(a, cv2.COLOR_RGB2GRAY).astype(np.float32)


def edge_strength(grey: np.ndarray) -> np.ndarray:
    """(H, W) float32 grey -> (H, W) float32 gradient magnitude (Sobel, 3 x 3)."""
    gx = cv2.Sobel(grey, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(grey, cv2.CV_32F, 0, 1, ksize=3)
    return cv2.magnitude(gx, gy)


def ghost_labels(labels: np.ndarray, frame_grey: np.ndarray, background_grey: np.ndarray,
                 *, min_edge: float = 12.0) -> np.ndarray:
    """The blobs of ``labels`` that are not people but mistakes of the background model.

    A person's outline is a new edge: the frame has it and the background has not. A ghost
    (floor where the model still holds a person who has since walked off) has its outline in
    the background and none in the frame; a patch of changed light, a filled-in floor the
    model guessed wrong or a reflection keeps the background's own texture. Per blob, the
    mean over its boundary (a 1-px band on each side) of ``max(0, |grad frame| - |grad
    background|)`` (Sobel magnitude, grey levels) is its new-outline strength; a blob below
    ``min_edge`` is a ghost. On terrace-dev's cold start (online from frame 2000) 12 caught
    half of the blob area outside every annotated person's box and 0.14 % of the area inside.

    labels: (H, W) int labels (0 = none). frame_grey, background_grey: (H, W) float32 grey.
    Returns the ghost label ids, (K,) int32.
    """
    lab = np.asarray(labels, np.int32)
    if not (lab > 0).any():
        return np.zeros(0, np.int32)
    k = np.ones((3, 3), np.uint8)
    grown = cv2.dilate(lab.astype(np.float32), k).astype(np.int32)
    inner = cv2.erode(np.where(lab > 0, lab, np.iinfo(np.int32).max).astype(np.float32), k)
    band_lab = np.where(lab > 0, lab, grown)
    edge = ((lab > 0) & (inner.astype(np.int64) != lab)) | ((lab == 0) & (grown > 0))
    ids = band_lab[edge]
    if ids.size == 0:
        return np.zeros(0, np.int32)
    n = int(lab.max()) + 1
    new = np.maximum(edge_strength(frame_grey) - edge_strength(background_grey), 0.0)
    count = np.bincount(ids, minlength=n).astype(np.float64)
    total = np.bincount(ids, weights=new[edge], minlength=n)
    ghost = (count > 0) & (total < min_edge * count)
    ghost[0] = False
    return np.nonzero(ghost)[0].astype(np.int32)


_ONES3 = np.ones((1, 3), np.float32)


def _chsum(a: np.ndarray) -> np.ndarray:
    """(H, W, 3) float32 -> (H, W) float32 channel sum (OpenCV, vectorised)."""
    return cv2.transform(a, _ONES3)


@dataclass
class _BgStats:
    """Per-background constants of :func:`foreground_mask` (computed once per size)."""

    B: np.ndarray          # (H, W, 3) float32
    BB: np.ndarray         # (H, W) |B|^2 + 1
    norm2: np.ndarray      # (H, W) max(|B|, 40)^2, chromaticity normaliser
    gain_idx: np.ndarray   # flat indices of bright background pixels for the gain
    lum: np.ndarray        # (K,) their brightness sums


def _bg_stats(background: np.ndarray) -> _BgStats:
    B = np.ascontiguousarray(background, np.float32)
    BB = _chsum(cv2.multiply(B, B)) + 1.0
    norm2 = np.maximum(BB, 1600.0)
    lum = _chsum(B).reshape(-1)
    step = max(1, lum.size // 20000)
    idx = np.arange(0, lum.size, step)
    idx = idx[lum[idx] > 30.0]
    return _BgStats(B, BB, norm2, idx, lum[idx])


def noise_floor(image: np.ndarray, background: np.ndarray | _BgStats) -> float:
    """A frame's noise floor: the median colour distance ``|I / g - B|`` (RGB 0-255 units,
    after the gain correction) over sampled bright background pixels. Most of a frame is
    background, so this is what sensor noise, compression and drifting light leave: about
    1 on clean renders, 5-15 on real 360x288 JPEG footage. NaN when too few pixels."""
    st = background if isinstance(background, _BgStats) else _bg_stats(background)
    if st.gain_idx.size <= 100 or st.B.shape != image.shape:
        return float("nan")
    I = image.reshape(-1, 3)[st.gain_idx].astype(np.float32)
    B = st.B.reshape(-1, 3)[st.gain_idx]
    lum = I.sum(axis=1)
    gain = float(np.median(lum / st.lum))
    if not (np.isfinite(gain) and gain > 0.05):
        gain = 1.0
    return float(np.median(np.sqrt(((I / gain - B) ** 2).sum(axis=1))))


def consensus_background(stack: np.ndarray | Sequence[np.ndarray], tolerance: float = 15.0,
                         *, max_candidates: int = 12,
                         work_side: int = FusionConfig.max_side) -> np.ndarray:
    """The empty site from footage: per pixel, the colour most samples agree on.

    A per-pixel median needs the background in more than half of the samples; in a crowd
    (the MultiviewX sample: 20 people in 10 frames) or where people stand still (Terrace)
    it is not, and the median then returns a blend of people. Here each pixel takes the
    largest group of samples within ``tolerance`` of one of them (people in different
    frames wear different colours, the floor keeps its own) and returns that group's mean,
    so the background only needs to be the most common colour.

    The anchor of each group is one of ``max_candidates`` evenly spaced samples. The work
    is done on frames scaled so that their longest side is ``work_side`` pixels (the
    detector's processing resolution, ``FusionConfig.max_side``, at which the background
    is used) and the result is scaled back, which keeps a 25-frame seed at a second or two
    per camera.

    stack: (T, H, W, 3) uint8 RGB frames (or a sequence of them). tolerance: RGB distance
    (0-255 units) within which two samples agree. Returns (H, W, 3) uint8 RGB.
    """
    S = np.asarray(stack)
    if S.ndim != 4 or S.shape[-1] != 3 or S.shape[0] == 0:
        raise SegmentationError(f"consensus_background: expected a (T, H, W, 3) stack, got "
                                f"shape {S.shape}")
    T, H, W = S.shape[:3]
    if T <= 2:
        return np.median(S, axis=0).astype(np.uint8)
    s = min(1.0, work_side / max(H, W))
    w, h = max(1, int(round(W * s))), max(1, int(round(H * s)))
    small = (np.stack([shrink_image(f, w, h) for f in S])
             if (w, h) != (W, H) else S).astype(np.float32)
    t2 = float(tolerance) ** 2
    best = np.zeros((h, w), np.int64)
    best_n = np.full((h, w), -1, np.int32)
    for i in np.unique(np.linspace(0, T - 1, min(T, max_candidates)).astype(int)):
        d = small - small[i]
        n = ((d * d).sum(axis=-1) < t2).sum(axis=0, dtype=np.int32)
        better = n > best_n
        best[better] = i
        best_n[better] = n[better]
    ref = np.take_along_axis(small, best[None, :, :, None], axis=0)[0]
    d = small - ref
    close = ((d * d).sum(axis=-1) < t2)[..., None]
    mean = (small * close).sum(axis=0) / np.maximum(close.sum(axis=0), 1)
    out = np.clip(np.rint(mean), 0, 255).astype(np.uint8)
    if (w, h) != (W, H):
        out = cv2.resize(out, (W, H), interpolation=cv2.INTER_LINEAR)
    return out


def foreground_mask(image: np.ndarray, background: np.ndarray | _BgStats,
                    config: SegmentationConfig) -> np.ndarray:
    """Pixelwise foreground test with gain correction and shadow suppression.

    With ``g`` the frame's gain (median brightness ratio to the background over bright
    background pixels) and ``I' = I / g``: candidate if ``|I' - B| > t`` with
    ``t = max(fg_threshold, noise_k * median |I' - B|)`` (the median over sampled pixels is
    the frame's noise floor: near 1 on clean renders, 5-15 on real 360x288 JPEG footage);
    brightness ratio ``a = I'.B / B.B``; chromaticity distortion
    ``|I' - a B| / max(|B|, 40)``; a shadow is a candidate with low distortion and ``a`` in the
    shadow band.

    Parameters
    ----------
    image: (H, W, 3) uint8 RGB frame.
    background: (H, W, 3) float RGB background, 0-255 (or its precomputed statistics).

    Returns
    -------
    (H, W) bool, True = foreground (shadows and exposure changes removed).
    """
    st = background if isinstance(background, _BgStats) else _bg_stats(background)
    if st.B.shape != image.shape:
        raise SegmentationError(f"background shape {st.B.shape} != image shape {image.shape}")
    I = image.astype(np.float32)
    II = _chsum(cv2.multiply(I, I))
    IB = _chsum(cv2.multiply(I, st.B))
    if config.gain_correction and st.gain_idx.size > 100:
        lum_i = _chsum(I).reshape(-1)[st.gain_idx]
        gain = float(np.median(lum_i / st.lum))
        if np.isfinite(gain) and gain > 0.05:
            II /= gain * gain
            IB /= gain
    BB = st.BB
    diff2 = II - 2.0 * IB + (BB - 1.0)
    thr = config.fg_threshold
    if config.noise_k > 0 and st.gain_idx.size > 100:
        # the frame's own difference level: sensor noise, JPEG, drifting light (most pixels
        # of a frame are background, so the median difference is the noise floor)
        level = float(np.sqrt(max(np.median(diff2.reshape(-1)[st.gain_idx]), 0.0)))
        thr = max(thr, config.noise_k * level)
    cand = diff2 > thr ** 2
    alpha = IB / BB
    cd2 = (II - IB * alpha) / st.norm2
    shadow = (cd2 < config.shadow_chroma ** 2) & (alpha >= config.shadow_low) & (
        alpha <= config.shadow_high)
    return cand & ~shadow


def clean_foreground(fg: np.ndarray, config: SegmentationConfig) -> np.ndarray:
    """Morphological open + close, then connected components with the minimum area.

    (H, W) bool -> (H, W) int32 labels."""
    m = fg.astype(np.uint8)
    if config.open_radius > 0:
        m = cv2.morphologyEx(m, cv2.MORPH_OPEN, _disk(config.open_radius))
    if config.close_radius > 0:
        m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, _disk(config.close_radius))
    min_px = int(round(config.min_area * fg.shape[0] * fg.shape[1]))
    return components(m > 0, min_px)


# -- given masks --------------------------------------------------------------------------
class GivenSegmenter:
    """Masks supplied from outside (a request, a dataset's ground-truth masks).

    ``set_masks({name: labels})`` before each frame set; :meth:`segment` returns the mask of
    that camera, resized (nearest) to the image when sizes differ. Values are kept as given
    (synthetic GT masks carry personID + 1)."""

    def __init__(self, masks: Mapping[str, np.ndarray] | None = None) -> None:
        self.masks: dict[str, np.ndarray] = dict(masks or {})

    def set_masks(self, masks: Mapping[str, np.ndarray]) -> None:
        self.masks = dict(masks)

    def segment(self, image: np.ndarray, camera_name: str) -> np.ndarray:
        if camera_name not in self.masks:
            raise SegmentationError(f"camera {camera_name!r}: no mask given")
        return resize_labels(self.masks[camera_name], image.shape[0], image.shape[1],
                             f"mask {camera_name!r}")


def resize_labels(labels: np.ndarray, height: int, width: int, name: str = "labels"
                  ) -> np.ndarray:
    """(h, w) integer labels -> (height, width) int32 by nearest neighbour."""
    lab = np.asarray(labels)
    if lab.ndim == 3 and lab.shape[2] == 1:
        lab = lab[..., 0]
    if lab.ndim != 2:
        raise SegmentationError(f"{name}: expected a (H, W) label image, got shape {lab.shape}")
    if not np.issubdtype(lab.dtype, np.integer):
        if lab.dtype == bool:
            lab = lab.astype(np.int32)
        else:
            raise SegmentationError(f"{name}: expected integer labels, got {lab.dtype}")
    lab = lab.astype(np.int32, copy=False)
    if lab.shape != (height, width):
        lab = cv2.resize(lab, (width, height), interpolation=cv2.INTER_NEAREST)
    return lab


# -- YOLO-seg ONNX ------------------------------------------------------------------------
@dataclass(frozen=True)
class Letterbox:
    """How an image was fitted into the network input: ``x_in = x * scale + pad_x``."""

    scale: float
    pad_x: float
    pad_y: float
    width: int       # original image size
    height: int


def letterbox(image: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, Letterbox]:
    """Fit an RGB image into ``size = (H, W)`` keeping its aspect (Ultralytics letterbox,
    grey 114 padding, centred). Returns (1, 3, H, W) float32 in [0, 1] and the transform."""
    ih, iw = image.shape[:2]
    H, W = size
    s = min(H / ih, W / iw)
    nw, nh = int(round(iw * s)), int(round(ih * s))
    px, py = (W - nw) / 2.0, (H - nh) / 2.0
    canvas = np.full((H, W, 3), 114, np.uint8)
    x0, y0 = int(round(px - 0.1)), int(round(py - 0.1))
    canvas[y0:y0 + nh, x0:x0 + nw] = cv2.resize(image, (nw, nh), interpolation=cv2.INTER_LINEAR)
    blob = canvas.transpose(2, 0, 1)[None].astype(np.float32) / 255.0
    return blob, Letterbox(s, float(x0), float(y0), iw, ih)


def nms(boxes: np.ndarray, scores: np.ndarray, iou_threshold: float) -> np.ndarray:
    """Greedy non-maximum suppression.

    boxes: (N, 4) x1, y1, x2, y2; scores: (N,). Returns kept indices, best first."""
    order = np.argsort(-scores, kind="stable")
    x1, y1, x2, y2 = boxes.T
    area = np.maximum(x2 - x1, 0) * np.maximum(y2 - y1, 0)
    keep: list[int] = []
    while order.size:
        i = int(order[0])
        keep.append(i)
        rest = order[1:]
        iw = np.maximum(np.minimum(x2[i], x2[rest]) - np.maximum(x1[i], x1[rest]), 0)
        ih = np.maximum(np.minimum(y2[i], y2[rest]) - np.maximum(y1[i], y1[rest]), 0)
        inter = iw * ih
        iou = inter / np.maximum(area[i] + area[rest] - inter, 1e-9)
        order = rest[iou <= iou_threshold]
    return np.asarray(keep, dtype=np.int64)


class YoloSegDecoder:
    """Decode an Ultralytics YOLO-seg ONNX export to a person instance label image.

    Layout: ``output0`` (1, 4 + nc + nm, A): per anchor the box (cx, cy, w, h) in input
    pixels, ``nc`` class scores (already sigmoid) and ``nm`` mask coefficients;
    ``output1`` (1, nm, mh, mw) prototype masks over the whole input. Only class
    ``person_class`` is kept, and only where it is the anchor's best class.
    """

    def __init__(self, num_classes: int = 80, *, person_class: int = 0, conf: float = 0.25,
                 iou: float = 0.7, mask_threshold: float = 0.5, max_det: int = 300) -> None:
        self.num_classes = num_classes
        self.person_class = person_class
        self.conf = conf
        self.iou = iou
        self.mask_threshold = mask_threshold
        self.max_det = max_det

    def decode(self, output0: np.ndarray, output1: np.ndarray, lb: Letterbox,
               input_size: tuple[int, int]) -> np.ndarray:
        """-> (lb.height, lb.width) int32 labels, 1 = best-scoring person.

        input_size: the network input (H, W) in pixels."""
        o0 = np.asarray(output0, np.float32)
        protos = np.asarray(output1, np.float32)
        if o0.ndim != 3 or o0.shape[0] != 1 or protos.ndim != 4 or protos.shape[0] != 1:
            raise SegmentationError(f"YOLO-seg outputs: expected (1, 4+nc+nm, A) and "
                                    f"(1, nm, mh, mw), got {o0.shape} and {protos.shape}")
        nm, mh, mw = protos.shape[1:]
        nc = self.num_classes
        if o0.shape[1] != 4 + nc + nm:
            raise SegmentationError(f"YOLO-seg output0: expected {4 + nc + nm} rows "
                                    f"(4 + {nc} classes + {nm} coefficients), got {o0.shape[1]}")
        pred = o0[0].T                                    # (A, 4 + nc + nm)
        cls = pred[:, 4:4 + nc]
        score = cls[:, self.person_class]
        ok = (score > self.conf) & (cls.argmax(axis=1) == self.person_class)
        labels = np.zeros((lb.height, lb.width), np.int32)
        if not ok.any():
            return labels
        pred, score = pred[ok], score[ok]
        cx, cy, bw, bh = pred[:, 0], pred[:, 1], pred[:, 2], pred[:, 3]
        boxes = np.stack([cx - bw / 2, cy - bh / 2, cx + bw / 2, cy + bh / 2], axis=1)
        keep = nms(boxes, score, self.iou)[: self.max_det]
        boxes, score, coef = boxes[keep], score[keep], pred[keep, 4 + nc:]
        logits = coef @ protos[0].reshape(nm, -1)
        masks = (1.0 / (1.0 + np.exp(-logits))).reshape(-1, mh, mw)
        H, W = input_size
        sx, sy = mw / W, mh / H
        # Paint the weakest first so the best-scoring person wins overlaps.
        for rank in range(len(keep) - 1, -1, -1):
            m = masks[rank]
            x1, y1, x2, y2 = boxes[rank]
            yy, xx = np.mgrid[0:mh, 0:mw]
            inside = ((xx + 0.5) >= x1 * sx) & ((xx + 0.5) <= x2 * sx) & (
                (yy + 0.5) >= y1 * sy) & ((yy + 0.5) <= y2 * sy)
            m = np.where(inside, m, 0.0).astype(np.float32)
            m_in = cv2.resize(m, (W, H), interpolation=cv2.INTER_LINEAR)
            # undo the letterbox: crop the padded region, resize to the image
            nw = int(round(lb.width * lb.scale))
            nh = int(round(lb.height * lb.scale))
            x0, y0 = int(lb.pad_x), int(lb.pad_y)
            crop = m_in[y0:y0 + nh, x0:x0 + nw]
            if crop.size == 0:
                continue
            full = cv2.resize(crop, (lb.width, lb.height), interpolation=cv2.INTER_LINEAR)
            labels[full > self.mask_threshold] = rank + 1
        return labels


class OnnxSegmenter:
    """A YOLO-seg ONNX model run with onnxruntime + :class:`YoloSegDecoder`."""

    def __init__(self, model_path: str | Path, config: SegmentationConfig | None = None,
                 *, num_classes: int | None = None) -> None:
        import onnxruntime as ort

        cfg = config or SegmentationConfig()
        path = Path(model_path)
        if not path.is_file():
            raise SegmentationError(f"segmentation model not found: {path}")
        so = ort.SessionOptions()
        so.intra_op_num_threads = 2
        from .onnxrt import providers

        self.session = ort.InferenceSession(str(path), so, providers=providers())
        inp = self.session.get_inputs()[0]
        self.input_name = inp.name
        shape = inp.shape
        self.input_size = (int(shape[2]) if isinstance(shape[2], int) else 640,
                           int(shape[3]) if isinstance(shape[3], int) else 640)
        outs = self.session.get_outputs()
        if len(outs) < 2:
            raise SegmentationError(f"{path.name}: expected 2 outputs (YOLO-seg), got {len(outs)}")
        self.output_names = [o.name for o in outs[:2]]
        if num_classes is None:
            rows, nm = outs[0].shape[1], outs[1].shape[1]
            num_classes = (rows - 4 - nm) if isinstance(rows, int) and isinstance(nm, int) else 80
        self.decoder = YoloSegDecoder(num_classes, conf=cfg.onnx_conf, iou=cfg.onnx_iou,
                                      mask_threshold=cfg.onnx_mask_threshold)

    def segment(self, image: np.ndarray, camera_name: str) -> np.ndarray:
        image = _check_rgb(image, f"image {camera_name!r}")
        blob, lb = letterbox(image, self.input_size)
        o0, o1 = self.session.run(self.output_names, {self.input_name: blob})
        return self.decoder.decode(o0, o1, lb, self.input_size)


def make_segmenter(config: SegmentationConfig) -> Segmenter:
    """The segmenter ``config.kind`` names (a background one starts unfitted)."""
    if config.kind == "background":
        return BackgroundSegmenter(config)
    if config.kind == "onnx":
        assert config.onnx_model is not None  # checked by the config
        return OnnxSegmenter(config.onnx_model, config)
    return GivenSegmenter()
