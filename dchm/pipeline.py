"""The detector: DESIGN.md inference steps 1 to 8 with per-stage timings.

```python
det = Detector(calibration, config=DetectorConfig(), segmenter=None, depth=None)
res = det.detect(images, masks=None, depths=None)
res.detections  # [Detection(x, y, confidence, views)], res.timings_ms
```

Every view is scaled so that its longest side is ``config.fusion.max_side`` pixels (the
processing resolution; intrinsics scaled with ``Camera.resized``). Per camera the Detector
caches the resized cameras and the ground depth map, computed once per calibration.

``masks`` (when given) replace the segmenter for that frame set ("given" masks, e.g.
ground-truth masks of a synthetic scene); ``depths`` (when given) replace the depth provider
(oracle depth). With a depth network, each mask keeps the network's depth unless the
cardboard depth agrees better with the other views (``config.depth.consistency_gate``,
:mod:`dchm.consistency`). Both are per camera name, at the calibration's image size or any size
(resized by nearest neighbour).

On noisy real footage (``config.box_feet``) person boxes first give back the feet a mask
lost and cut blobs that hold several people (:mod:`dchm.box_feet`), before depth.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from .box_feet import ViewFeet, box_feet, foot_args
from .calibration import Calibration, Camera
from .clustering import (
    Cluster,
    cluster_by_id,
    cluster_confidence,
    cluster_view_counts,
    cluster_view_masks,
    crop_to_area,
    dominant_masks,
    ground_nms,
    mask_counts,
    mask_owners,
    split_by_masks,
)
from .config import ClusteringConfig, DetectorConfig, FusionConfig
from .consistency import (
    GateStats,
    bottom_cut_labels,
    nearer_cut_masks,
    select_consistent_depth,
)
from .depth import (
    CardboardDepth,
    DepthError,
    DepthProvider,
    OnnxDepth,
    OracleDepth,
    cardboard_boards,
    make_depth,
    resize_depth,
    view_cardboard,
)
from .footpoint import cluster_foot_points, foot_points
from .fusion import (
    Gaussians,
    backproject_foreground,
    foreground_filter,
    ground_coverage,
    height_filter,
)
from .geometry import ground_depth_map
from .imageio import shrink_image
from .localisation import bearing_positions
from .matching import match_labels
from .person_boxes import (
    PersonBoxDetector,
    PersonBoxError,
    blob_crops,
    boxes_mask,
    shared_person_boxes,
)
from .plausibility import plausible_blobs, view_support
from .segmentation import (
    BackgroundSegmenter,
    GivenSegmenter,
    LearningState,
    SegmentationError,
    Segmenter,
    clean_foreground,
    components,
    make_segmenter,
    resize_labels,
)

__all__ = ["FrameSetError", "Detection", "DetectionResult", "Detector", "processing_size"]

log = logging.getLogger(__name__)

STAGES = ("resize", "segment", "depth", "gate", "backproject", "filter", "match", "cluster")


class FrameSetError(ValueError):
    """A frame set does not fit the calibration (names, sizes, dtypes)."""


@dataclass
class Detection:
    """One person on the ground: position (metres), confidence, and the cameras whose
    masks contributed. masks: camera name -> the label (in :attr:`DetectionResult.masks`)
    of the mask that gave this detection the most points in that camera (empty for the
    foot-point method); not part of :meth:`to_dict`."""

    x: float
    y: float
    confidence: float
    views: list[str] = field(default_factory=list)
    masks: dict[str, int] = field(default_factory=dict, compare=False)

    def to_dict(self) -> dict[str, object]:
        return {"x": self.x, "y": self.y, "confidence": self.confidence, "views": self.views}


@dataclass
class DetectionResult:
    """detections: best first. timings_ms: per stage (``resize, segment, depth,
    gate, backproject, filter, match, cluster, total``), milliseconds. gate_switched: masks
    whose depth the consistency gate replaced by the cardboard depth. masks: the label image per
    view at processing resolution (what the detector segmented). feet: per view, the feet that
    person boxes gave ``masks`` (:class:`~dchm.box_feet.ViewFeet`, processing resolution;
    empty where the box-feet stage did not run). learning: the background model's learning
    state after this frame set (:class:`~dchm.segmentation.LearningState`; ``None`` for
    segmenters that do not learn)."""

    detections: list[Detection]
    timings_ms: dict[str, float]
    masks: dict[str, np.ndarray] = field(default_factory=dict)
    gate_switched: int = 0
    feet: dict[str, ViewFeet] = field(default_factory=dict)
    learning: LearningState | None = None

    def positions(self) -> np.ndarray:
        """(K, 2) float64 detection positions, metres."""
        return np.array([[d.x, d.y] for d in self.detections], np.float64).reshape(-1, 2)


def processing_size(width: int, height: int, max_side: int) -> tuple[int, int]:
    """(width, height) scaled so that the longest side is at most ``max_side`` (never up)."""
    s = min(1.0, max_side / max(width, height))
    return max(1, int(round(width * s))), max(1, int(round(height * s)))


class Detector:
    """Label-free multi-camera person detector (DCHM or the foot-point baseline).

    Parameters
    ----------
    calibration: the site.
    config: all thresholds; ``config.method`` picks ``"dchm"`` or ``"footpoint"``.
    segmenter: a :class:`~dchm.segmentation.Segmenter`; default from
        ``config.segmentation`` (an unfitted background model learns online).
    depth: a :class:`~dchm.depth.DepthProvider`; default from ``config.depth``.
    person_boxes: the person detector of ``config.box_feet``; default: the shipped one
        (:func:`~dchm.person_boxes.shared_person_boxes`, loaded once per process), loaded
        here when ``box_feet.mode`` is ``"on"`` (a missing model is then an error) and at
        first need for ``"auto"`` (a missing model then only logs a warning and the feet
        stay the masks').
    """

    def __init__(self, calibration: Calibration, config: DetectorConfig | None = None,
                 segmenter: Segmenter | None = None, depth: DepthProvider | None = None,
                 person_boxes: PersonBoxDetector | None = None) -> None:
        self.calibration = calibration
        self.config = config or DetectorConfig()
        self._person_boxes = person_boxes
        self._boxes_missing = False
        if self._person_boxes is None and self.config.box_feet.mode == "on" \
                and self.config.method == "dchm":
            self._person_boxes = shared_person_boxes()
        self.segmenter: Segmenter = segmenter or make_segmenter(self.config.segmentation)
        if isinstance(self.segmenter, BackgroundSegmenter):
            self.segmenter.auto_observe = False   # detect() observes with its final masks
        self.depth: DepthProvider = depth or make_depth(self.config.depth)
        fcfg, mcfg = self.config.fusion, self.config.matching
        self.cameras: list[Camera] = []        # processing resolution
        self.render_cameras: list[Camera] = []
        self.ground_depth: list[np.ndarray] = []
        for cam in calibration.cameras:
            w, h = processing_size(cam.width, cam.height, fcfg.max_side)
            pc = cam.resized(w, h) if (w, h) != (cam.width, cam.height) else cam
            self.cameras.append(pc)
            rw, rh = processing_size(cam.width, cam.height, mcfg.render_max_side)
            self.render_cameras.append(cam.resized(rw, rh))
            self.ground_depth.append(ground_depth_map(pc, calibration.ground))
        #: (V, 2) camera centres dropped onto the ground, metres (bearing positions)
        self.camera_ground_xy = np.stack([c.center[:2] for c in calibration.cameras])

    @property
    def names(self) -> list[str]:
        return self.calibration.names

    # -- validation -----------------------------------------------------------------------
    def _validate(self, images: Mapping[str, np.ndarray], masks: Mapping | None,
                  depths: Mapping | None) -> None:
        if not isinstance(images, Mapping):
            raise FrameSetError(f"images: expected a mapping camera name -> RGB image, got "
                                f"{type(images).__name__}")
        names = self.names
        missing = [n for n in names if n not in images]
        extra = [n for n in images if n not in names]
        if missing or extra:
            raise FrameSetError(f"frame set cameras {sorted(images)} do not match the "
                                f"calibration {names}: missing {missing}, unknown {extra}")
        for cam in self.calibration.cameras:
            img = np.asarray(images[cam.name])
            if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
                raise FrameSetError(f"image {cam.name!r}: expected (H, W, 3) uint8 RGB, got "
                                    f"shape {img.shape} {img.dtype}")
            if img.shape[:2] != (cam.height, cam.width):
                raise FrameSetError(f"image {cam.name!r}: size {img.shape[1]}x{img.shape[0]} "
                                    f"does not match the calibration {cam.width}x{cam.height}")
        for what, maps in (("masks", masks), ("depths", depths)):
            if maps is None:
                continue
            missing = [n for n in names if n not in maps]
            extra = [n for n in maps if n not in names]
            if missing or extra:
                raise FrameSetError(f"{what}: cameras {sorted(maps)} do not match the "
                                    f"calibration {names}: missing {missing}, unknown {extra}")
            for n in names:
                if np.ndim(maps[n]) != 2:
                    raise FrameSetError(f"{what} {n!r}: expected a (H, W) map, got shape "
                                        f"{np.shape(maps[n])}")

    # -- stages ---------------------------------------------------------------------------
    def segment(self, images: Mapping[str, np.ndarray],
                masks: Mapping[str, np.ndarray] | None = None, *,
                learn: bool = True) -> list[np.ndarray]:
        """Label images at processing resolution, one per camera (calibration order);
        ``learn`` off leaves the background model's noise floor alone."""
        if masks is None and isinstance(self.segmenter, BackgroundSegmenter):
            # every view's foreground first: it updates the noise floor that decides the
            # morphology (the noisy-footage opening), then the same cleaning for all views
            seg = self.segmenter
            for cam in self.cameras:
                if not seg.has_background(cam.name):
                    seg.seed(cam.name, images[cam.name], self._seed_unknown(images[cam.name]))
            fgs = [seg.foreground(images[cam.name], cam.name, learn=learn)
                   for cam in self.cameras]
            scfg = seg.config
            if self.noisy and scfg.open_radius != self.config.noisy.open_radius:
                scfg = dataclasses.replace(scfg, open_radius=self.config.noisy.open_radius)
            return [np.asarray(clean_foreground(fg, scfg), np.int32) for fg in fgs]
        out = []
        for cam in self.cameras:
            if masks is not None:
                try:
                    out.append(resize_labels(masks[cam.name], cam.height, cam.width,
                                             f"mask {cam.name!r}"))
                except SegmentationError as exc:
                    raise FrameSetError(str(exc)) from None
            else:
                if isinstance(self.segmenter, GivenSegmenter) and cam.name not in \
                        self.segmenter.masks:
                    raise FrameSetError(f"camera {cam.name!r}: the 'given' segmenter needs "
                                        "masks with the frame set")
                out.append(np.asarray(self.segmenter.segment(images[cam.name], cam.name),
                                      np.int32))
        return out

    def _seed_unknown(self, image: np.ndarray) -> np.ndarray | None:
        """(H, W) bool: the person boxes of a first frame (processing resolution), the
        pixels an online background cannot take from it; ``None`` without
        ``segmentation.bg_seed_boxes`` or a person detector."""
        if not self.config.segmentation.bg_seed_boxes or self.config.method != "dchm":
            return None
        det = self.person_box_detector()
        if det is None:
            return None
        boxes, _ = det.detect_tiled(image, score_threshold=self.config.segmentation.bg_seed_score)
        return boxes_mask(boxes, image.shape[:2], margin=self.config.segmentation.bg_box_pad)

    def estimate_depth(self, images: Mapping[str, np.ndarray], labels: list[np.ndarray],
                       depths: Mapping[str, np.ndarray] | None = None,
                       boards: list[np.ndarray] | None = None,
                       feet: list[ViewFeet] | None = None) -> list[np.ndarray]:
        """Depth maps at processing resolution (metres), one per camera.

        boards: optional cardboard depth per camera made with the depth network's own
        cardboard settings (the second list of :meth:`board_pair`), handed to an
        :class:`~dchm.depth.OnnxDepth` so that it does not compute them again.
        feet: optional feet from person boxes per camera (:meth:`box_feet`); cardboard
        depth stands its boards on them.
        """
        share = boards is not None and isinstance(self.depth, OnnxDepth)
        out = []
        for j, cam in enumerate(self.cameras):
            if depths is not None:
                try:
                    out.append(resize_depth(depths[cam.name], cam.height, cam.width, cam.name))
                except (DepthError, TypeError, ValueError) as exc:
                    raise FrameSetError(f"depth {cam.name!r}: {exc}") from None
                continue
            if isinstance(self.depth, OracleDepth) and cam.name not in self.depth.depths:
                raise FrameSetError(f"camera {cam.name!r}: oracle depth needs depths with the "
                                    "frame set")
            if feet is not None and isinstance(self.depth, CardboardDepth):
                d = view_cardboard(labels[j], self.ground_depth[j], cam, self.depth.config,
                                   **_foot_args(feet, j))
            elif share or (feet is not None and isinstance(self.depth, OnnxDepth)):
                # a network that builds its own boards gets them with the boxes' feet too
                board = boards[j] if share else view_cardboard(  # type: ignore[index]
                    labels[j], self.ground_depth[j], cam, self.depth.config,  # type: ignore[attr-defined]
                    **_foot_args(feet, j))
                d = self.depth.estimate(images[cam.name], cam,  # type: ignore[call-arg]
                                        ground_depth=self.ground_depth[j], mask=labels[j],
                                        cardboard=board)
            else:
                d = self.depth.estimate(images[cam.name], cam,
                                        ground_depth=self.ground_depth[j], mask=labels[j])
            out.append(np.asarray(d, np.float32))
        return out

    # -- the whole frame set --------------------------------------------------------------
    def detect(self, images: Mapping[str, np.ndarray],
               masks: Mapping[str, np.ndarray] | None = None,
               depths: Mapping[str, np.ndarray] | None = None, *,
               learn: bool = True) -> DetectionResult:
        """Detect people in one synchronised frame set.

        images: camera name -> (H, W, 3) uint8 RGB at the calibration's size.
        masks: optional camera name -> (h, w) int labels (replace the segmenter).
        depths: optional camera name -> (h, w) float metres (replace the depth provider).
        learn: whether a learning background model learns from this frame set (pass
            ``False`` for a frame set older than one already learned, or a repeat). A
            camera with no model yet is seeded from it all the same.

        Raises :class:`FrameSetError` when the frame set does not fit the calibration.
        """
        t_all = time.perf_counter()
        tm = dict.fromkeys(STAGES, 0.0)
        self._validate(images, masks, depths)
        cfg = self.config

        t = time.perf_counter()
        small: dict[str, np.ndarray] = {}
        for cam in self.cameras:
            img = np.asarray(images[cam.name])
            if img.shape[:2] != (cam.height, cam.width):
                img = shrink_image(img, cam.width, cam.height)
            small[cam.name] = img
        tm["resize"] = _ms(t)

        t = time.perf_counter()
        labels = self.segment(small, masks, learn=learn)
        pc = cfg.plausibility
        own = masks is None and not isinstance(self.segmenter, GivenSegmenter)
        if pc.blob_filter and own:
            labels = [plausible_blobs(lab, cam, self.calibration.ground,
                                      min_height=pc.min_height, max_height=pc.max_height,
                                      min_width=pc.min_width, foot_margin=pc.foot_margin)[0]
                      for lab, cam in zip(labels, self.cameras, strict=True)]
        boxes = _BoxCache(self, small)
        gone: list[np.ndarray | None] = [None] * len(labels)
        if own and isinstance(self.segmenter, BackgroundSegmenter):
            labels, gone = self._unseen_in_boxes(labels, boxes)
            if self.segmenter.config.bg_ghost_before_detection:
                labels, gone = self._ghosts_out(small, labels, gone)
        learning = own and learn and isinstance(self.segmenter, BackgroundSegmenter)
        if learning:
            # a registered background learns the frame minus the people (selective update)
            for lab, cam in zip(labels, self.cameras, strict=True):
                if not self.segmenter.learns_online(cam.name):  # type: ignore[union-attr]
                    self.segmenter.observe(small[cam.name], cam.name, lab)  # type: ignore[union-attr]
        tm["segment"] = _ms(t)
        names = self.names

        if cfg.method == "footpoint":
            t = time.perf_counter()
            fp = foot_points(labels, self.cameras, cfg.footpoint)
            groups = cluster_foot_points(fp, cfg.footpoint)
            dets = []
            if groups:
                xy = np.stack([g[0] for g in groups])
                score = np.array([g[1] for g in groups])
                inside = crop_to_area(xy, self.calibration.ground, cfg.clustering.ground_margin)
                for i in np.nonzero(inside)[0]:
                    dets.append(Detection(float(xy[i, 0]), float(xy[i, 1]), float(score[i]),
                                          [names[v] for v in groups[i][2]]))
                dets.sort(key=lambda d: -d.confidence)
            tm["cluster"] = _ms(t)
            if learning:
                self._learn_online(small, _with_unseen(labels, gone), None, boxes)
            tm["total"] = _ms(t_all)
            return DetectionResult(dets, tm, dict(zip(names, labels, strict=True)),
                                   learning=self.learning())

        t = time.perf_counter()
        feet = None
        if own and depths is None:
            cut = self.box_feet(small, labels, boxes)
            if cut is not None:
                labels, feet = cut
        gate = depths is None and self.gated
        boards, net_boards = self.board_pair(labels, feet) if gate else (None, None)
        depth = self.estimate_depth(small, labels, depths, net_boards, feet)
        tm["depth"] = _ms(t)

        t = time.perf_counter()
        switched = 0
        if boards is not None:
            depth, stats = self.gate_depth(labels, depth, boards)
            switched = stats.switched
        nc = cfg.noisy
        if depths is None and nc.cut_scales and self.noisy:
            # people whose feet the image's bottom edge cuts off stand nearer than their board
            depth, _ = nearer_cut_masks(labels, depth, self.cameras, scales=nc.cut_scales,
                                        margin=nc.cut_margin, min_pixels=nc.cut_min_pixels,
                                        stride=cfg.fusion.stride)
        tm["gate"] = _ms(t)

        t = time.perf_counter()
        fc = cfg.fusion
        lift = labels
        if self.noisy and cfg.noisy.drop_cut_bottom:
            lift = [_without_cut_bottom(lab) for lab in labels]
        parts = [backproject_foreground(lift[j], depth[j], cam, fc.stride,
                                        image=small[cam.name], view=j, max_depth=fc.max_depth)
                 for j, cam in enumerate(self.cameras)]
        g = Gaussians.concat(parts)
        g = g.subset(height_filter(g, fc.min_height, fc.max_height))
        tm["backproject"] = _ms(t)

        t = time.perf_counter()
        fc, cc = self.effective_filters()
        cover = ground_coverage(g, self.cameras) if fc.min_confirmations > 0 else None
        keep = foreground_filter(g, self.cameras, labels, dilation=fc.filter_dilation,
                                 max_rejections=fc.max_rejections,
                                 confirm_weight=fc.confirm_weight,
                                 min_confirmations=fc.min_confirmations,
                                 unseen_ok=None if cover is None else cover == 0,
                                 depths=depth, occlusion_ratio=fc.occlusion_ratio,
                                 occluded_ok=(None if cover is None
                                              or fc.occluded_max_coverage <= 0
                                              else cover <= fc.occluded_max_coverage))
        g = g.subset(keep)
        tm["filter"] = _ms(t)

        t = time.perf_counter()
        coarse = [resize_labels(lab, rc.height, rc.width)
                  for lab, rc in zip(labels, self.render_cameras, strict=True)]
        ids = match_labels(g, self.render_cameras, coarse, cfg.matching)
        tm["match"] = _ms(t)

        t = time.perf_counter()
        confirmed: set[tuple[int, int]] = set()
        dets = self._cluster(g, ids, labels, cc, feet, kept_masks=confirmed)
        if learning:
            self._learn_online(small, _with_unseen(labels, gone), [
                np.isin(lab, [k for v, k in confirmed if v == j]) & (lab > 0)
                for j, lab in enumerate(labels)], boxes)
        tm["cluster"] = _ms(t)
        tm["total"] = _ms(t_all)
        return DetectionResult(dets, tm, dict(zip(names, labels, strict=True)), switched,
                               dict(zip(names, feet, strict=True)) if feet else {},
                               self.learning())

    def _unseen_in_boxes(self, labels: list[np.ndarray], boxes: _BoxCache
                         ) -> tuple[list[np.ndarray], list[np.ndarray | None]]:
        """``labels`` without the foreground on online views' pixels never yet seen as
        background that no person box of the frame covers (each narrowed to
        ``segmentation.bg_unseen_box_width`` of its width; ``segmentation.bg_unseen_boxes``,
        :meth:`BackgroundSegmenter.unseen_outside`), or, on views whose boxes are not
        trusted, the not yet trusted pixels outside the boxes a search in crops found in the
        blob (:meth:`_searched_untrusted`); blob pieces left smaller than ``segmentation.min_area``
        go too. Also returns, per view, the labels taken out (``None`` where none were)."""
        seg = self.segmenter
        assert isinstance(seg, BackgroundSegmenter)
        drops: list[np.ndarray | None] = [None] * len(labels)
        need = [seg.needs_people(cam.name) for cam in self.cameras]
        if any(need) and boxes.available():
            if seg.config.bg_unseen_boxes:
                for j, (lab, cam) in enumerate(zip(labels, self.cameras, strict=True)):
                    if need[j]:
                        drops[j] = seg.unseen_outside(cam.name, boxes_mask(_narrowed(
                            boxes.get(cam.name), seg.config.bg_unseen_box_width), lab.shape))
            searched = self._searched_untrusted(labels, boxes)
            drops = [d if d is not None else f for d, f in zip(drops, searched, strict=True)]
        out: list[np.ndarray] = []
        gone: list[np.ndarray | None] = []
        for lab, drop in zip(labels, drops, strict=True):
            if drop is None or not (drop & (lab > 0)).any():
                out.append(lab)
                gone.append(None)
                continue
            kept = np.where(drop, 0, lab)
            big = components(kept > 0, int(round(seg.config.min_area * lab.size))) > 0
            kept = np.where(big, kept, 0).astype(np.int32)
            out.append(kept)
            gone.append(np.where(kept == 0, lab, 0).astype(np.int32))
        return out, gone

    def _searched_untrusted(self, labels: list[np.ndarray], boxes: _BoxCache
                            ) -> list[np.ndarray | None]:
        """Per view, (H, W) bool: the not yet trusted pixels to leave out of the blobs that
        a person search in crops found someone in, on online views whose person boxes are
        not trusted (``segmentation.bg_search_crops``); ``None`` where there are none.

        Not yet trusted: seen as background in fewer than ``bg_trust_frames`` frames
        (:meth:`BackgroundSegmenter.untrusted`): the seed's filled-in boxes, and the floor
        where someone the seed boxes missed stood in the first frame. The candidates are the
        blobs holding at least ``segmentation.min_area`` of the image of such pixels, over
        all views, most such pixels first, at most ``bg_search_crops`` of them per frame set
        (one box-detector run each, :meth:`~dchm.person_boxes.PersonBoxDetector.detect_in`
        at ``bg_seed_score``). A blob that holds a found box, narrowed to
        ``bg_unseen_box_width``, keeps of its untrusted pixels those inside it.
        """
        seg = self.segmenter
        assert isinstance(seg, BackgroundSegmenter)
        cfg = seg.config
        out: list[np.ndarray | None] = [None] * len(labels)
        if cfg.bg_search_crops <= 0:
            return out
        low: dict[int, np.ndarray] = {}
        cands: list[tuple[int, int, int]] = []    # (-untrusted pixels, view, label)
        for j, (lab, cam) in enumerate(zip(labels, self.cameras, strict=True)):
            if seg.boxes_trusted(cam.name) or not (lab > 0).any():
                continue
            untrusted = seg.untrusted(cam.name, lab.shape)
            if untrusted is None:
                continue
            hit = np.bincount(lab[untrusted & (lab > 0)], minlength=int(lab.max()) + 1)
            hit[0] = 0
            least = max(1, int(round(cfg.min_area * lab.size)))
            cands += [(-int(hit[i]), j, int(i)) for i in np.flatnonzero(hit >= least)]
            low[j] = untrusted
        if not cands:
            return out
        det = self.person_box_detector()
        assert det is not None
        chosen = sorted(cands)[:cfg.bg_search_crops]
        for j in sorted({v for _, v, _ in chosen}):
            lab, name = labels[j], self.cameras[j].name
            crops = blob_crops(lab, np.array([i for _, v, i in chosen if v == j]),
                               pad=cfg.bg_search_pad)
            found, _ = det.detect_in(boxes.image(name), crops,
                                     score_threshold=cfg.bg_seed_score)
            if not len(found):
                continue
            inside = boxes_mask(_narrowed(found, cfg.bg_unseen_box_width), lab.shape)
            held = np.unique(lab[inside & (lab > 0)])
            drop = low[j] & ~inside & np.isin(lab, held[held > 0])
            out[j] = drop if drop.any() else None
        return out

    def _ghosts_out(self, images: Mapping[str, np.ndarray], labels: list[np.ndarray],
                    gone: list[np.ndarray | None]
                    ) -> tuple[list[np.ndarray], list[np.ndarray | None]]:
        """``labels`` without the ghost blobs of online views (floor where the model still
        holds a person who left: :meth:`BackgroundSegmenter.ghosts`), which would otherwise
        be detected this frame set and absorbed only after it; they join ``gone``, so the
        background still learns them (and absorbs them) as before."""
        seg = self.segmenter
        assert isinstance(seg, BackgroundSegmenter)
        out, back = [], []
        for lab, g, cam in zip(labels, gone, self.cameras, strict=True):
            ids = seg.ghosts(images[cam.name], cam.name, lab) if seg.learns_online(cam.name) \
                else np.zeros(0, np.int32)
            if ids.size == 0:
                out.append(lab)
                back.append(g)
                continue
            drop = np.isin(lab, ids)
            out.append(np.where(drop, 0, lab).astype(np.int32))
            back.append(_put_back(np.where(drop, lab, 0).astype(np.int32), g))
        return out, back

    def _learn_online(self, images: Mapping[str, np.ndarray], labels: list[np.ndarray],
                      confirmed: list[np.ndarray] | None, boxes: _BoxCache) -> None:
        """An online background learns the frame set minus the people (``labels``).

        Person boxes, where found (on noisy footage, or while a view has pixels never seen
        as background), keep people out of the pixels never seen; once they have covered at
        least ``segmentation.bg_box_trust`` of the pixels of the people the detections
        stood on (``confirmed``: per view, (H, W) bool; a running mean, the box detector's
        recall on this site measured without labels), they alone keep people out, and
        foreground away from every person (light on glass, a reflection) is learned.
        """
        seg = self.segmenter
        assert isinstance(seg, BackgroundSegmenter)
        for j, (lab, cam) in enumerate(zip(labels, self.cameras, strict=True)):
            if not seg.learns_online(cam.name):
                continue
            people = None
            if (seg.needs_people(cam.name) or self.box_feet_on) and boxes.available():
                people = boxes_mask(boxes.get(cam.name), lab.shape,
                                    margin=self.config.segmentation.bg_box_pad)
                if confirmed is not None and confirmed[j].any():
                    seg.note_box_coverage(cam.name, float(people[confirmed[j]].mean()))
            seg.observe(images[cam.name], cam.name, lab, people=people)

    def learning(self) -> LearningState | None:
        """The background model's learning state over this detector's cameras
        (:class:`~dchm.segmentation.LearningState`); ``None`` for segmenters that do not
        learn (given masks, YOLO-seg)."""
        if isinstance(self.segmenter, BackgroundSegmenter):
            return self.segmenter.learning(self.names)
        return None

    @property
    def gated(self) -> bool:
        """True when the consistency gate runs: a depth network (not cardboard or oracle
        depth) and ``config.depth.consistency_gate``."""
        return bool(self.config.depth.consistency_gate) and not isinstance(
            self.depth, (CardboardDepth, OracleDepth))

    def cardboards(self, labels: list[np.ndarray],
                   feet: list[ViewFeet] | None = None) -> list[np.ndarray]:
        """Cardboard depth per camera at processing resolution (``config.depth`` settings;
        ``feet``: feet from person boxes per camera, :meth:`box_feet`)."""
        return [view_cardboard(lab, self.ground_depth[j], cam, self.config.depth,
                               **_foot_args(feet, j))
                for j, (lab, cam) in enumerate(zip(labels, self.cameras, strict=True))]

    @property
    def box_feet_on(self) -> bool:
        """Whether feet come from person boxes too (``config.box_feet``: on, off, or auto:
        where the stricter filters for noisy footage are, :attr:`noisy`)."""
        mode = self.config.box_feet.mode
        return self.config.method == "dchm" and (mode == "on" or (mode == "auto" and self.noisy))

    def person_box_detector(self) -> PersonBoxDetector | None:
        """The person detector (loaded at first need); ``None`` when the model is missing."""
        if self._person_boxes is None and not self._boxes_missing:
            try:
                self._person_boxes = shared_person_boxes()
            except PersonBoxError as exc:
                self._boxes_missing = True
                log.warning("box feet off: %s", exc)
        return self._person_boxes

    def box_feet(self, images: Mapping[str, np.ndarray], labels: list[np.ndarray],
                 boxes: _BoxCache | None = None
                 ) -> tuple[list[np.ndarray], list[ViewFeet]] | None:
        """Per camera, the labels with blobs cut per person box and the feet the boxes give
        (:func:`dchm.box_feet.box_feet`), or ``None`` when :attr:`box_feet_on` is false or
        there is no person detector. ``images`` and ``labels`` at processing resolution;
        ``boxes``: this frame set's person boxes when already found."""
        if not self.box_feet_on:
            return None
        boxes = boxes or _BoxCache(self, images)
        if not boxes.available():
            return None
        bc = self.config.box_feet
        out_labels, out_feet = [], []
        for lab, cam in zip(labels, self.cameras, strict=True):
            lab = np.asarray(lab)
            if not (lab > 0).any():
                out_labels.append(lab)
                out_feet.append(ViewFeet())
                continue
            new, vf = box_feet(lab, boxes.get(cam.name), core=bc.core, contain=bc.contain,
                               top_margin=bc.top_margin, bottom_margin=bc.bottom_margin,
                               min_gap=bc.min_gap, foot_shift=bc.foot_shift,
                               separation=bc.split_separation,
                               min_pixels=bc.split_min_pixels)
            out_labels.append(new.astype(np.int32, copy=False))
            out_feet.append(vf)
        return out_labels, out_feet

    def board_pair(self, labels: list[np.ndarray],
                   feet: list[ViewFeet] | None = None
                   ) -> tuple[list[np.ndarray], list[np.ndarray] | None]:
        """The gate's cardboard boards (:meth:`cardboards`) and, for an
        :class:`~dchm.depth.OnnxDepth` whose card differs from ``config.depth`` only in the
        board offset (or not at all), the network's boards from the same feet (one
        :func:`~dchm.depth.cardboard_boards` call per view); ``None`` for other providers,
        which build their own. ``feet``: feet from person boxes per camera
        (:meth:`box_feet`), used by both."""
        dc = self.config.depth
        nc = self.depth.config if isinstance(self.depth, OnnxDepth) else None
        if nc is None or (nc.cardboard_window, nc.cardboard_half_width) != (
                dc.cardboard_window, dc.cardboard_half_width):
            return self.cardboards(labels, feet), None
        pairs = [cardboard_boards(np.asarray(lab), np.asarray(self.ground_depth[j], np.float32),
                                  dc.cardboard_window, cam=cam,
                                  half_width=dc.cardboard_half_width,
                                  offsets=(dc.cardboard_offset, nc.cardboard_offset),
                                  **_foot_args(feet, j))
                 for j, (lab, cam) in enumerate(zip(labels, self.cameras, strict=True))]
        return [p[0] for p in pairs], [p[1] for p in pairs]

    def gate_depth(self, labels: list[np.ndarray], depth: list[np.ndarray],
                   boards: list[np.ndarray] | None = None
                   ) -> tuple[list[np.ndarray], GateStats]:
        """Per mask, the network's depth or the cardboard depth (``boards``, default
        :meth:`cardboards`), whichever the other views confirm
        (:func:`dchm.consistency.select_consistent_depth`); processing resolution."""
        if boards is None:
            boards = self.cardboards(labels)
        return select_consistent_depth(labels, depth, boards, self.cameras,
                                       margin=self.config.depth.gate_margin,
                                       stride=self.config.fusion.stride)

    @property
    def noisy(self) -> bool:
        """Whether the stricter filters for noisy real footage are in force
        (``config.noisy``: on, off, or auto from the background model's noise floor)."""
        nc = self.config.noisy
        if nc.mode != "auto":
            return nc.mode == "on"
        level = (self.segmenter.noise_floor()
                 if isinstance(self.segmenter, BackgroundSegmenter) else float("nan"))
        return bool(np.isfinite(level) and level > nc.noise_level)

    def effective_filters(self) -> tuple[FusionConfig, ClusteringConfig]:
        """The fusion and clustering settings this frame set uses: the configured ones, or
        with ``config.noisy``'s stricter values when :attr:`noisy`."""
        fc, cc, nc = self.config.fusion, self.config.clustering, self.config.noisy
        if not self.noisy:
            return fc, cc
        return (dataclasses.replace(fc, min_confirmations=nc.min_confirmations,
                                    confirm_weight=nc.confirm_weight,
                                    filter_dilation=nc.filter_dilation),
                dataclasses.replace(cc, min_confidence=nc.min_confidence,
                                    multiview_confidence=nc.multiview_confidence,
                                    nms_radius=nc.nms_radius))

    def _cluster(self, g: Gaussians, ids: np.ndarray, labels: list[np.ndarray],
                 cc: ClusteringConfig | None = None,
                 feet: list[ViewFeet] | None = None, *,
                 kept_masks: set[tuple[int, int]] | None = None) -> list[Detection]:
        """The detections of the matched points; ``kept_masks``, when given, receives the
        ``(view, label)`` masks that gave a kept detection ``min_samples`` points."""
        cc = cc or self.config.clustering
        xy = g.means[:, :2]
        clusters = split_by_masks(cluster_by_id(xy, ids, cc), xy, g.view, g.label,
                                  separation=cc.split_separation,
                                  min_points=cc.split_min_points, tau_cluster=cc.tau_cluster)
        if not clusters:
            return []
        counts = cluster_view_counts(clusters, g.view, len(self.cameras))
        conf = cluster_confidence(clusters, g.view, self.cameras, self.config.fusion.stride, cc,
                                  counts=counts)
        centres = np.stack([c.centre for c in clusters])
        multiview = (counts >= cc.min_samples).sum(axis=1) >= 2
        ok = conf >= np.where(multiview, min(cc.multiview_confidence, cc.min_confidence),
                              cc.min_confidence)
        if cc.one_mask_one_person and ok.any():
            ok &= ~self._placed_twice(clusters, g, counts, ok & multiview, ok & ~multiview,
                                      cc.min_samples, cc.placed_twice_lateral, labels)
        if feet is not None:
            ok |= self._boxed_singles(clusters, centres, g, conf, counts, ok, ~multiview,
                                      feet, cc.min_samples, labels)
        ok &= crop_to_area(centres, self.calibration.ground, cc.ground_margin)
        pc = self.config.plausibility
        if pc.view_support and ok.any():
            idx = np.nonzero(ok)[0]
            seen, confirmed = view_support(centres[idx], self.cameras, labels,
                                           dilation=pc.support_dilation,
                                           min_hits=pc.support_min_hits)
            if pc.support == "points":
                # views that gave the cluster points of their own, not just foreground
                confirmed = (counts[idx] >= cc.min_samples).sum(axis=1)
            ok[idx] = confirmed >= np.minimum(pc.min_views, seen)
        idx = np.nonzero(ok)[0]
        if cc.position == "bearings" and idx.size:
            centres[idx] = bearing_positions(
                centres[idx], xy, g.view, self.camera_ground_xy, lateral=cc.bearing_lateral,
                depth_window=cc.bearing_depth_window, min_points=cc.bearing_min_points,
                depth_weight=cc.bearing_depth_weight, iterations=cc.bearing_iterations,
                max_points=cc.bearing_max_points)[0]
            ok[idx] = crop_to_area(centres[idx], self.calibration.ground, cc.ground_margin)
            idx = np.nonzero(ok)[0]
        keep = idx[ground_nms(centres[idx], conf[idx], cc.nms_radius)]
        kept = [clusters[i] for i in keep]
        per_mask = mask_counts(kept, g.view, g.label)
        if kept_masks is not None:
            kept_masks.update(mask_owners(kept, g.view, g.label, cc.min_samples, per_mask))
        names = self.names
        dets = []
        owners = cluster_view_masks(kept, g.view, g.label, cc.min_samples, per_mask)
        for i, own in zip(keep, owners, strict=True):
            views = [names[v] for v in np.nonzero(counts[i] >= cc.min_samples)[0]]
            dets.append(Detection(float(centres[i, 0]), float(centres[i, 1]), float(conf[i]),
                                  views, {names[v]: lab for v, lab in sorted(own.items())}))
        return dets

    def _placed_twice(self, clusters: list[Cluster], g: Gaussians, counts: np.ndarray,
                      placed: np.ndarray, single: np.ndarray, min_points: int,
                      lateral: float, labels: list[np.ndarray]) -> np.ndarray:
        """(K,) bool: the clusters with one view's points (``single``) that place a person a
        cluster of several views (``placed``, passing) already placed. The single cluster's
        main mask (:func:`dchm.clustering.dominant_masks`) gave that cluster at least
        ``min_points`` points too, and that cluster lies within ``lateral`` metres of the
        single cluster's ray from the mask's camera (ground plane): one mask's points at two
        depths along one ray are one person whose depth that view got wrong (a ghost's floor
        patch below their feet at a cold start), while two people side by side in one
        merged blob lie on different rays. Only masks that hold pixels whose background the
        view has not yet learned (:meth:`BackgroundSegmenter.untrusted`; a registered
        background has none): where it has, two depths in one mask are two people."""
        out = np.zeros(len(clusters), bool)
        seg = self.segmenter
        if not placed.any() or not single.any() or not isinstance(seg, BackgroundSegmenter):
            return out
        low = [seg.untrusted(cam.name, lab.shape)
               for cam, lab in zip(self.cameras, labels, strict=True)]
        if all(x is None for x in low):
            return out
        idx_p = np.nonzero(placed)[0]
        taken = mask_owners([clusters[j] for j in idx_p], g.view, g.label, min_points)
        idx = np.nonzero(single)[0]
        dom = dominant_masks([clusters[i] for i in idx], g.view, g.label, len(self.cameras),
                             counts[idx])
        for k, i in enumerate(idx):
            key = (int(dom[k, 0]), int(dom[k, 1]))
            view_low = low[key[0]]
            if key not in taken or view_low is None or not (
                    view_low & (labels[key[0]] == key[1])).any():
                continue
            cam = self.camera_ground_xy[key[0]]
            ray = clusters[i].centre - cam
            norm = float(np.hypot(ray[0], ray[1]))
            if norm <= 0:
                continue
            other = np.stack([clusters[idx_p[j]].centre for j in taken[key]]) - cam
            across = np.abs(ray[0] * other[:, 1] - ray[1] * other[:, 0]) / norm
            out[i] = bool((across < lateral).any())
        return out

    def _boxed_singles(self, clusters: list[Cluster], centres: np.ndarray, g: Gaussians,
                       conf: np.ndarray, counts: np.ndarray, passed: np.ndarray,
                       single: np.ndarray, feet: list[ViewFeet], min_points: int,
                       labels: list[np.ndarray]) -> np.ndarray:
        """(K,) bool: of the clusters (``centres``: their (K, 2) ground positions, metres),
        those with one view's points (``single``) that a person box
        vouches for at ``config.box_feet.boxed_confidence``: a box holds the mask that gave
        most of their points, and no cluster that passes on its own (``passed``) has
        ``min_points`` points of that mask or stands on it in that view (one mask is one
        person: a second cluster from it is the same person placed twice)."""
        bc = self.config.box_feet.boxed_confidence
        out = np.zeros(len(clusters), bool)
        cand = single & ~passed & (conf >= bc)
        if not cand.any():
            return out
        idx = np.nonzero(cand)[0]
        dom = dominant_masks([clusters[i] for i in idx], g.view, g.label, len(self.cameras),
                             counts[idx])
        taken = mask_owners([c for c, on in zip(clusters, passed, strict=True) if on],
                            g.view, g.label, min_points)
        placed = centres[passed]
        for k, i in enumerate(idx):
            v, lab = int(dom[k, 0]), int(dom[k, 1])
            if v < 0 or lab not in feet[v].boxed or (v, lab) in taken:
                continue
            if len(placed):  # a person the other views placed stands on this mask
                _, on = view_support(placed, [self.cameras[v]], [labels[v] == lab],
                                     dilation=0)
                if on.any():
                    continue
            out[i] = True
        return out


class _BoxCache:
    """One frame set's person boxes per camera (processing resolution), found at first need
    with ``config.box_feet.score_threshold``."""

    def __init__(self, detector: Detector, images: Mapping[str, np.ndarray]) -> None:
        self._detector, self._images = detector, images
        self._boxes: dict[str, np.ndarray] = {}

    def available(self) -> bool:
        """Whether a person detector is there (loaded at first need)."""
        return self._detector.person_box_detector() is not None

    def image(self, name: str) -> np.ndarray:
        """Camera ``name``'s (H, W, 3) uint8 RGB frame at processing resolution."""
        return self._images[name]

    def get(self, name: str) -> np.ndarray:
        """(N, 4) float32 ``x1, y1, x2, y2`` boxes of camera ``name``."""
        if name not in self._boxes:
            det = self._detector.person_box_detector()
            assert det is not None
            self._boxes[name] = det.detect(
                self._images[name],
                score_threshold=self._detector.config.box_feet.score_threshold)[0]
        return self._boxes[name]


def _foot_args(feet: list[ViewFeet] | None, j: int) -> dict[str, dict[int, np.ndarray] | None]:
    """The cardboard's ``foot_floor`` / ``foot_rows`` arguments for view ``j``."""
    return foot_args(feet[j] if feet is not None else None)


def _narrowed(boxes: np.ndarray, fraction: float) -> np.ndarray:
    """(N, 4) ``x1, y1, x2, y2`` boxes narrowed to ``fraction`` of their width about their
    centre (heights kept)."""
    b = np.asarray(boxes, np.float64).reshape(-1, 4).copy()
    cx, half = (b[:, 0] + b[:, 2]) / 2, (b[:, 2] - b[:, 0]) / 2 * fraction
    b[:, 0], b[:, 2] = cx - half, cx + half
    return b


def _with_unseen(labels: list[np.ndarray], gone: list[np.ndarray | None]
                 ) -> list[np.ndarray]:
    """Per view, ``labels`` with the labels :meth:`Detector._unseen_in_boxes` and
    :meth:`Detector._ghosts_out` took out (``gone``) put back under new ids, so that the
    background learns from all of its foreground (and absorbs its ghosts), as it would
    without ``segmentation.bg_unseen_boxes`` and ``bg_ghost_before_detection``."""
    return [_put_back(lab, g) for lab, g in zip(labels, gone, strict=True)]


def _put_back(labels: np.ndarray, gone: np.ndarray | None) -> np.ndarray:
    """(H, W) ``labels`` with the labels of ``gone`` (taken out of them, or ``None``) back
    where ``labels`` has none, their ids shifted past ``labels``' own."""
    if gone is None:
        return labels
    back = (labels == 0) & (gone > 0)
    return np.where(back, gone + int(labels.max()), labels).astype(np.int32)


def _without_cut_bottom(labels: np.ndarray) -> np.ndarray:
    """(H, W) labels with the blobs that touch the bottom image row removed: their feet are
    out of the picture, so cardboard depth puts them too far from the camera."""
    cut = bottom_cut_labels(labels)
    if cut.size == 0:
        return labels
    return np.where(np.isin(labels, cut), 0, labels)


def _ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1000.0
