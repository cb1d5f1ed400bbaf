"""Training settings: one dataclass per stage, with the paper's defaults where known.

Every threshold of the training side is a named, documented field here; functions take the
dataclass, never loose literals. Values the paper (DCHM, ICCV 2025) does not state are
documented guesses and say so.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

__all__ = ["GSConfig", "FilterConfig", "NetConfig", "FinetuneConfig", "CompensationConfig",
           "TrainConfig", "TrainingConfigError", "train_config_from_dict"]


class TrainingConfigError(ValueError):
    """A training config field is out of range; the message names the field."""


def _positive(obj: object, *names: str) -> None:
    for n in names:
        v = getattr(obj, n)
        if not v > 0:
            raise TrainingConfigError(f"{type(obj).__name__}: field '{n}' must be > 0, got {v!r}")


def _non_negative(obj: object, *names: str) -> None:
    for n in names:
        v = getattr(obj, n)
        if not v >= 0:
            raise TrainingConfigError(f"{type(obj).__name__}: field '{n}' must be >= 0, got {v!r}")


@dataclass(frozen=True)
class GSConfig:
    """Superpixel-wise Gaussian Splatting of one frame (``training.gs.optimize_frame``).

    Resolution and budget
    ---------------------
    processing_width: images, masks and cameras are resized so the width is at most this
        many pixels (aspect kept) before optimisation; 0 = native resolution. Default 240
        (1/8 of 1920, 2/3 of Terrace's 360; the shipped model was trained at 240). At 320
        a Terrace frame cost 26 s of GS at 30 iterations on the loaded 2-core machine.
    iterations: Adam steps per frame. Default 20: GS starts from the network's depth
        (``TrainConfig.init_from_network_first_loop``) and settles in a few dozen steps;
        this keeps a 3-loop site run under 30 minutes on a 2-core CPU (the shipped model
        used 25; the earlier default 150 took hours on a real site).

    Initialisation (paper: SLIC, K = 30 superpixels per person)
    -----------------------------------------------------------
    superpixels: True = superpixel-wise GS (the paper); False = the pixel-wise ablation:
        every ``pixel_stride``-th mask pixel seeds its own ray, and the photometric target is
        the raw image instead of superpixel means.
    pixel_stride: sampling stride of the pixel-wise ablation, pixels (guess 3).
    n_superpixels: SLIC segments per person mask (paper: 30).
    slic_compactness: SLIC compactness (scikit-image units; guess 10).
    min_superpixel_area: superpixels smaller than this (pixels, processing resolution) are
        skipped.
    samples_per_ray: stratified uniform depth samples along each superpixel-centre ray
        (guess 12; 24 doubled the Gaussians for no gain on the synthetic frame).
    depth_range: (d_min, d_max) metres for the samples; None = the range of the view's
        calibrated ground depth (min..max over ground pixels) grown by 10 % at both ends.
    max_height: samples are kept to the site volume, the ground area (grown by
        ``site_margin`` metres) from z = 0 to this height (metres, guess 2.2: taller than a
        person), so each ray's uniform samples cover only its stretch where a person can
        be; 0 = no volume clipping (the whole depth range).
    site_margin: growth of the ground area for that volume, metres (guess 1.0).
    init_depth_band: with an initial depth map (loops 2 and 3), samples are spread over
        ``depth +- init_depth_band`` metres (guess 0.5 m) instead of the whole range.
    init_depth_samples: samples per ray in that band.
    init_opacity: opacity of a new Gaussian (low, so optimisation chooses; 0.05).
    scale_factor: multiplier on the paper's circle radius ``r = sqrt(area / pi)`` pixels
        converted to metres at the sample depth (``r * depth / f``).
    visibility_dilation: person masks of the other views are dilated by this many pixels
        before the visibility test of the samples (mask boundaries are uncertain; 1).

    Loss (L = L_sp + lambda_m L_m + lambda_d L_d + lambda_o L_o)
    --------------------------------------------------------------
    lambda_mask: weight of the mask L2 between rendered alpha and the binary mask (guess 1.0).
    lambda_depth_var: weight of the per-instance rendered depth variance, metres^2 (guess 0.1;
        0.1 beat 0.01 and 1.0 on the toy scene of tests/test_gs.py).
    lambda_opacity: weight of the opacity binarisation ``mean(o (1 - o))`` (guess 0.01).

    Optimiser and pruning
    ---------------------
    lr_means: Adam learning rate of the means, metres (guess 0.01).
    lr_scales: of the log-scales (guess 0.01).
    lr_quats: of the raw quaternions (guess 0.005).
    lr_opacities: of the opacity logits (guess 0.2: with a short schedule, 0.05 left most
        opacities near their start and the depth readout blurred).
    lr_colors: of the colour logits (guess 0.02).
    prune_opacity: Gaussians with opacity below this are removed (guess 0.02; 3DGS uses
        0.005 over a far longer schedule).
    prune_every: pruning period, iterations (guess 25).

    Rasteriser
    ----------
    cpu_threads: torch intra-op threads while a frame is optimised on the CPU (restored
        afterwards); 0 = leave torch's setting. Default 1: the per-frame work is many small
        tensor ops, where one thread beat two by 4.6x (2.6 s vs 12 s, 2-core machine under
        load); parallelise across frames instead.
    depth_readout: the depth map handed on: "median" (depth where the accumulated opacity
        reaches 0.5, our choice: less biased by semi-transparent Gaussians behind the
        surface) or "mean" (alpha-normalised expected depth, 3DGS style).
    near: z-depth near plane, metres.
    radius_clip: largest splat radius in pixels (3 sigma, clipped) at processing resolution.
    """

    processing_width: int = 240
    iterations: int = 20
    superpixels: bool = True
    pixel_stride: int = 3
    n_superpixels: int = 30
    slic_compactness: float = 10.0
    min_superpixel_area: int = 4
    samples_per_ray: int = 12
    depth_range: tuple[float, float] | None = None
    max_height: float = 2.2
    site_margin: float = 1.0
    init_depth_band: float = 0.5
    init_depth_samples: int = 5
    init_opacity: float = 0.05
    scale_factor: float = 1.0
    visibility_dilation: int = 1
    lambda_mask: float = 1.0
    lambda_depth_var: float = 0.1
    lambda_opacity: float = 0.01
    lr_means: float = 0.01
    lr_scales: float = 0.01
    lr_quats: float = 0.005
    lr_opacities: float = 0.2
    lr_colors: float = 0.02
    prune_opacity: float = 0.02
    prune_every: int = 25
    cpu_threads: int = 1
    depth_readout: Literal["median", "mean"] = "median"
    near: float = 0.1
    radius_clip: int = 24

    def __post_init__(self) -> None:
        _non_negative(self, "processing_width", "iterations", "min_superpixel_area",
                      "init_depth_band", "visibility_dilation", "cpu_threads", "max_height",
                      "site_margin", "lambda_mask",
                      "lambda_depth_var", "lambda_opacity", "prune_opacity")
        _positive(self, "n_superpixels", "pixel_stride", "slic_compactness", "samples_per_ray",
                  "init_depth_samples", "scale_factor", "lr_means", "lr_scales", "lr_quats",
                  "lr_opacities", "lr_colors", "prune_every", "near", "radius_clip")
        if not 0.0 < self.init_opacity < 1.0:
            raise TrainingConfigError(
                f"GSConfig: field 'init_opacity' must be in (0, 1), got {self.init_opacity!r}")
        if self.depth_range is not None:
            lo, hi = (float(v) for v in self.depth_range)
            if not (0.0 < lo < hi):
                raise TrainingConfigError(
                    f"GSConfig: field 'depth_range' must be (d_min, d_max) with "
                    f"0 < d_min < d_max, got {self.depth_range!r}")
            object.__setattr__(self, "depth_range", (lo, hi))
        if self.depth_readout not in ("median", "mean"):
            raise TrainingConfigError(f"GSConfig: field 'depth_readout' must be 'median' or "
                                      f"'mean', got {self.depth_readout!r}")


@dataclass(frozen=True)
class FilterConfig:
    """Pseudo-depth filtering (``training.filtering``).

    tau: cross-view depth-consistency threshold, metres: a pixel is kept when
        ``|d_s->r - d_r| < tau`` in at least ``min_consistent_views`` other views. We do
        not have the paper's number; 0.3 m (about a body's thickness) is our choice. On a
        synthetic 6-camera frame tau = 0.2 / 0.5 / 1.0 m kept 19 / 23 / 25 % of the mask
        pixels at the same AbsRel (0.033): the filter is limited by visibility, not tau.
    min_consistent_views: other views that must agree (paper: at least one).
    min_alpha: rendered alpha below this makes a pixel invalid (no surface, guess 0.5).
    foreground_dilation: other views' person masks are dilated by this many pixels before
        the cross-view foreground test (boundary tolerance; 0 = exact masks).
    agreement_filter: in the training loop (``training.loop``), a mask's valid pseudo-depth
        is kept only when, lifted to 3D, it lands on the other views' foreground at least
        as often as cardboard depth on the same pixels does
        (:func:`dchm.consistency.instance_agreement`; label-free, our addition for real
        masks, where GS on a false blob can be self-consistent and still wrong).
    """

    tau: float = 0.3
    min_consistent_views: int = 1
    min_alpha: float = 0.5
    foreground_dilation: int = 1
    agreement_filter: bool = True

    def __post_init__(self) -> None:
        if not isinstance(self.agreement_filter, bool):
            raise TrainingConfigError(f"FilterConfig: field 'agreement_filter' must be a bool, "
                                      f"got {self.agreement_filter!r}")
        _positive(self, "tau", "min_consistent_views")
        _non_negative(self, "foreground_dilation")
        if not 0.0 <= self.min_alpha <= 1.0:
            raise TrainingConfigError(
                f"FilterConfig: field 'min_alpha' must be in [0, 1], got {self.min_alpha!r}")


# -- depth network, fine-tuning, compensation, the loop (training part 2) -------------------
_IMAGENET_MEAN = (0.485, 0.456, 0.406)
_IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass(frozen=True)
class NetConfig:
    """The depth network (``training.depthnet.DepthNet``) and its ONNX input contract.

    input_height, input_width: network input size (card ``input_size = [H, W]``); both must
        be divisible by ``2 ** (len(widths) - 1)``. Default 160 x 288 (16:9, a sixth of
        1080p rows; a standing person 10 m away keeps ~25 rows).
    widths: channels per U-Net level (4 levels, 0.49 M parameters, ~2 MB ONNX, 26 ms per
        view in onnxruntime on 2 CPU threads). On the site of bench/train_bench.py (loop-1
        pseudo-depth, 30 epochs, 10 test frames) these widths against (8, 16, 32, 64)
        (12 ms per view): depth AbsRel 0.058 vs 0.059, MODA 83.0 vs 82.0 (cardboard 81.5),
        measured with the earlier absolute anchor terms. The smaller net underfit the
        pixels where cardboard is wrong (their training error 3.36 -> 2.99 m, target 1.41 m).
    norm_groups: GroupNorm groups per block (batch sizes are tiny, so no BatchNorm).
    mean, std: RGB normalisation after scaling to [0, 1] (ImageNet statistics).
    extra_channels: extra input channels, in order (card ``extra_channels``); default
        ``ground_depth``, ``mask``, ``cardboard`` (:func:`dchm.depth.cardboard_depth`, the
        detector's geometric baseline, which is then the prior on person pixels: an
        untrained network reproduces cardboard depth and training learns corrections) and
        ``board_height`` (:func:`dchm.depth.board_height`, each person pixel's height on
        its board: a pixel standing above ~2 m belongs to someone farther whose feet are
        hidden; on the bench site 80-100 % of cardboard pixels above 1.8 m are >10 % too
        near). With it, loop-1 pseudo-depth and 30 epochs gave test misalignment 3.26 m
        (without it, the bench's loop 1: 3.46 m; cardboard 3.41 m; both with the earlier
        absolute anchor terms).
    depth_scale: metres per output unit and divisor of the ground-depth channel (10 m).
    max_log_residual: the log-ratio to the prior is clipped to +- this (e^3 ~ 20x).
    sky_prior: prior depth (units of depth_scale) where no calibrated ground is seen.
    foot_search: on person pixels the prior is the ground depth of the nearest non-person
        pixel below, searched over this fraction of the input height (0.5).
    foot_window: then the smallest such depth among person pixels within +- this many
        columns is taken (4 columns of 288 ~ a body half-width at 10 m).
    min_depth: output floor, metres.
    head_init_std: std of the residual head's random initial weights (small: an untrained
        network starts near the ground-depth prior, but is still randomly initialised).
    """

    input_height: int = 160
    input_width: int = 288
    widths: tuple[int, ...] = (16, 32, 64, 128)
    norm_groups: int = 8
    mean: tuple[float, float, float] = _IMAGENET_MEAN
    std: tuple[float, float, float] = _IMAGENET_STD
    extra_channels: tuple[str, ...] = ("ground_depth", "mask", "cardboard", "board_height")
    depth_scale: float = 10.0
    max_log_residual: float = 3.0
    sky_prior: float = 2.0
    foot_search: float = 0.5
    foot_window: int = 4
    min_depth: float = 0.1
    head_init_std: float = 1e-3

    def __post_init__(self) -> None:
        _positive(self, "input_height", "input_width", "norm_groups", "depth_scale",
                  "max_log_residual", "sky_prior", "foot_search", "min_depth")
        _non_negative(self, "head_init_std", "foot_window")
        object.__setattr__(self, "widths", tuple(int(w) for w in self.widths))
        object.__setattr__(self, "extra_channels", tuple(self.extra_channels))
        object.__setattr__(self, "mean", tuple(float(v) for v in self.mean))
        object.__setattr__(self, "std", tuple(float(v) for v in self.std))
        if len(self.widths) < 2 or min(self.widths) <= 0:
            raise TrainingConfigError(f"NetConfig: field 'widths' needs >= 2 positive values, "
                                      f"got {self.widths!r}")
        div = 2 ** (len(self.widths) - 1)
        if self.input_height % div or self.input_width % div:
            raise TrainingConfigError(
                f"NetConfig: input size {self.input_height}x{self.input_width} must be "
                f"divisible by {div} (2 ** (levels - 1))")
        if "cardboard" in self.extra_channels and "mask" not in self.extra_channels:
            raise TrainingConfigError("NetConfig: field 'extra_channels': 'cardboard' needs "
                                      "'mask' too")
        if "ground_depth" not in self.extra_channels:
            raise TrainingConfigError("NetConfig: field 'extra_channels' must include "
                                      "'ground_depth' (the residual prior)")
        if "board_height" in self.extra_channels and "cardboard" not in self.extra_channels:
            raise TrainingConfigError("NetConfig: field 'extra_channels': 'board_height' needs "
                                      "'cardboard' too")
        bad = [c for c in self.extra_channels
               if c not in ("ground_depth", "mask", "cardboard", "board_height")]
        if bad:
            raise TrainingConfigError(f"NetConfig: unknown extra channels {bad}")
        if len(self.mean) != 3 or len(self.std) != 3 or min(self.std) <= 0:
            raise TrainingConfigError("NetConfig: fields 'mean' and 'std' need 3 values, std > 0")

    def to_dict(self) -> dict:
        from dataclasses import asdict

        return asdict(self)

    def input_contract(self) -> dict:
        """The model-card fields that define the network input (docs/ARCHITECTURE.md):
        what ``dchm.depth.network_input`` reads and what the exported card records."""
        return {
            "input_size": [self.input_height, self.input_width],
            "mean": list(self.mean),
            "std": list(self.std),
            "extra_channels": list(self.extra_channels),
            "depth_scale": float(self.depth_scale),
        }

    @classmethod
    def from_dict(cls, d: dict) -> NetConfig:
        import dataclasses

        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: (tuple(v) if isinstance(v, list) else v)
                      for k, v in d.items() if k in names})


@dataclass(frozen=True)
class FinetuneConfig:
    """Fine-tuning of the depth network on pseudo-depth (``training.finetune``).

    Loss = L_si(valid pseudo-depth pixels) + ground_weight * L_ground(ground pixels):
    L_si is Eigen et al.'s scale-invariant log loss ``mean(e^2) - si_lambda mean(e)^2`` with
    ``e = log d_pred - log d_target`` over one view's valid pixels; L_ground the mean
    ``(log d_pred - log d_ground)^2`` over background pixels that see calibrated ground
    (squared: an absolute pull pinned the residual net to its prior, see training/finetune.py).

    epochs: passes over the loop's training views per loop (each loop fine-tunes further,
        so 3 loops make 18). Default 6, chosen for the 30-minute budget of a site run on a
        2-core CPU (terrace-dev, 16 frames x 4 views: 0.38 s per view and epoch at 144x176
        on the loaded machine). The shipped model used 30. Measured earlier: on the site
        of bench/train_bench.py (60 views, loop-1 pseudo-depth) 4 / 30 / 100 epochs gave
        test-split depth AbsRel 0.068 / 0.067 / 0.065 and misalignment 3.58 / 3.52 /
        3.37 m (cardboard: 0.068, 3.55 m), measured with the earlier absolute anchor
        terms; 4 epochs (one loop) left the network at the cardboard prior.
    batch_size: views per step.
    lr, weight_decay: AdamW settings.
    si_lambda: Eigen's lambda (0.5 in Eigen et al. 2014; 1 = fully scale invariant).
    ground_weight: weight of the ground term (0.5: anchors the metric scale).
    prior_weight: weight of a squared-log pull towards the cardboard channel on person pixels
        without valid pseudo-depth (only with that channel): where the views give no
        evidence the network keeps the geometric baseline rather than drifting.
    min_valid_pixels: a view with fewer valid pseudo-depth pixels (network resolution)
        contributes only its ground term.
    hflip: random horizontal flips (all channels together) as augmentation.
    grad_clip: gradient-norm clip.
    """

    epochs: int = 6
    batch_size: int = 4
    lr: float = 1e-3
    weight_decay: float = 1e-4
    si_lambda: float = 0.5
    ground_weight: float = 0.5
    prior_weight: float = 0.1
    min_valid_pixels: int = 10
    hflip: bool = True
    grad_clip: float = 1.0

    def __post_init__(self) -> None:
        _positive(self, "epochs", "batch_size", "lr", "grad_clip")
        _non_negative(self, "weight_decay", "ground_weight", "prior_weight", "min_valid_pixels")
        if not 0.0 <= self.si_lambda <= 1.0:
            raise TrainingConfigError(
                f"FinetuneConfig: field 'si_lambda' must be in [0, 1], got {self.si_lambda!r}")


@dataclass(frozen=True)
class CompensationConfig:
    """Detection compensation (``training.compensation``).

    The paper names tau_pcs (points a projected group needs) and tau_m (overlap above which
    a group counts as already detected); their values are not restated here, so these are
    our documented choices.

    tau_pcs: a projected group (one source person) becomes a candidate with at least this
        many inlier points after DBSCAN, counted at ``point_step`` subsampling (guess 40).
    tau_m: a candidate whose hull overlaps existing masks of the view by more than this
        fraction of its area is already covered (guess 0.3).
    point_step: source person pixels are subsampled every ``point_step`` pixels per axis.
    dbscan_eps: DBSCAN radius on the target image, as a fraction of the image diagonal
        (0.02). Points outside clusters and clusters other than the largest of a group are
        dropped as outliers.
    dbscan_min_samples: DBSCAN core points (5).
    depth_tolerance: projected points farther than the target view's visible surface
        (ground depth) by more than this fraction are occluded / behind ground and dropped.
    hull_dilation: the hull of the projected points is dilated by this many pixels (3).
    foreground_weak: weak foreground threshold in the refinement: the new mask is
        ``hull & (foreground_score >= foreground_weak)``, falling back to the hull when that
        keeps under ``min_fill`` of it (foreground scores are in [0, 1]).
    min_fill: see ``foreground_weak`` (0.2).
    fallback_to_hull: when the weak foreground fills under ``min_fill`` of the footprint,
        use the footprint as the mask (True) or drop the candidate (False, default). On
        the site of bench/train_bench.py (6 cameras, cardboard depth, 5 frames) the
        fallback added 31 masks of which 26 lay on no person (people hidden behind static
        objects, or projected through wrong depth) and polluted the next loop's GS; without
        it 5 masks were added, all on people, and both people the segmenter had missed
        were recovered.
    min_area: new masks smaller than this many pixels are dropped (20).
    """

    tau_pcs: int = 40
    tau_m: float = 0.3
    point_step: int = 2
    dbscan_eps: float = 0.02
    dbscan_min_samples: int = 5
    depth_tolerance: float = 0.05
    hull_dilation: int = 3
    foreground_weak: float = 0.5
    min_fill: float = 0.2
    fallback_to_hull: bool = False
    min_area: int = 20

    def __post_init__(self) -> None:
        _positive(self, "tau_pcs", "point_step", "dbscan_eps", "dbscan_min_samples")
        _non_negative(self, "depth_tolerance", "hull_dilation", "min_area")
        for n in ("tau_m", "foreground_weak", "min_fill"):
            v = getattr(self, n)
            if not 0.0 <= v <= 1.0:
                raise TrainingConfigError(
                    f"CompensationConfig: field '{n}' must be in [0, 1], got {v!r}")


@dataclass(frozen=True)
class TrainConfig:
    """The iterative loop (``training.loop.train``).

    frames: at most this many training-split frames are used, evenly spaced over the
        split (0 = all). Default 16: with the other defaults a 3-loop run on terrace-dev
        (4 cameras, 360x288) stays under 30 minutes on a 2-core CPU.
    eval_frames: at most this many test-split frames for the per-loop MODA, evenly spaced
        (0 = all).
    background_frames: without a ``background/`` folder the background model is fitted on
        the per-camera consensus (:func:`dchm.segmentation.consensus_background`) of this
        many evenly spaced training-split frames (25, as ``dchm replay --background median``
        registers).
    auto_input_size: the network input takes the cameras' aspect within ``net``'s pixel
        budget and at most half the camera resolution (:func:`training.loop.auto_input_size`:
        160x288 stays 160x288 for 16:9 cameras, 360x288 cameras get 144x176). False =
        ``net.input_height`` x ``net.input_width`` as given (``--input-size`` sets this).
    seed: seeds torch, numpy and every per-frame GS job.
    superpixels: False = the pixel-wise ablation of GS (no SLIC initialisation).
    compensation: run detection compensation after each loop's fine-tuning.
    init_from_network_first_loop: seed loop 1's GS with the (untrained) network's depth,
        as loops 2+ are seeded (our change; the paper's loop 1 samples whole rays). With
        the cardboard prior channel the untrained network is the geometric baseline, and
        seeded GS converges in a few dozen iterations: on a 7-camera synthetic frame at
        25 iterations, valid fraction 0.19 -> 0.49 and pseudo-depth AbsRel 0.073 -> 0.045
        (cardboard on the same pixels: 0.08). False = the paper's loop 1.
    loop_lr_decay: loop ``k`` fine-tunes at ``finetune.lr * loop_lr_decay ** (k - 1)``
        (each loop's cosine schedule restarts at that peak). 1.0 (every loop at
        ``finetune.lr``): on bench/train_bench.py (30 test frames) 1.0 gave misalignment
        3.699 / 3.668 / 3.660 m and MODA 79.17 / 82.83 / 82.67 over the loops, 0.5 gave
        3.699 / 3.717 / 3.696 m and 79.17 / 82.33 / 81.33: with a decayed rate the later
        loops barely move the network.
    seed_gate_margin: when set, the network depth that seeds GS (and that compensation
        projects) goes through the detector's consistency gate first
        (:func:`dchm.consistency.select_consistent_depth` against cardboard depth, this
        margin). None (default) = the network's depth as it is. Measured with 0.1: from the
        bench's loop-1 networks the loop-2 valid fraction rose slightly on three sites
        (0.3818 -> 0.3860, 0.4120 -> 0.4163, 0.4416 -> 0.4418), but whole 3-loop runs on
        sites 20261213 / 14 gave valid 0.381 / 0.379 / 0.380 and 0.410 / 0.420 / 0.418,
        misalignment 3.584 / 3.585 / 3.740 m and 2.278 / 2.326 / 2.368 m (off: 3.699 /
        3.668 / 3.660 and 2.297 / 2.300 / 2.294 m): the loop-over-loop trends broke on
        both, so it stays off.
    metric_point_step: pixel subsampling of the misalignment metric.
    backbone: optional user checkpoint (see ``training.depthnet.load_backbone``).
    """

    net: NetConfig = NetConfig()
    finetune: FinetuneConfig = FinetuneConfig()
    compensation_config: CompensationConfig = CompensationConfig()
    gs: GSConfig = GSConfig()
    filter: FilterConfig = FilterConfig()
    frames: int = 16
    eval_frames: int = 0
    background_frames: int = 25
    auto_input_size: bool = True
    seed: int = 0
    superpixels: bool = True
    compensation: bool = True
    init_from_network_first_loop: bool = True
    loop_lr_decay: float = 1.0
    seed_gate_margin: float | None = None
    metric_point_step: int = 2
    backbone: str | None = None

    def __post_init__(self) -> None:
        _non_negative(self, "frames", "eval_frames", "seed")
        _positive(self, "metric_point_step", "background_frames")
        if self.seed_gate_margin is not None and not 0.0 <= self.seed_gate_margin <= 1.0:
            raise TrainingConfigError("TrainConfig: field 'seed_gate_margin' must be in [0, 1] "
                                      f"or None, got {self.seed_gate_margin!r}")
        if not 0.0 < self.loop_lr_decay <= 1.0:
            raise TrainingConfigError(
                f"TrainConfig: field 'loop_lr_decay' must be in (0, 1], got {self.loop_lr_decay!r}")


_NESTED = {"net": NetConfig, "finetune": FinetuneConfig, "compensation_config": CompensationConfig,
           "gs": GSConfig, "filter": FilterConfig}


def _build(cls: type, d: object, where: str) -> object:
    import dataclasses

    if not isinstance(d, dict):
        raise TrainingConfigError(f"{where}: expected a JSON object, got {type(d).__name__}")
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - names)
    if unknown:
        raise TrainingConfigError(f"{where}: unknown key(s) {', '.join(map(repr, unknown))}; "
                                  f"known: {', '.join(sorted(names))}")
    kw = {}
    for k, v in d.items():
        if cls is TrainConfig and k in _NESTED:
            kw[k] = _build(_NESTED[k], v, f"{where}.{k}")
        else:
            kw[k] = tuple(v) if isinstance(v, list) else v
    try:
        return cls(**kw)
    except TypeError as exc:
        raise TrainingConfigError(f"{where}: {exc}") from None


def train_config_from_dict(d: object, where: str = "config") -> TrainConfig:
    """A :class:`TrainConfig` from a JSON-like dict of its fields (nested sections as
    objects: ``{"frames": 8, "gs": {"iterations": 20}}``); missing fields keep their
    defaults. Unknown keys, wrong types and out-of-range values raise
    :class:`TrainingConfigError` naming the field (``where`` prefixes the message)."""
    cfg = _build(TrainConfig, d, where)
    assert isinstance(cfg, TrainConfig)
    return cfg
