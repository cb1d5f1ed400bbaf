"""Detector settings: one dataclass per stage, composed in :class:`DetectorConfig`.

Every threshold of the inference pipeline (the 8 steps of docs/ARCHITECTURE.md, "The
pipeline") is a named field here, with its unit and the paper's default where the paper
gives one (``tau_vis = 0.05``).
Validation happens in one place per dataclass (``__post_init__``) and raises
:class:`ConfigError` naming the field. ``DetectorConfig.from_dict`` / ``to_dict`` give the
JSON form the service stores with a registered scene; unknown keys are an error.

Resolutions: the pipeline works on each view scaled so that its longest side is
``FusionConfig.max_side`` pixels ("processing resolution"); the matching renderer works at a
coarser ``MatchingConfig.render_max_side``. Pixel-valued fields below are at the resolution
named in their comment.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

__all__ = [
    "ConfigError",
    "SegmentationConfig",
    "DepthConfig",
    "FusionConfig",
    "MatchingConfig",
    "ClusteringConfig",
    "FootpointConfig",
    "PlausibilityConfig",
    "NoisyFootageConfig",
    "BoxFeetConfig",
    "DetectorConfig",
]


class ConfigError(ValueError):
    """A setting is out of range or of the wrong type; the message names the field."""


def _num(obj: Any, name: str, lo: float | None = None, hi: float | None = None, *,
         lo_open: bool = False, integer: bool = False) -> None:
    v = getattr(obj, name)
    where = f"{type(obj).__name__}.{name}"
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ConfigError(f"{where}: expected a number, got {v!r}")
    if integer and int(v) != v:
        raise ConfigError(f"{where}: expected an integer, got {v!r}")
    if not math.isfinite(float(v)):
        raise ConfigError(f"{where}: must be finite, got {v!r}")
    if lo is not None and (v < lo or (lo_open and v == lo)):
        raise ConfigError(f"{where}: must be {'>' if lo_open else '>='} {lo}, got {v!r}")
    if hi is not None and v > hi:
        raise ConfigError(f"{where}: must be <= {hi}, got {v!r}")
    object.__setattr__(obj, name, int(v) if integer else float(v))


def _choice(obj: Any, name: str, options: tuple[str, ...]) -> None:
    v = getattr(obj, name)
    if v not in options:
        raise ConfigError(
            f"{type(obj).__name__}.{name}: expected one of {list(options)}, got {v!r}")


@dataclass(frozen=True)
class SegmentationConfig:
    """Person segmentation per view (pipeline step 2).

    kind: ``"background"`` (default, no weights), ``"onnx"`` (YOLO-seg export) or
        ``"given"`` (masks supplied with the request / read from a dataset).
    bg_method: the online background model: ``"median"`` (median of a time window of
        samples, :class:`dchm.segmentation.BackgroundSegmenter`) or ``"mog2"`` (OpenCV).
    bg_history: samples in the window (MOG2: its history, frames).
    bg_sample_every: one sample is taken every this many frames, so the window spans
        ``bg_history * bg_sample_every`` frames (100 by default: at 1 frame set / s, light
        that changes over minutes is followed, a person standing for a minute is not learned).
    bg_update_every: recompute the median every this many frames (cameras are staggered).
    bg_adapt: backgrounds given at registration (empty frames, a median of footage) only
        seed the window, which goes on learning from the stream; off = frozen.
    bg_mask_dilation: pixels of the people found in a frame, dilated by this radius
        (pixels at processing resolution), are kept out of its sample (selective update).
    bg_max_masked: a pixel kept out of more than this many samples in a row is learned all
        the same (15 samples = 60 frames by default: a person standing for a minute at
        1 frame set / s stays foreground; a changed wall does not stay for ever).
    bg_unseen_max_masked: on an online view whose person boxes are not trusted
        (``bg_box_trust``), a pixel never yet seen as background (trust 0) kept out of more
        than this many samples in a row is learned all the same (samples; 0 = only
        ``bg_max_masked``). No box vouches for a person there, and foreground that stays on
        floor never seen is most often a ghost of the first frame that touches someone
        beside it (one blob, so the ghost test cannot take it): on the synthetic cold-start
        preset one such ghost gave 25 of its 37 false positives until ``bg_max_masked`` ran
        out. Views with trusted boxes (terrace-dev) are left alone.
    bg_seed_tolerance: a background seeded from footage (a stack of frames, as ``dchm
        replay`` and training register a site without empty frames) takes per pixel the
        colour most frames agree on within this RGB distance
        (:func:`dchm.segmentation.consensus_background`, our addition; a median needs the
        floor in more than half of the frames, which crowds and people who stand still
        break).
    bg_seed_candidates: that consensus is anchored on at most this many evenly spaced
        frames (frames; more is slower, 12 covers a 25-frame seed).
    bg_warmup: an online model (no registered background) is ``warming_up`` for its first
        this many frame sets: it takes a sample from every frame (not every
        ``bg_sample_every``) and recomputes its median after each (frame sets).
    bg_trust_frames: a pixel's background is trusted once the pixel has been seen as
        background (colour within ``fg_threshold`` of the model, not inside a person) in
        this many frames (frames; the ``trusted`` fraction of the learning state).
    bg_ready_trust: the state turns ``ready`` after the warm-up once every view has at
        least this fraction of its pixels trusted (unitless, [0, 1]).
    bg_min_seen: an online model's median at a pixel counts only once at least this many of
        its samples saw the pixel (were not kept out there); until then the pixel keeps its
        model (samples).
    bg_max_foreground: a learning view (online, or registered with ``bg_adapt``) whose
        foreground covers more than this fraction of the image is answered but not learned
        from (a covered, blanked or grey camera).
    bg_min_contrast: nor is a view whose pixel values' standard deviation is below this
        (RGB units, 0-255): a uniform frame is a blanked feed, never the site.
    bg_seed_boxes: the first frame of an online camera is its seed with the person boxes
        found in it (:mod:`dchm.person_boxes`, the shipped model) filled in from around
        them, so that people standing in view from the start are foreground at once.
    bg_box_trust: on an online camera whose person boxes have covered at least this
        fraction of the pixels of the people its detections stood on (a running mean: the
        box detector's recall on this site, measured without labels), the boxes alone keep
        people out of the samples, and foreground away from every person (light on glass, a
        reflection) is learned; below it, every foreground blob is kept out (unitless).
    bg_box_pad: person boxes mark people for an online background (the seed's filled-in
        pixels, the pixels kept out of its samples) grown by this many pixels on each side
        (pixels at processing resolution).
    bg_unseen_boxes: on an online camera whose person boxes are trusted (``bg_box_trust``),
        foreground on pixels never yet seen as background (the seed's filled-in boxes,
        trust 0) counts for detection only inside a person box of the frame: the filled-in
        guess is wrong where a group keeps the floor hidden, and what differs from it away
        from every person is not one. The model still learns from the whole blob.
    bg_unseen_box_width: for that rule each box is narrowed to this fraction of its width
        about its centre (unitless, (0, 1]; no ``bg_box_pad``): a person fills the middle of
        their box, and the wrong guess differs from the frame over the whole box, which
        made box-wide blobs and detections beside the person.
    bg_search_crops: on online cameras whose person boxes are not trusted
        (``bg_box_trust``: the box detector misses most people there, as on renders or in
        crowds of small people), the blobs holding pixels not yet trusted (seen as
        background in fewer than ``bg_trust_frames`` frames: the seed's filled-in boxes,
        and floor where someone the seed boxes missed stood in the first frame) are
        searched for people in crops around them, at most this many crops per frame set,
        blobs with the most such pixels first (one box-detector run each; 0 = off). A blob
        a box is found in keeps, of its untrusted pixels, only those inside the box
        narrowed to ``bg_unseen_box_width`` (the rest is the seed's wrong filled-in floor or
        a ghost of the first frame merged with a passer-by, which put detections beside
        people and on empty floor); blobs with no box are left as they are, and the
        background still learns the whole blob. Searched at ``bg_seed_score``.
    bg_search_pad: each crop is a square around its blob's bounding box, the longer side
        grown by this fraction (unitless): the detector needs some floor around a person.
    bg_vote_frames: for an online camera's first this many frames, while its person boxes
        are not trusted (``bg_box_trust``), only the boxes keep people out of its samples on
        the pixels not yet trusted (seen as background in fewer than ``bg_trust_frames``
        frames), as on the never-seen ones, instead of the whole foreground (frames; 0 =
        only on the never-seen pixels). There the model still holds the first frame with
        everyone in it whom the seed boxes missed, and a walker's ghost is foreground: kept
        out, it was never replaced. Let in, the median over the first samples votes the
        walkers out. After these frames the foreground keeps people out again, so that
        someone who stops on such a pixel is not learned (10 frames learned the preset's
        standing people: 75.7). Cold starts, shipped ONNX, against 0: the synthetic
        cold-start preset 79.8 -> 80.2, the synthetic bench scene 65.3 -> 72.7, MultiviewX
        52.1 -> 56.7 (58.6 at 5 frames), terrace-dev 83.9 (its test split) and 87.5 -> 87.8
        (all 290 frames); batch rows cannot change (registered backgrounds).
    bg_seed_inpaint: inpainting radius for those boxes, pixels at processing resolution
        (0 = no inpainting: the first frame is the seed as it is).
    bg_ghost_min_edge: online models absorb ghosts at once: a foreground blob whose outline
        is not a new edge of the frame (mean of ``max(0, |grad frame| - |grad background|)``
        along its boundary below this, Sobel magnitude of grey levels;
        :func:`dchm.segmentation.ghost_labels`) is floor the model still holds a departed
        person on, changed light or a wrong guess; its pixels are learned from this frame
        at once (0 = off: such blobs then fade over ``bg_max_masked`` samples).
    bg_ghost_before_detection: such ghost blobs of online cameras are also left out of the
        frame set's own detections, not only learned after them (the background still
        absorbs them). Cold starts, shipped ONNX: terrace-dev test split 83.4 -> 84.1 (first
        10 frame sets 80.0 -> 78.6, one error more), all 290 frames online 87.4 (the same),
        the synthetic cold-start preset 68.9 -> 69.8 (first 10: 54.6 -> 58.0), the synthetic
        bench scene online 38.8 -> 41.3; batch rows cannot change (registered backgrounds
        have no ghosts test).
    fg_threshold: colour distance ``|I - B|`` (RGB, 0-255 units, after gain correction)
        above which a pixel is a foreground candidate.
    noise_k: the threshold also grows to this many times the frame's median colour distance
        to the background (its noise floor: sensor noise, JPEG, light drift), so that real
        cameras are judged against their own noise; 0 = fixed threshold only.
    noise_smoothing: weight of each new frame in a camera's running noise floor (the
        value :class:`NoisyFootageConfig` reads; unitless, (0, 1]).
    gain_correction: divide each frame by its median brightness ratio to the background
        (automatic exposure shifts whole frames).
    shadow_chroma: chromaticity distortion (``|I - a B| / |B|``, unitless) below which a
        darker candidate pixel may be a shadow.
    shadow_low, shadow_high: brightness-ratio band ``a = (I . B) / (B . B)`` of a cast shadow;
        darker than ``shadow_low`` (dark clothing) stays foreground.
    open_radius, close_radius: morphology radii, pixels at processing resolution.
        open_radius 0 (was 1): on clean footage the opening cut the legs and the far people
        away (MultiviewX sample 67.0 -> 73.0, synthetic 85.5 -> 85.8 in scratch runs);
        noisy footage keeps it (``NoisyFootageConfig.open_radius``).
    min_area: smallest kept blob, fraction of the image area (unitless).
    onnx_model: path of a YOLO-seg ONNX model (``kind="onnx"``).
    onnx_conf: person score threshold (unitless, Ultralytics default 0.25).
    onnx_iou: NMS IoU of the YOLO-seg boxes (unitless, Ultralytics default 0.7).
    onnx_mask_threshold: mask logit probability threshold (unitless, Ultralytics default
        0.5).
    """

    kind: Literal["background", "onnx", "given"] = "background"
    bg_method: Literal["median", "mog2"] = "median"
    bg_history: int = 25
    bg_sample_every: int = 4
    bg_update_every: int = 8
    bg_adapt: bool = True
    bg_mask_dilation: int = 3
    bg_max_masked: int = 15
    bg_unseen_max_masked: int = 8
    bg_seed_tolerance: float = 15.0
    bg_seed_candidates: int = 12
    bg_warmup: int = 10
    bg_trust_frames: int = 3
    bg_ready_trust: float = 0.9
    bg_min_seen: int = 3
    bg_max_foreground: float = 0.6
    bg_min_contrast: float = 3.0
    bg_seed_boxes: bool = True
    bg_seed_score: float = 0.1
    bg_seed_inpaint: int = 5
    bg_box_pad: int = 2
    bg_box_trust: float = 0.7
    bg_unseen_boxes: bool = True
    bg_unseen_box_width: float = 0.8
    bg_search_crops: int = 16
    bg_search_pad: float = 0.5
    bg_vote_frames: int = 6
    bg_ghost_min_edge: float = 12.0
    bg_ghost_before_detection: bool = True
    fg_threshold: float = 15.0
    noise_k: float = 2.5
    noise_smoothing: float = 0.1
    gain_correction: bool = True
    shadow_chroma: float = 0.03
    shadow_low: float = 0.4
    shadow_high: float = 0.95
    open_radius: int = 0
    close_radius: int = 2
    min_area: float = 0.0004
    onnx_model: str | None = None
    onnx_conf: float = 0.25
    onnx_iou: float = 0.7
    onnx_mask_threshold: float = 0.5

    def __post_init__(self) -> None:
        _choice(self, "kind", ("background", "onnx", "given"))
        _choice(self, "bg_method", ("median", "mog2"))
        _num(self, "bg_history", 1, integer=True)
        _num(self, "bg_update_every", 1, integer=True)
        _num(self, "bg_sample_every", 1, integer=True)
        _num(self, "bg_mask_dilation", 0, 50, integer=True)
        _num(self, "bg_max_masked", 0, 65535, integer=True)
        _num(self, "bg_unseen_max_masked", 0, 65535, integer=True)
        _num(self, "bg_seed_tolerance", 0, 442, lo_open=True)
        _num(self, "bg_seed_candidates", 1, 1000, integer=True)
        _num(self, "bg_warmup", 0, 100000, integer=True)
        _num(self, "bg_trust_frames", 1, 255, integer=True)
        _num(self, "bg_ready_trust", 0, 1)
        _num(self, "bg_min_seen", 1, 100000, integer=True)
        _num(self, "bg_max_foreground", 0, 1, lo_open=True)
        _num(self, "bg_min_contrast", 0, 255)
        if not isinstance(self.bg_seed_boxes, bool):
            raise ConfigError(f"SegmentationConfig.bg_seed_boxes: expected a bool, got "
                              f"{self.bg_seed_boxes!r}")
        _num(self, "bg_seed_score", 0, 1)
        _num(self, "bg_seed_inpaint", 0, 50, integer=True)
        _num(self, "bg_vote_frames", 0, 10000, integer=True)
        _num(self, "bg_box_pad", 0, 100, integer=True)
        _num(self, "bg_box_trust", 0, 1)
        if not isinstance(self.bg_unseen_boxes, bool):
            raise ConfigError(f"SegmentationConfig.bg_unseen_boxes: expected a bool, got "
                              f"{self.bg_unseen_boxes!r}")
        _num(self, "bg_unseen_box_width", 0, 1, lo_open=True)
        _num(self, "bg_search_crops", 0, 1000, integer=True)
        _num(self, "bg_search_pad", 0, 10)
        _num(self, "bg_ghost_min_edge", 0, 10000)
        if not isinstance(self.bg_ghost_before_detection, bool):
            raise ConfigError(f"SegmentationConfig.bg_ghost_before_detection: expected a bool, "
                              f"got {self.bg_ghost_before_detection!r}")
        if not isinstance(self.bg_adapt, bool):
            raise ConfigError(f"SegmentationConfig.bg_adapt: expected a bool, got "
                              f"{self.bg_adapt!r}")
        _num(self, "fg_threshold", 0, 442, lo_open=True)
        _num(self, "noise_k", 0, 100)
        _num(self, "noise_smoothing", 0, 1, lo_open=True)
        if not isinstance(self.gain_correction, bool):
            raise ConfigError(f"SegmentationConfig.gain_correction: expected a bool, got "
                              f"{self.gain_correction!r}")
        _num(self, "shadow_chroma", 0, 1)
        _num(self, "shadow_low", 0, 1)
        _num(self, "shadow_high", 0, 10)
        if self.shadow_low > self.shadow_high:
            raise ConfigError("SegmentationConfig.shadow_low: must be <= shadow_high, got "
                              f"{self.shadow_low} > {self.shadow_high}")
        _num(self, "open_radius", 0, 50, integer=True)
        _num(self, "close_radius", 0, 50, integer=True)
        _num(self, "min_area", 0, 1)
        _num(self, "onnx_conf", 0, 1)
        _num(self, "onnx_iou", 0, 1)
        _num(self, "onnx_mask_threshold", 0, 1, lo_open=True)
        if self.kind == "onnx" and not self.onnx_model:
            raise ConfigError("SegmentationConfig.onnx_model: required when kind is 'onnx'")


@dataclass(frozen=True)
class DepthConfig:
    """Depth per view (pipeline step 3).

    kind: ``"cardboard"`` (geometric baseline, no model), ``"onnx"`` (model + card) or
        ``"oracle"`` (ground-truth depth supplied with each frame set).
    model_path: the ONNX depth model (``kind="onnx"``); its card JSON lies beside it.
    cardboard_window: the cardboard foot row of a column is the lowest mask row within
        +- this many columns of the same blob (pixels at processing resolution), so that
        arms and gaps between legs take the feet's depth.
    cardboard_half_width: the window also grows to this many metres at the column's foot
        depth (a person's half width; 0 = fixed window only).
    cardboard_offset: the cardboard is a vertical board through the foot point facing the
        camera, moved this far away from it, metres. 0 (the board through the visible foot):
        0.15 (half a body depth, towards the body axis) placed people on real footage too
        far whenever their feet were hidden; measured with ``position="bearings"``, 0 gave
        terrace-dev, the MultiviewX sample and the synthetic bench scene all more MODA
        (README, "Real footage").
    min_ground_pixels: fewest ground pixels for the ground-median scale of a relative
        model; below it the view's depth is unknown (0).
    full_res_refine: for a model with the ``"cardboard"`` input channel, person pixels get
        the full-resolution cardboard depth times the network's correction ratio
        (network output / its low-resolution cardboard input, upsampled), instead of the
        upsampled low-resolution output, which smears depth across mask edges.
    consistency_gate: with a network (not cardboard or oracle depth), each mask keeps the
        network's depth unless the cardboard depth agrees better with the other views'
        foreground (:func:`dchm.consistency.select_consistent_depth`; our addition, not in
        the paper: a trained network misplaces single people in single views).
    gate_margin: the cardboard must beat the network's cross-view agreement (fraction of
        point-view pairs on foreground, [0, 1]) by more than this (0.1: chosen on the
        training bench's site 20261213 among 0.05 / 0.1 / 0.2, see models/README.md).
    """

    kind: Literal["cardboard", "onnx", "oracle"] = "cardboard"
    model_path: str | None = None
    cardboard_window: int = 3
    cardboard_half_width: float = 0.25
    cardboard_offset: float = 0.0
    min_ground_pixels: int = 100
    full_res_refine: bool = True
    consistency_gate: bool = True
    gate_margin: float = 0.1

    def __post_init__(self) -> None:
        _choice(self, "kind", ("cardboard", "onnx", "oracle"))
        _num(self, "gate_margin", 0, 1)
        _num(self, "cardboard_window", 0, 1000, integer=True)
        _num(self, "cardboard_half_width", 0, 5)
        _num(self, "cardboard_offset", -2, 2)
        _num(self, "min_ground_pixels", 1, integer=True)
        if self.kind == "onnx" and not self.model_path:
            raise ConfigError("DepthConfig.model_path: required when kind is 'onnx'")


@dataclass(frozen=True)
class FusionConfig:
    """Back-projection and the cross-view foreground filter (pipeline steps 4-5).

    max_side: processing resolution, longest image side in pixels (views are scaled down,
        never up, and the intrinsics with them). A per-site choice for 1080p cameras that
        see people far away: 960 with ``stride`` 3 found more on the MultiviewX sample
        (66.0 -> 69.8 at 441555e, synthetic 85.5 -> 86.2, scratch runs) at about 1.25 x the
        detector's time on 7 views (``bench/detect_ab.py --config``); 640 stays the default
        for the latency budget.
    stride: foreground pixel subsampling step, pixels at processing resolution.
    filter_dilation: the other view's foreground is dilated by this radius (pixels at
        processing resolution) before the test, since depth is imperfect.
    max_rejections: a point survives when at most this many other views that see it (in
        image, in front) show background at its pixel; 0 is the paper's rule.
    confirm_weight: each other view that sees the point on its foreground excuses this many
        rejections (static occluders hide people from some views; 0 = the paper's rule).
        0.75 (was 0.5) together with ``occlusion_ratio``: once occluders no longer confirm
        ghosts, a real confirmation may excuse more (MultiviewX sample 64.2 -> 66.0).
    min_confirmations: a point that other views see must also land on foreground in at
        least this many of them (or in all that see it, when fewer do); 0 = off (noisy
        footage uses ``NoisyFootageConfig.min_confirmations``).
    min_height, max_height: world z range of kept points, metres (points below the ground or
        above a person are depth errors). min_height 0.1 (was -0.2): a shadow or a floor
        patch lifted onto the floor lands at one ground spot in every view, a ghost that
        the filter cannot reject; a person keeps the rest of the body.
    max_depth: farthest kept point from its camera, metres (camera z).
    occlusion_ratio: another view's foreground whose depth is below this fraction of the
        point's depth in that view is an occluder in front of it and neither confirms nor
        rejects the point (0 = off: any foreground confirms, the paper's rule). On Terrace a
        person next to one camera covers a third of its image and confirmed every ghost
        behind them. With min_height 0.1 (scratch runs, shipped ONNX): MultiviewX 61.4 ->
        62.8 (precision 91.8 -> 99.3), synthetic 85.3 -> 85.5; on terrace-dev (every other
        frame) it is neutral with the noisy thresholds below.
    occluded_max_coverage: with ``min_confirmations`` (noisy footage), a point that every
        other view that sees it sees only behind such an occluder is kept like a point no
        other view sees, where at most this many other views cover its ground spot (views
        on that spot, 0 = off: such a point needs a confirmation it cannot get). On the
        cold-start preset, whose people most views see behind others or not at all, a
        person seen by one view lost the points another view saw behind a nearer person.
        1 (``dchm replay --local``, shipped ONNX): preset 81.9 -> 84.7 with its empty
        frames, 73.8 -> 76.4 from a cold start; terrace-dev all frames (batch) 86.8 ->
        87.5, test split from a cold start 84.1 -> 83.9; any coverage: 88.0 and 83.5;
        MultiviewX and the synthetic bench scene are not noisy (unchanged).
    """

    max_side: int = 640
    stride: int = 2
    filter_dilation: int = 0
    max_rejections: int = 0
    confirm_weight: float = 0.75
    min_confirmations: int = 0
    min_height: float = 0.1
    max_height: float = 2.3
    max_depth: float = 100.0
    occlusion_ratio: float = 0.7
    occluded_max_coverage: int = 1

    def __post_init__(self) -> None:
        _num(self, "max_side", 32, 8192, integer=True)
        _num(self, "occluded_max_coverage", 0, 64, integer=True)
        _num(self, "occlusion_ratio", 0, 1)
        _num(self, "stride", 1, 64, integer=True)
        _num(self, "filter_dilation", 0, 100, integer=True)
        _num(self, "max_rejections", 0, integer=True)
        _num(self, "confirm_weight", 0, 10)
        _num(self, "min_confirmations", 0, 64, integer=True)
        _num(self, "min_height")
        _num(self, "max_height")
        if self.min_height >= self.max_height:
            raise ConfigError("FusionConfig.min_height: must be < max_height, got "
                              f"{self.min_height} >= {self.max_height}")
        _num(self, "max_depth", 0, lo_open=True)


@dataclass(frozen=True)
class MatchingConfig:
    """Multi-view label matching with visibility (pipeline step 6).

    tau_vis: a Gaussian is visible at a pixel when its blending weight
        ``alpha * transmittance`` exceeds this (unitless; paper 0.05).
    render_max_side: longest side of the coarse ID render, pixels.
    opacity: peak opacity of each Gaussian splat (unitless, (0, 1]).
    max_radius: splat footprint radius cap, pixels at render resolution.
    min_votes: fewest visible Gaussians of one ID inside a mask for the mask to take it.
    """

    tau_vis: float = 0.05
    render_max_side: int = 240
    opacity: float = 0.8
    max_radius: int = 2
    min_votes: int = 3

    def __post_init__(self) -> None:
        _num(self, "tau_vis", 0, 1)
        _num(self, "render_max_side", 16, 4096, integer=True)
        _num(self, "opacity", 0, 1, lo_open=True)
        _num(self, "max_radius", 0, 16, integer=True)
        _num(self, "min_votes", 1, integer=True)


@dataclass(frozen=True)
class ClusteringConfig:
    """Per-ID DBSCAN, confidence, ground NMS and area crop (pipeline steps 7-8).

    tau_cluster: an ID needs more than this many points to be clustered (points).
    eps: DBSCAN neighbourhood radius on the ground plane, metres.
    min_samples: DBSCAN core-point neighbour count (points).
    nms_radius: detections closer than this on the ground suppress the weaker, metres.
    person_width, person_height: the body a person can cover, metres; with the pixel
        footprint at each view's distance it gives the points a fully visible person would
        yield, which normalises the confidence.
    clip_expected: the expected points count only the part of a person's footprint inside
        the image (our addition, off by default): a person whom the image's edge cuts gives
        the points of what it shows, not of a whole body. It won a little and lost a
        little, so it is not a default: real bench, shipped ONNX, terrace-dev all frames
        85.9 -> 86.2, test split 81.8 -> 82.1, MultiviewX 74.4 (the same), synthetic 85.8 ->
        86.3; but ``bench/accuracy.py`` synthetic with given masks 94.2 -> 93.7 and
        MultiviewX 74.0 -> 73.5.
    normalise: ``"best_view"`` (confidence = points / expected points of the single best
        view, so one good view suffices), ``"views"`` (/ sum over the views that see the
        spot), or ``"none"`` (raw point count, the paper's).
    min_confidence: detections below this confidence are dropped (unitless for normalised
        confidences, points for ``"none"``).
    multiview_confidence: the confidence a detection needs when at least two views gave it
        ``min_samples`` points of their own (our addition): points that several views put at
        one spot are rarely a ghost, even when occlusion leaves each view few of them.
        Detections with the points of one view only need ``min_confidence``; a value
        at or above ``min_confidence`` changes nothing. On terrace-dev (every third frame,
        shipped ONNX) 38 of 44 clusters below confidence 0.3 with points of two views or
        more lay within 0.5 m of a person, against 55 of 159 with one view's points.
    ground_margin: detections may lie this far outside the ground area, metres.
    position: ``"bearings"`` (where the views' bearing lines cross,
        :func:`dchm.localisation.bearing_positions`; our addition: a view knows a person's
        direction far better than their distance, and duplicates from views that disagree
        on the distance meet at one spot) or ``"median"`` (the cluster's median x, y: the
        paper's).
    bearing_lateral, bearing_depth_window: a view's evidence for a detection: its points
        within this many metres across its ray and along it.
    bearing_min_points: fewest evidence points for a view to take part.
    bearing_depth_weight: weight of the views' distances against their bearings
        (unitless).
    bearing_iterations: refinement rounds of the bearing positions.
    bearing_max_points: each view's points are thinned evenly to at most this many for the
        bearing medians (points; speed: the cluster stage costs about 25 ms more on 7 views
        at 800).
    split_separation: a cluster is split when one view's masks in it have ground centres
        at least this far apart, metres (:func:`dchm.clustering.split_by_masks`, our
        addition: people merged in one view's blob and apart in another's; 0 = off).
        0.5 (a person's width; 0.7 splits fewer): terrace-dev every other frame 75.2 ->
        75.7, MultiviewX sample 67.0 -> 67.4, synthetic 85.5 unchanged (scratch runs,
        shipped ONNX).
    split_min_points: a mask names a person of that split with at least this many points.
    one_mask_one_person: a cluster with one view's points is dropped when its main mask
        gave a passing cluster of several views at least ``min_samples`` points and that
        cluster lies within ``placed_twice_lateral`` metres of its ray from the mask's
        camera (our addition): one mask's points at two depths along one ray are one
        person placed twice (a ghost's floor patch below a person's feet at a cold start
        moves the view's depth). Only for masks on pixels whose background the view has
        not learned yet (seen as background in fewer than ``bg_trust_frames`` frames): where
        it has, two depths in one mask are two people. ``dchm replay --local``, shipped
        ONNX: cold-start preset 76.4 -> 78.9, terrace-dev test split from a cold start 83.9
        (the same), synthetic bench scene cold 43.7 (the same), MultiviewX cold -0.5 ->
        2.3; batch rows unchanged. For every mask (no ray test, no trust test) it cost
        MultiviewX 74.4 -> 69.3 and the synthetic bench scene 85.8 -> 80.7 (merged people);
        with the ray test alone, 74.4 and 85.3.
    placed_twice_lateral: that distance across the ray, metres.
    """

    tau_cluster: int = 10
    eps: float = 0.1
    min_samples: int = 4
    nms_radius: float = 0.45
    person_width: float = 0.5
    person_height: float = 1.7
    clip_expected: bool = False
    normalise: Literal["best_view", "views", "none"] = "best_view"
    min_confidence: float = 0.1
    multiview_confidence: float = 0.05
    ground_margin: float = 0.0
    position: Literal["median", "bearings"] = "bearings"
    bearing_lateral: float = 0.3
    bearing_depth_window: float = 1.0
    bearing_min_points: int = 8
    bearing_depth_weight: float = 0.05
    bearing_iterations: int = 2
    bearing_max_points: int = 800
    split_separation: float = 0.5
    split_min_points: int = 20
    one_mask_one_person: bool = True
    placed_twice_lateral: float = 0.3

    def __post_init__(self) -> None:
        _num(self, "tau_cluster", 0, integer=True)
        _num(self, "placed_twice_lateral", 0)
        if not isinstance(self.one_mask_one_person, bool):
            raise ConfigError(f"ClusteringConfig.one_mask_one_person: expected a bool, got "
                              f"{self.one_mask_one_person!r}")
        _num(self, "split_separation", 0)
        _num(self, "split_min_points", 1, integer=True)
        _choice(self, "position", ("median", "bearings"))
        if not isinstance(self.clip_expected, bool):
            raise ConfigError(f"ClusteringConfig.clip_expected: expected a bool, got "
                              f"{self.clip_expected!r}")
        _num(self, "bearing_lateral", 0, lo_open=True)
        _num(self, "bearing_depth_window", 0, lo_open=True)
        _num(self, "bearing_min_points", 1, integer=True)
        _num(self, "bearing_depth_weight", 0, lo_open=True)
        _num(self, "bearing_iterations", 1, 100, integer=True)
        _num(self, "bearing_max_points", 1, integer=True)
        _num(self, "eps", 0, lo_open=True)
        _num(self, "min_samples", 1, integer=True)
        _num(self, "nms_radius", 0)
        _num(self, "person_width", 0, lo_open=True)
        _num(self, "person_height", 0, lo_open=True)
        _choice(self, "normalise", ("best_view", "views", "none"))
        _num(self, "min_confidence", 0)
        _num(self, "multiview_confidence", 0)
        _num(self, "ground_margin")


@dataclass(frozen=True)
class PlausibilityConfig:
    """What can be a person, judged with the calibration (:mod:`dchm.plausibility`; our
    addition for real footage, not in the paper).

    blob_filter: drop segmented blobs that cannot be people (foot ray misses the ground, foot
        far outside the area, metric height or width impossible); never applied to masks
        handed in with a frame set.
    min_height, max_height: metric height range of a blob stood upright at its foot point,
        metres (a floor patch is a few decimetres tall; merged people are wide, not tall).
    min_width: narrowest blob at its foot's distance, metres.
    foot_margin: a blob's foot may lie this far outside the ground area, metres.
    view_support: drop a detection confirmed by fewer views than ``min_views`` (or than see
        its spot, when fewer do): the ghost of one view's false foreground.
    min_views: views that must confirm a detection (unitless).
    support: what confirms: ``"foreground"`` (the view shows foreground on the person axis
        at the spot) or ``"points"`` (the view gave the detection points of its own).
    support_dilation: foreground dilation of that test, pixels at processing resolution.
    support_min_hits: of the axis points at 0.3 / 0.9 / 1.5 m, how many must land on a view's
        foreground for it to confirm (1-3).
    """

    blob_filter: bool = False
    min_height: float = 0.8
    max_height: float = 3.5
    min_width: float = 0.1
    foot_margin: float = 1.0
    view_support: bool = False
    min_views: int = 2
    support: Literal["foreground", "points"] = "foreground"
    support_dilation: int = 2
    support_min_hits: int = 2

    def __post_init__(self) -> None:
        for name in ("blob_filter", "view_support"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"PlausibilityConfig.{name}: expected a bool, got "
                                  f"{getattr(self, name)!r}")
        _num(self, "min_height", 0, 10)
        _num(self, "max_height", 0, 20, lo_open=True)
        if self.min_height >= self.max_height:
            raise ConfigError("PlausibilityConfig.min_height: must be < max_height, got "
                              f"{self.min_height} >= {self.max_height}")
        _num(self, "min_width", 0, 10)
        _num(self, "foot_margin", 0, 1000)
        _num(self, "min_views", 1, 64, integer=True)
        _choice(self, "support", ("foreground", "points"))
        _num(self, "support_dilation", 0, 50, integer=True)
        _num(self, "support_min_hits", 1, 3, integer=True)


@dataclass(frozen=True)
class NoisyFootageConfig:
    """Stricter fusion for noisy real footage, switched on per site without labels (our
    addition, not in the paper).

    On real cameras (sensor noise, JPEG, light that drifts, reflections) false foreground
    is common, and a point that other views do not confirm is more often a ghost than a
    person hidden by a lamp post; on clean renders the reverse holds. The site tells which
    it is by its own frames: the background model's noise floor (median colour distance of
    a frame to its background, 0-255 RGB units; about 1 on renders, 5-15 on real 360x288
    JPEG footage).

    mode: ``"auto"`` (strict when the median noise floor over the cameras exceeds
        ``noise_level``), ``"on"`` or ``"off"``.
    noise_level: the noise floor above which ``auto`` is strict (RGB units).
    min_confirmations, confirm_weight, filter_dilation: the fusion filter then used
        (:class:`FusionConfig` fields of the same names).
    min_confidence, multiview_confidence, nms_radius: the clustering thresholds then used
        (:class:`ClusteringConfig` fields of the same names). 0.25 / 0.1 (was 0.2 for
        both): terrace-dev, every other frame, shipped ONNX, MODA 73.6 -> 75.8 on their own
        (0.2 / 0.05: 74.6, 0.3 / 0.05: 75.4, 0.3 / 0.1: 75.4), 75.2 with the fusion's
        occlusion_ratio and min_height. nms_radius was 0.7 against
        duplicates from views that disagree on the distance; bearing positions bring those
        together, and 0.45 merges fewer neighbours (terrace-dev, every other frame,
        cardboard: MODA 72.6 against 70.6).
    open_radius: the segmentation's morphological opening radius then used (pixels at
        processing resolution, :class:`SegmentationConfig` ``open_radius``): noise speckles
        need it (terrace-dev, every other frame: 75.7 with it, 74.8 without), clean footage
        loses thin and far people to it.
    drop_cut_bottom: blobs that touch the image's bottom row give no points (their feet are
        out of the picture, so cardboard depth places them too far from the camera); the other
        views place those people. Off: on terrace-dev it halved the offset errors (28 -> 16)
        but lost as many people, MODA 62.4 against 63.0 (ONNX), 61.5 against 61.4
        (cardboard).
    cut_scales: masks that the image's bottom edge cuts (``cut_min_pixels`` pixels or more
        on its last row) are tried at these fractions of their depth, nearer the camera,
        after the consistency gate; the one the other views confirm best is kept when it
        beats the gated depth's agreement by more than ``cut_margin``
        (:func:`dchm.consistency.nearer_cut_masks`; empty = off). Their feet are below the
        picture, so the board on their lowest row stands too far. 0.5-0.9 (real bench, this
        change): terrace-dev all frames shipped ONNX 86.3 -> 86.8 (MODP 61.2 -> 61.5,
        offsets 41 / 42 -> 39 / 40), cardboard 84.6 -> 85.2; test split site-trained 85.7
        (the same), shipped 84.1 -> 84.8, cardboard 85.1 -> 84.4; 0.6-0.9 (scratch runs):
        all frames 86.86, test split site-trained 85.52. On clean footage it did not pay
        (MultiviewX 74.42 -> 73.95, synthetic 85.83 -> 86.00), hence here.
    cut_margin: agreement gain a nearer depth needs (fraction, [0, 1]).
    cut_min_pixels: a mask with this many pixels on the last row counts as cut (pixels at
        processing resolution).
    """

    mode: Literal["auto", "on", "off"] = "auto"
    noise_level: float = 3.0
    min_confirmations: int = 1
    confirm_weight: float = 0.0
    filter_dilation: int = 3
    min_confidence: float = 0.25
    multiview_confidence: float = 0.1
    nms_radius: float = 0.45
    open_radius: int = 1
    drop_cut_bottom: bool = False
    cut_scales: tuple[float, ...] = (0.5, 0.6, 0.7, 0.8, 0.9)
    cut_margin: float = 0.05
    cut_min_pixels: int = 3

    def __post_init__(self) -> None:
        _choice(self, "mode", ("auto", "on", "off"))
        scales = self.cut_scales
        if isinstance(scales, list):
            object.__setattr__(self, "cut_scales", tuple(scales))
            scales = self.cut_scales
        if not isinstance(scales, tuple) or not all(
                isinstance(x, (int, float)) and not isinstance(x, bool) and 0 < x < 10
                for x in scales):
            raise ConfigError(f"NoisyFootageConfig.cut_scales: expected a list of depth "
                              f"fractions in (0, 10), got {scales!r}")
        _num(self, "cut_margin", 0, 1)
        _num(self, "cut_min_pixels", 1, integer=True)
        if not isinstance(self.drop_cut_bottom, bool):
            raise ConfigError(f"NoisyFootageConfig.drop_cut_bottom: expected a bool, got "
                              f"{self.drop_cut_bottom!r}")
        _num(self, "noise_level", 0, 442)
        _num(self, "min_confirmations", 0, 64, integer=True)
        _num(self, "confirm_weight", 0, 10)
        _num(self, "filter_dilation", 0, 100, integer=True)
        _num(self, "min_confidence", 0)
        _num(self, "multiview_confidence", 0)
        _num(self, "nms_radius", 0)
        _num(self, "open_radius", 0, 100, integer=True)


@dataclass(frozen=True)
class FootpointConfig:
    """The foot-point baseline.

    foot_rows: the foot point is the median column of the mask's lowest rows, this fraction
        of the blob height (unitless).
    eps: DBSCAN radius for grouping foot points across views, metres.
    min_samples: DBSCAN core count (views); 1 keeps single-view people.
    """

    foot_rows: float = 0.05
    eps: float = 0.5
    min_samples: int = 1

    def __post_init__(self) -> None:
        _num(self, "foot_rows", 0, 1, lo_open=True)
        _num(self, "eps", 0, lo_open=True)
        _num(self, "min_samples", 1, integer=True)


@dataclass(frozen=True)
class BoxFeetConfig:
    """Feet from person boxes where the masks lost the legs (our addition, not in the paper;
    :mod:`dchm.box_feet`, pipeline step 3).

    The shipped person detector (``models/person-boxes.onnx``, SSDLite) runs on each view at
    processing resolution; a box that holds a blob whose lowest pixels lie well above the
    box's bottom stands the blob's cardboard board on the box's bottom instead (for the gate's
    board, the depth network's cardboard input and cardboard depth alike).

    mode: ``"auto"`` (on where the stricter filters for noisy footage are, ``config.noisy``:
        the site's own noise floor, no labels), ``"on"`` or ``"off"``. On real footage the
        legs fade into the floor; on renders the masks keep them and the boxes, coarse at
        300x300, only move feet that were right. Scratch runs, shipped ONNX: terrace-dev all
        frames 74.5 -> 81.4 (misses 168 -> 102, ghosts 55 -> 25); switched on for the clean
        sites it costs MultiviewX 74.4 -> 68.8 and the synthetic scene 85.8 -> 83.0.
    score_threshold: boxes with a lower score are ignored ([0, 1]; 0.3: terrace-dev recall
        74 %, precision 96.5 % at IoU 0.3, ``bench/results/person_boxes.md``).
    core, contain, top_margin, bottom_margin, min_gap, foot_shift:
        :func:`dchm.box_feet.box_foot_rows` (fractions of a box's width / height). min_gap 0.2
        (0.1: 76.6 on the test split, as 0.2, with more offset errors). foot_shift 0.03: the
        boxes' looseness below the feet, measured without labels as the median gap between
        a box's bottom and the lowest pixel of the blobs it holds that kept their feet
        (terrace-dev, every third frame: 0.028 of the box height, quartiles 0 / 0.07);
        terrace-dev all frames 81.4 (0) -> 82.9 (MODP 59.8 -> 61.3).
    split_separation: a blob that holds two or more boxes whose centre columns lie at least
        this many (narrower) box widths apart is cut into one part per box, each standing on
        its own box's feet (:func:`dchm.box_feet.split_by_boxes`; 0 = never). 0.5: terrace-dev
        all frames 82.9 -> 85.0 (merged people 50 -> 24, ghosts 21 -> 11).
    split_min_pixels: a blob takes part in a cut only for boxes whose core columns hold at
        least this many of its pixels (pixels at processing resolution; a sliver that only
        grazes a box is not that person).
    boxed_confidence: the confidence a detection with the points of one view only needs
        when a person box holds the mask that gave most of them
        (:func:`dchm.clustering.dominant_masks`, :attr:`dchm.box_feet.ViewFeet.boxed`;
        instead of ``clustering.min_confidence``, or ``noisy.min_confidence`` on noisy
        footage; a value at or above that changes nothing). The person detector is
        evidence of its own that false foreground lacks: a person whom the other views
        lose behind others is one view's points, and so is a ghost. Not for a mask that
        already gave a passing cluster points, or that a passing cluster stands on in that
        view (the same person placed twice). 0 (the box alone vouches; on noisy footage
        the cluster's points already landed on foreground in every other view that sees
        them):
        terrace-dev all frames, shipped ONNX 85.9 -> 86.3 (misses 65 -> 49, ghosts 14 ->
        17, duplicates 10 -> 13), test split site-trained 83.7 -> 85.7, cardboard 83.2 ->
        85.1; 0.03: test split 84.8, 0.05: 84.6, 0.1: 83.7 (and all frames 85.9), 0.15:
        all frames 85.8; without the two mask rules (at 0.1) 85.6 (duplicates 17);
        MultiviewX and the synthetic scene unchanged (no boxes run there).
    """

    mode: Literal["auto", "on", "off"] = "auto"
    score_threshold: float = 0.3
    core: float = 0.6
    contain: float = 0.9
    top_margin: float = 0.1
    bottom_margin: float = 0.05
    min_gap: float = 0.2
    foot_shift: float = 0.03
    split_separation: float = 0.5
    split_min_pixels: int = 10
    boxed_confidence: float = 0.0

    def __post_init__(self) -> None:
        _choice(self, "mode", ("auto", "on", "off"))
        _num(self, "score_threshold", 0, 1)
        _num(self, "core", 0, 1, lo_open=True)
        _num(self, "contain", 0, 1)
        _num(self, "top_margin", 0, 1)
        _num(self, "bottom_margin", 0, 1)
        _num(self, "min_gap", 0, 1)
        _num(self, "foot_shift", -0.5, 0.5)
        _num(self, "split_separation", 0, 10)
        _num(self, "split_min_pixels", 1, integer=True)
        _num(self, "boxed_confidence", 0)


_SECTIONS: dict[str, type] = {
    "segmentation": SegmentationConfig,
    "depth": DepthConfig,
    "fusion": FusionConfig,
    "matching": MatchingConfig,
    "clustering": ClusteringConfig,
    "footpoint": FootpointConfig,
    "plausibility": PlausibilityConfig,
    "noisy": NoisyFootageConfig,
    "box_feet": BoxFeetConfig,
}


@dataclass(frozen=True)
class DetectorConfig:
    """All detector settings.

    method: ``"dchm"`` (depth, fusion, matching, clustering) or ``"footpoint"`` (the
        baseline; uses the same segmentation).
    """

    method: Literal["dchm", "footpoint"] = "dchm"
    segmentation: SegmentationConfig = field(default_factory=SegmentationConfig)
    depth: DepthConfig = field(default_factory=DepthConfig)
    fusion: FusionConfig = field(default_factory=FusionConfig)
    matching: MatchingConfig = field(default_factory=MatchingConfig)
    clustering: ClusteringConfig = field(default_factory=ClusteringConfig)
    footpoint: FootpointConfig = field(default_factory=FootpointConfig)
    plausibility: PlausibilityConfig = field(default_factory=PlausibilityConfig)
    noisy: NoisyFootageConfig = field(default_factory=NoisyFootageConfig)
    box_feet: BoxFeetConfig = field(default_factory=BoxFeetConfig)

    def __post_init__(self) -> None:
        _choice(self, "method", ("dchm", "footpoint"))
        for name, cls in _SECTIONS.items():
            if not isinstance(getattr(self, name), cls):
                raise ConfigError(f"DetectorConfig.{name}: expected a {cls.__name__}, got "
                                  f"{type(getattr(self, name)).__name__}")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready nested dict (round-trips through :meth:`from_dict`; tuples as lists)."""
        return dataclasses.asdict(self, dict_factory=lambda kv: {
            k: list(v) if isinstance(v, tuple) else v for k, v in kv})

    @classmethod
    def from_dict(cls, d: Mapping[str, Any] | None) -> DetectorConfig:
        """Build from a (partial) nested dict; missing fields take their defaults.

        Raises :class:`ConfigError` on unknown sections or fields.
        """
        if d is None:
            return cls()
        if not isinstance(d, Mapping):
            raise ConfigError(f"DetectorConfig: expected an object, got {type(d).__name__}")
        unknown = set(d) - set(_SECTIONS) - {"method"}
        if unknown:
            raise ConfigError(f"DetectorConfig: unknown field(s) {sorted(unknown)}")
        kwargs: dict[str, Any] = {}
        if "method" in d:
            kwargs["method"] = d["method"]
        for name, sec in _SECTIONS.items():
            if name not in d:
                continue
            sub = d[name]
            if isinstance(sub, sec):
                kwargs[name] = sub
                continue
            if not isinstance(sub, Mapping):
                raise ConfigError(f"DetectorConfig.{name}: expected an object, got "
                                  f"{type(sub).__name__}")
            names = {f.name for f in dataclasses.fields(sec)}
            bad = set(sub) - names
            if bad:
                raise ConfigError(f"DetectorConfig.{name}: unknown field(s) {sorted(bad)}")
            kwargs[name] = sec(**sub)
        return cls(**kwargs)

    def replace(self, **sections: Any) -> DetectorConfig:
        """A copy with whole sections or ``section={field: value}`` overrides applied."""
        d = self.to_dict()
        for key, val in sections.items():
            if isinstance(val, Mapping) and isinstance(d.get(key), dict):
                d[key].update(val)
            elif dataclasses.is_dataclass(val) and not isinstance(val, type):
                d[key] = dataclasses.asdict(val)
            else:
                d[key] = val
        return DetectorConfig.from_dict(d)
