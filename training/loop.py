"""The iterative, label-free training loop (DESIGN.md "Training").

:func:`train` reads as its steps; each is one function here::

    _open_site           dataset, splits (training frames evenly spaced), the service's
                         background model fitted on the footage, masks of every frame
    _resume              the last complete checkpoint of the work folder, if any
    per loop k = 1..loops:
      _pseudo_depth_step   per-frame superpixel GS (seeded by the network's depth) + the
                           cross-view filters -> training samples; frames GS cannot seed
                           (no mask pixel, 0 Gaussians) are skipped and counted
      _finetune_step       fine-tune on valid pseudo-depth + ground depth
                           (learning rate ``lr * loop_lr_decay ** (k - 1)``)
      _compensation_step   the fine-tuned depth of every frame: its cross-view agreement
                           (label-free) and compensated masks for the next loop
      export + _evaluate   ``work/loop{k}.onnx``; test-split figures (the only reader of
                           annotations)
      _checkpoint          ``work/masks{k}.npz``, ``work/loop{k}.pt``, ``work/log.json``
    _final_card          the ONNX model + its card (complete command, config, per-loop log)

Training inputs are the images, the calibration and the label-free masks only. Masks come
from :class:`dchm.segmentation.BackgroundSegmenter` with ``DetectorConfig().segmentation``
(the service's), fitted on the dataset's ``background/`` frames when present, else on the
per-camera consensus (the colour most frames agree on) of evenly spaced training
frames. Per loop, without labels:

* ``valid_fraction``: fraction of training-mask pixels with valid pseudo-depth;
* ``gaussians_initial_per_frame`` / ``gaussians_final_per_frame``, ``frames_skipped``
  (``frames_skipped_by_reason``);
* ``agreement_network`` / ``agreement_cardboard``: mean over the training frames' masks of
  the fraction of a mask's back-projected points that land on the other views' foreground
  (:func:`depth_agreement`), under the fine-tuned network's depth and under cardboard depth;
* times: ``pseudo_depth_seconds`` (``gs_seconds_per_frame``), ``finetune_seconds``,
  ``compensation_seconds``, ``eval_seconds``, ``loop_seconds``.

Ground-truth depth, masks and positions are read only for the logged evaluation:

* ``pseudo_absrel``: mean ``|d - d_gt| / d_gt`` over valid pseudo-depth pixels (where the
  dataset has ``depth/``);
* ``misalignment_m``: on the test split, each person's pixels (GT mask, evaluation only,
  intersected with the segmenter's foreground) are lifted with the exported network's
  depth; the per-view ground-plane centroids (median x, y) of one person are compared
  pairwise; the mean distance over pairs and people (metres);
* ``moda``: test-split MODA of :class:`dchm.pipeline.Detector` with the exported network
  (:class:`dchm.depth.OnnxDepth`), the same segmenter and the service's defaults (the
  consistency gate included, :mod:`dchm.consistency`).

Resumable: with ``resume=True`` the last ``work/loop{k}.pt`` found is loaded and the loop
continues at ``k + 1``.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import shutil
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dchm.box_feet import ViewFeet, foot_args
from dchm.calibration import Calibration
from dchm.geometry import backproject, ground_depth_map

from .compensation import compensate
from .config import NetConfig, TrainConfig
from .depthnet import DepthNet, load_backbone
from .export import export_onnx
from .finetune import finetune, make_sample, predict_depth

__all__ = ["TrainReport", "train", "evaluate_moda", "evaluate_depth", "misalignment",
           "resolve_device", "training_masks", "fit_segmenter", "gs_config_for",
           "network_depths", "detector_masks", "agreement_filter", "pick_frames",
           "auto_input_size", "depth_agreement"]

log = logging.getLogger(__name__)

LOG_NAME = "log.json"


@dataclass
class TrainReport:
    """What :func:`train` produced."""

    model_path: Path
    card_path: Path
    work_dir: Path
    loops: list[dict[str, Any]] = field(default_factory=list)
    resumed_from: int = 0
    seconds: float = 0.0
    setup_seconds: float = 0.0


def resolve_device(device: str | None) -> str:
    """``None`` -> ``"cuda"`` when available, else ``"cpu"``; validates explicit CUDA asks."""
    if device is None:
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"device {device!r}: CUDA is not available on this machine")
    if not (device == "cpu" or device.startswith("cuda")):
        raise ValueError(f"device {device!r}: expected 'cpu' or 'cuda[:N]'")
    return device


def gs_config_for(config: TrainConfig):  # type: ignore[no-untyped-def]
    """The GS config with ``config.superpixels`` applied (pixel-wise ablation when False)."""
    gs = config.gs
    if config.superpixels:
        return gs
    names = {f.name for f in dataclasses.fields(gs)}
    for flag, value in (("superpixels", False), ("pixelwise", True), ("pixel_wise", True)):
        if flag in names:
            return dataclasses.replace(gs, **{flag: value})
    raise ValueError("the pixel-wise ablation needs GSConfig to have a 'superpixels' field")


def pick_frames(frames: Sequence[int], n: int) -> list[int]:
    """At most ``n`` of ``frames`` (sorted), evenly spaced over the sequence (0 = all).

    Evenly spaced rather than the first ``n``: footage changes slowly (the same people
    standing in the same places for minutes), so spread frames carry more views of the site.
    """
    frames = sorted(frames)
    if n <= 0 or n >= len(frames):
        return list(frames)
    idx = np.unique(np.linspace(0, len(frames) - 1, n).round().astype(int))
    return [frames[i] for i in idx]


def fit_segmenter(ds, frames: Sequence[int], *,  # type: ignore[no-untyped-def]
                  background_frames: int = 25):
    """The service's background model (:class:`dchm.segmentation.BackgroundSegmenter` with
    ``DetectorConfig().segmentation``), fitted on the dataset's ``background/`` frames when
    present, else on the per-camera consensus of up to ``background_frames`` evenly spaced
    training frames (what ``dchm replay --background median`` registers: a site has footage,
    not empty frames).
    """
    from dchm.config import DetectorConfig
    from dchm.segmentation import BackgroundSegmenter

    seg = BackgroundSegmenter(DetectorConfig().segmentation)
    bgs = ds.backgrounds()
    if bgs:
        seg.fit(bgs)
        log.info("segmenter: fitted on background/ (%d cameras)", len(bgs))
        return seg
    pick = pick_frames(frames, background_frames)
    stacks: dict[str, list[np.ndarray]] = {}
    for f in pick:
        for name, img in ds.load_frame(f).images.items():
            stacks.setdefault(name, []).append(img)
    seg.fit({n: np.stack(v) for n, v in stacks.items()})
    log.info("segmenter: fitted on the consensus of %d training frames", len(pick))
    return seg


def training_masks(seg, images: Mapping[str, np.ndarray]  # type: ignore[no-untyped-def]
                   ) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Label-free masks and foregrounds of one frame: name -> (H, W) int32, (H, W) bool."""
    masks = {n: np.asarray(seg.segment(img, n), np.int32) for n, img in images.items()}
    fgs = {n: np.asarray(seg.foreground(img, n), bool) for n, img in images.items()}
    return masks, fgs


def detector_masks(ds, stream: Sequence[int], keep: Sequence[int],  # type: ignore[no-untyped-def]
                   seg, *, progress: bool = False
                   ) -> dict[int, tuple[dict[str, np.ndarray], dict[str, np.ndarray],
                                        dict[str, ViewFeet]]]:
    """The service's masks of the frames ``keep``: every frame of ``stream`` (in order, as
    the service sees footage) goes through :class:`dchm.pipeline.Detector` with the
    service's ``DetectorConfig()`` and the segmenter ``seg``, so the masks are the
    detector's own (its background model, learning as it goes where it does, and whatever
    it drops as not a person, the cuts its person boxes make); depth is cardboard (masks do
    not depend on it).

    Returns frame -> (name -> (H, W) int32 labels, name -> (H, W) bool foreground before
    morphology, name -> the feet the detector's person boxes gave those labels, where its
    box-feet stage ran), at the calibration's resolution (nearest-neighbour from the
    detector's processing resolution). The feet go wherever training builds cardboard depth
    (the network's input channel, the gates, the agreement scores), as the detector feeds
    them to the network at run time.
    """
    import cv2
    from tqdm.auto import tqdm

    from dchm.depth import CardboardDepth
    from dchm.pipeline import Detector

    det = Detector(ds.calibration, segmenter=seg, depth=CardboardDepth())
    want = set(keep)
    out: dict[int, tuple[dict[str, np.ndarray], dict[str, np.ndarray],
                         dict[str, ViewFeet]]] = {}
    for f in tqdm(sorted(stream), desc="segment (detector)", disable=not progress,
                  leave=False):
        images = ds.load_frame(f).images
        res = det.detect(images)
        if f not in want:
            continue
        labs, fgs, feet = {}, {}, {}
        for n, img in images.items():
            h, w = img.shape[:2]
            lab = np.asarray(res.masks[n], np.int32)
            if n in res.feet:
                feet[n] = res.feet[n].resized(lab.shape, (h, w))
            if lab.shape != (h, w):
                lab = cv2.resize(lab, (w, h), interpolation=cv2.INTER_NEAREST)
            labs[n] = lab
            fg = np.asarray(seg.foreground(img, n), bool)
            fgs[n] = fg | (lab > 0)
        out[f] = (labs, fgs, feet)
    return out


def network_depths(net, images: Mapping[str, np.ndarray],  # type: ignore[no-untyped-def]
                   masks: Mapping[str, np.ndarray], ground: Mapping[str, np.ndarray],
                   calibration: Calibration, *, device: str = "cpu",
                   gate_margin: float | None = None,
                   feet: Mapping[str, ViewFeet] | None = None
                   ) -> tuple[dict[str, np.ndarray], int]:
    """The torch network's full-resolution depth of every view of one frame.

    images: name -> (H, W, 3) uint8; masks: name -> (H, W) training labels; ground: name ->
    (H, W) ground depth, metres. With ``gate_margin``, each mask keeps the network's depth
    unless the cardboard depth agrees better with the other views' masks
    (:func:`dchm.consistency.select_consistent_depth`, as the detector does). feet: name ->
    the person boxes' feet of ``masks`` (:func:`detector_masks`), for every cardboard board.
    Returns (name -> (H, W) float32 metres, masks switched to cardboard).
    """
    from dchm.consistency import select_consistent_depth
    from dchm.depth import view_cardboard

    names = list(images)
    cams = [calibration.camera(n) for n in names]
    out = {n: predict_depth(net, images[n], ground[n], masks[n], device=device, cam=c,
                            feet=(feet or {}).get(n))
           for n, c in zip(names, cams, strict=True)}
    if gate_margin is None:
        return out, 0
    labs = [np.asarray(masks[n]) for n in names]
    boards = [view_cardboard(lab, ground[n], c, **foot_args((feet or {}).get(n)))
              for lab, n, c in zip(labs, names, cams, strict=True)]
    gated, st = select_consistent_depth(labs, [out[n] for n in names], boards, cams,
                                        margin=gate_margin)
    return dict(zip(names, gated, strict=True)), st.switched


def evaluate_moda(ds, frames: Sequence[int], depth, segmenter,  # type: ignore[no-untyped-def]
                  *, progress: bool = False, desc: str = "MODA",
                  detector_config=None) -> dict[str, Any]:
    """Test-split MODA (and MODP, precision, recall) of ``Detector`` with a depth provider.

    ``per_frame`` holds ``[frame, TP, FP, FN, GT]`` per frame (for intervals over frames);
    ``gate_switched`` counts the masks the detector's consistency gate gave cardboard depth.
    detector_config: a :class:`dchm.config.DetectorConfig` (default: the service's).
    """
    from tqdm.auto import tqdm

    from dchm.evaluation import evaluate_mod
    from dchm.pipeline import Detector

    det = Detector(ds.calibration, config=detector_config, segmenter=segmenter, depth=depth)
    gt_rows, pred_rows = [], []
    switched = 0
    for f in tqdm(frames, desc=desc, disable=not progress, leave=False):
        fs = ds.load_frame(f)
        res = det.detect(fs.images)
        switched += res.gate_switched
        for d in res.detections:
            pred_rows.append([f, d.x, d.y])
        gt = ds.ground_truth(f)
        for x, y in np.asarray(gt.positions).reshape(-1, 2):
            gt_rows.append([f, x, y])
    gt_a = np.asarray(gt_rows, float).reshape(-1, 3)
    pr_a = np.asarray(pred_rows, float).reshape(-1, 3)
    out: dict[str, Any] = evaluate_mod(gt_a, pr_a, frames=frames).as_dict()
    per = []
    for f in frames:  # per-frame counts, for paired bootstrap intervals over frames
        rf = evaluate_mod(gt_a[gt_a[:, 0] == f], pr_a[pr_a[:, 0] == f], frames=[f])
        per.append([int(f), rf.tp, rf.fp, rf.fn, rf.n_gt])
    out["per_frame"] = per
    out["gate_switched"] = switched
    return out


def misalignment(calibration: Calibration, gt_masks: Mapping[str, np.ndarray],
                 depths: Mapping[str, np.ndarray], fg: Mapping[str, np.ndarray] | None = None,
                 *, step: int = 2, min_points: int = 10) -> tuple[float, int]:
    """Mean cross-view distance (metres) between one person's per-view centroids.

    gt_masks: name -> (H, W) GT labels (evaluation only); depths: name -> (H, W) metres;
    fg: optional name -> (H, W) bool, restricts the pixels to the segmenter's foreground.
    Returns (mean distance over view pairs and people, number of pairs); NaN when no person
    is seen with enough points in two views.
    """
    cents: dict[int, list[np.ndarray]] = {}
    for name, lab in gt_masks.items():
        cam = calibration.camera(name)
        sl = lab[::step, ::step]
        sd = depths[name][::step, ::step]
        ok = (sl > 0) & (sd > 0)
        if fg is not None:
            ok &= fg[name][::step, ::step]
        vv, uu = np.nonzero(ok)
        ids = sl[vv, uu]
        for pid in np.unique(ids):
            sel = ids == pid
            if sel.sum() < min_points:
                continue
            uv = np.stack([uu[sel] * step, vv[sel] * step], 1).astype(np.float64)
            X = backproject(uv, sd[vv[sel], uu[sel]].astype(np.float64), cam)
            cents.setdefault(int(pid), []).append(np.median(X[:, :2], axis=0))
    dists = []
    for cs in cents.values():
        for i in range(len(cs)):
            for j in range(i + 1, len(cs)):
                dists.append(float(np.linalg.norm(cs[i] - cs[j])))
    return (float(np.mean(dists)) if dists else float("nan")), len(dists)


def _save_masks(path: Path, masks: Mapping[int, Mapping[str, np.ndarray]]) -> None:
    arrs = {f"{f}/{n}": m.astype(np.uint16) for f, mm in masks.items() for n, m in mm.items()}
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez_compressed(tmp, **arrs)
    tmp.replace(path)


def _load_masks(path: Path) -> dict[int, dict[str, np.ndarray]]:
    out: dict[int, dict[str, np.ndarray]] = {}
    with np.load(path) as z:
        for key in z.files:
            f, n = key.split("/", 1)
            out.setdefault(int(f), {})[n] = z[key].astype(np.int32)
    return out


def _config_dict(config: TrainConfig) -> dict[str, Any]:
    return json.loads(json.dumps(dataclasses.asdict(config), default=list))


def _latest_checkpoint(work: Path, loops: int) -> int:
    k = 0
    for i in range(1, loops + 1):
        if (work / f"loop{i}.pt").is_file() and (work / f"masks{i}.npz").is_file():
            k = i
    return k


@dataclass
class _Site:
    """What every loop reads: the dataset, its splits, the label-free masks, the images.

    Built once by :func:`_open_site`; ``gt_depths`` (where the dataset has depth maps) feed
    the logged AbsRel only.
    """

    ds: Any
    calib: Calibration
    train_frames: list[int]
    test_frames: list[int]
    seg: Any
    ground: dict[str, np.ndarray]
    images: dict[int, dict[str, np.ndarray]]
    gt_depths: dict[int, dict[str, np.ndarray] | None]
    base_masks: dict[int, dict[str, np.ndarray]]
    fgs: dict[int, dict[str, np.ndarray]]
    feet: dict[int, dict[str, ViewFeet]] = field(default_factory=dict)


def auto_input_size(calibration: Calibration, net: NetConfig) -> tuple[int, int]:
    """The network input (H, W) for a site: its cameras' aspect, within the pixel budget of
    ``net``'s input and at most half the camera resolution, each side a multiple of
    ``2 ** (levels - 1)``.

    1920x1080 and 640x360 cameras give ``net``'s 160x288 unchanged; Terrace's 360x288 give
    144x176 (rather than squeezing 288 rows into 160 and paying for 288 columns of 360).
    Cameras of different sizes keep ``net``'s size.
    """
    sizes = {(c.width, c.height) for c in calibration}
    if len(sizes) != 1:
        return net.input_height, net.input_width
    (cw, ch), = sizes
    div = 2 ** (len(net.widths) - 1)
    budget = net.input_height * net.input_width
    w = min(cw / 2.0, (budget * cw / ch) ** 0.5)
    h = w * ch / cw
    return (max(div, int(round(h / div)) * div), max(div, int(round(w / div)) * div))


def _open_site(dataset_dir: str | Path, config: TrainConfig,
               test_frames: tuple[int, int] | None, progress: bool) -> _Site:
    """Open the dataset, pick the frames, fit the background model, segment every frame."""
    from tqdm.auto import tqdm

    from dchm.datasets import Dataset

    ds = Dataset.open(dataset_dir, split=list(test_frames) if test_frames else None)
    calib = ds.calibration
    train_frames = pick_frames(ds.split("train"), config.frames)
    # Only annotated test frames are scored: a site annotated in part (every tenth frame,
    # or a stretch) trains on all of its footage and is scored where it has labels.
    annotated = set(ds.annotated_frames)
    test_all = ds.split("test")
    test = pick_frames([f for f in test_all if f in annotated], config.eval_frames)
    if len(test) < len(test_all) and config.eval_frames == 0:
        log.info("test split: %d of %d frames annotated; scoring those", len(test),
                 len(test_all))
    if not train_frames:
        raise ValueError(f"dataset {dataset_dir}: no training frames")
    all_train = ds.split("train")
    seg = fit_segmenter(ds, all_train, background_frames=config.background_frames)
    site = _Site(ds, calib, train_frames, test, seg,
                 {c.name: ground_depth_map(c, calib.ground) for c in calib}, {}, {}, {}, {})
    # The detector's masks: the whole training footage streams through it up to the last
    # picked frame, so its background model is in the state the service's would be in.
    stream = [f for f in all_train if f <= max(train_frames)]
    found = detector_masks(ds, stream, train_frames, seg, progress=progress)
    for f in tqdm(train_frames, desc="load", disable=not progress, leave=False):
        fs = ds.load_frame(f)
        site.images[f] = fs.images
        site.gt_depths[f] = fs.depths
        site.base_masks[f], site.fgs[f], site.feet[f] = found[f]
    return site


def _resume(work: Path, loops: int, config: TrainConfig, net: torch.nn.Module, site: _Site
            ) -> tuple[int, dict[int, dict[str, np.ndarray]], list[dict[str, Any]]]:
    """Load the last complete ``work/loop{k}.pt`` (and its masks); (k, masks, records)."""
    start = _latest_checkpoint(work, loops)
    masks = {f: dict(m) for f, m in site.base_masks.items()}
    if not start:
        return 0, masks, []
    ck = torch.load(work / f"loop{start}.pt", map_location="cpu", weights_only=False)
    if ck.get("config") != _config_dict(config):
        log.warning("resuming from %s with a different config", work / f"loop{start}.pt")
    net.load_state_dict(ck["net"])
    saved = _load_masks(work / f"masks{start}.npz")
    masks = {f: saved.get(f, dict(site.base_masks[f])) for f in site.train_frames}
    log.info("resumed from loop %d (%s)", start, work / f"loop{start}.pt")
    return start, masks, list(ck.get("records", []))[:start]


def _pseudo_depth_step(k: int, net: torch.nn.Module, site: _Site,
                       masks: Mapping[int, Mapping[str, np.ndarray]], config: TrainConfig,
                       dev: str, progress: bool) -> tuple[list, dict[str, Any]]:
    """Steps 1-2 of loop ``k``: GS pseudo-depth + filtering per frame, as training samples.

    Frames GS cannot use (no mask pixel, 0 Gaussians) are skipped and counted. Returns the
    fine-tuning samples and the loop record's label-free figures.
    """
    from tqdm.auto import tqdm

    from .pseudodepth import frame_pseudo_depth

    gs_cfg = gs_config_for(config)
    samples = []
    n_fg = n_valid = abs_rel_n = n_dropped = 0
    abs_rel_sum = t_gs = 0.0
    seed_switched = 0
    gaussians: list[tuple[int, int]] = []
    skipped: dict[str, int] = {}
    t_step = time.perf_counter()
    for f in tqdm(site.train_frames, desc=f"loop {k}: GS", disable=not progress, leave=False):
        init = None
        if k >= 2 or config.init_from_network_first_loop:
            init, sw = network_depths(net, site.images[f], masks[f], site.ground, site.calib,
                                      device=dev, gate_margin=config.seed_gate_margin,
                                      feet=site.feet.get(f))
            seed_switched += sw
        pd = frame_pseudo_depth(site.images[f], masks[f], site.calib, gs_cfg, config.filter,
                                init_depth=init, device=dev,
                                seed=config.seed * 100003 + f * 7 + k)
        t_gs += pd.seconds
        if pd.skipped is not None:
            skipped[pd.skipped] = skipped.get(pd.skipped, 0) + 1
            log.info("loop %d: frame %d skipped (%s)", k, f, pd.skipped)
            continue
        gaussians.append((pd.n_initial, pd.n_final))
        valids = {n: np.asarray(p.valid, bool) & (p.depth > 0) & (masks[f][n] > 0)
                  for n, p in pd.views.items()}
        if config.filter.agreement_filter:
            valids, dropped = agreement_filter(masks[f], {n: p.depth for n, p in
                                                          pd.views.items()},
                                               valids, site.ground, site.calib,
                                               feet=site.feet.get(f))
            n_dropped += dropped
        for n, img in site.images[f].items():
            p = pd.views[n]
            fgm = masks[f][n] > 0
            valid = valids[n]
            n_fg += int(fgm.sum())
            n_valid += int((valid & fgm).sum())
            gd = site.gt_depths[f][n] if site.gt_depths[f] is not None else None
            if gd is not None:  # synthetic sites only: evaluation, never a target
                m = valid & (gd > 0)
                if m.any():
                    abs_rel_sum += float((np.abs(p.depth[m] - gd[m]) / gd[m]).sum())
                    abs_rel_n += int(m.sum())
            samples.append(make_sample(img, masks[f][n], site.ground[n], p.depth, valid,
                                       config.net, site.calib.camera(n),
                                       feet=site.feet.get(f, {}).get(n)))
    g = np.asarray(gaussians, float).reshape(-1, 2)
    return samples, {
        "valid_fraction": n_valid / n_fg if n_fg else 0.0,
        "agreement_filter_dropped": n_dropped / n_fg if n_fg else 0.0,
        "pseudo_absrel": abs_rel_sum / abs_rel_n if abs_rel_n else None,
        "gs_seconds_per_frame": t_gs / max(1, len(site.train_frames)),
        "seed_gate_switched": seed_switched,
        "frames_skipped": int(sum(skipped.values())),
        "frames_skipped_by_reason": skipped,
        "gaussians_initial_per_frame": float(g[:, 0].mean()) if len(g) else 0.0,
        "gaussians_final_per_frame": float(g[:, 1].mean()) if len(g) else 0.0,
        "pseudo_depth_seconds": time.perf_counter() - t_step,
    }


def _finetune_step(k: int, net: torch.nn.Module, samples: list, config: TrainConfig,
                   dev: str, progress: bool) -> dict[str, Any]:
    """Step 3 of loop ``k``: fine-tune on the loop's samples at ``lr * decay ** (k - 1)``."""
    t0 = time.perf_counter()
    ft = dataclasses.replace(config.finetune,
                             lr=config.finetune.lr * config.loop_lr_decay ** (k - 1))
    if not samples:  # every frame skipped: nothing to learn from this loop
        log.warning("loop %d: no training samples (every frame skipped); network unchanged", k)
        stats: dict[str, float] = {}
    else:
        stats = finetune(net, samples, ft, device=dev, seed=config.seed + k,
                         progress=progress, desc=f"loop {k}: fine-tune")
    return {"finetune_lr": ft.lr, "finetune": stats, "training_views": len(samples),
            "finetune_seconds": time.perf_counter() - t0}


def _compensation_step(k: int, net: torch.nn.Module, site: _Site,
                       masks: dict[int, dict[str, np.ndarray]], config: TrainConfig, dev: str,
                       progress: bool) -> dict[str, Any]:
    """Step 4 of loop ``k``: with the fine-tuned network's depth of every training frame,
    score its cross-view agreement (label-free) and add compensated masks (in place)."""
    from tqdm.auto import tqdm

    t0 = time.perf_counter()
    added = 0
    agree_net: list[float] = []
    agree_board: list[float] = []
    for f in tqdm(site.train_frames, desc=f"loop {k}: compensation", disable=not progress,
                  leave=False):
        depths, _ = network_depths(net, site.images[f], masks[f], site.ground, site.calib,
                                   device=dev, gate_margin=config.seed_gate_margin,
                                   feet=site.feet.get(f))
        a_net, a_board = depth_agreement(site.base_masks[f], depths, site.ground, site.calib,
                                         feet=site.feet.get(f))
        agree_net += a_net
        agree_board += a_board
        if config.compensation:
            masks[f], st = compensate(masks[f], depths, site.calib, config.compensation_config,
                                      foregrounds=site.fgs[f])
            added += st.total_added
    return {
        "agreement_network": float(np.mean(agree_net)) if agree_net else None,
        "agreement_cardboard": float(np.mean(agree_board)) if agree_board else None,
        "compensation_added": added,
        "compensation_seconds": time.perf_counter() - t0,
    }


def agreement_filter(masks: Mapping[str, np.ndarray], depths: Mapping[str, np.ndarray],
                     valid: Mapping[str, np.ndarray], ground: Mapping[str, np.ndarray],
                     calibration: Calibration, *, stride: int = 2,
                     feet: Mapping[str, ViewFeet] | None = None
                     ) -> tuple[dict[str, np.ndarray], int]:
    """Drop a mask's valid pseudo-depth where cardboard depth agrees better across views.

    masks: name -> (H, W) labels; depths: name -> (H, W) pseudo-depth, metres; valid: name
    -> (H, W) bool; ground: name -> (H, W) ground depth. Per view and mask, the valid pixels
    are lifted with the pseudo-depth and with cardboard depth
    (:func:`dchm.consistency.instance_agreement` against the other views' masks); when the
    pseudo-depth's agreement is lower, that mask's pixels become invalid. feet: name -> the
    person boxes' feet of ``masks`` (:func:`detector_masks`) for the cardboard boards.
    Returns (name -> (H, W) bool, pixels dropped).
    """
    from dchm.consistency import instance_agreement
    from dchm.depth import view_cardboard

    names = list(masks)
    cams = [calibration.camera(n) for n in names]
    labs = [np.asarray(masks[n]) for n in names]
    out: dict[str, np.ndarray] = {}
    dropped = 0
    for j, n in enumerate(names):
        ok = np.asarray(valid[n], bool).copy()
        lab_v = np.where(ok, labs[j], 0)
        if lab_v.any():
            board = view_cardboard(labs[j], ground[n], cams[j], **foot_args((feet or {}).get(n)))
            a_pd = instance_agreement(lab_v, np.asarray(depths[n]), j, cams, labs, stride=stride)
            a_cb = instance_agreement(lab_v, board, j, cams, labs, stride=stride)
            worse = [i for i, v in a_pd.items()
                     if np.isfinite(v) and np.isfinite(a_cb.get(i, np.nan)) and v < a_cb[i]]
            if worse:
                m = np.isin(lab_v, worse)
                dropped += int(m.sum())
                ok[m] = False
        out[n] = ok
    return out, dropped


def depth_agreement(masks: Mapping[str, np.ndarray], depths: Mapping[str, np.ndarray],
                    ground: Mapping[str, np.ndarray], calibration: Calibration, *,
                    stride: int = 2, feet: Mapping[str, ViewFeet] | None = None
                    ) -> tuple[list[float], list[float]]:
    """Label-free cross-view agreement of one frame's depth, against cardboard depth.

    masks: name -> (H, W) segmenter labels; depths: name -> (H, W) metres (the network);
    ground: name -> (H, W) ground depth. Per mask that another view sees, the fraction of its
    back-projected points that land on the other views' foreground
    (:func:`dchm.consistency.instance_agreement`), under ``depths`` and under cardboard
    depth (standing on ``feet``, name -> the person boxes' feet of ``masks``, where given).
    Returns (network scores, cardboard scores), the same masks in both.
    """
    from dchm.consistency import instance_agreement
    from dchm.depth import view_cardboard

    names = list(masks)
    cams = [calibration.camera(n) for n in names]
    labs = [np.asarray(masks[n]) for n in names]
    out_n: list[float] = []
    out_b: list[float] = []
    for j, (n, lab) in enumerate(zip(names, labs, strict=True)):
        if not lab.any():
            continue
        board = view_cardboard(lab, ground[n], cams[j], **foot_args((feet or {}).get(n)))
        a_n = instance_agreement(lab, depths[n], j, cams, labs, stride=stride)
        a_b = instance_agreement(lab, board, j, cams, labs, stride=stride)
        for i, v in a_n.items():
            if np.isfinite(v) and i in a_b and np.isfinite(a_b[i]):
                out_n.append(v)
                out_b.append(a_b[i])
    return out_n, out_b


def _checkpoint(work: Path, k: int, net: torch.nn.Module,
                masks: Mapping[int, Mapping[str, np.ndarray]], config: TrainConfig,
                records: list[dict[str, Any]]) -> None:
    """Step 6: ``masks{k}.npz`` first (a checkpoint without its masks is not resumable),
    then ``loop{k}.pt``, then ``log.json``."""
    _save_masks(work / f"masks{k}.npz", masks)
    tmp = work / f"loop{k}.pt.tmp"
    torch.save({"loop": k, "net": {n: v.cpu() for n, v in net.state_dict().items()},
                "net_config": config.net.to_dict(), "config": _config_dict(config),
                "records": records}, tmp)
    os.replace(tmp, work / f"loop{k}.pt")
    (work / LOG_NAME).write_text(json.dumps({"loops": records}, indent=1, default=_jd))


def _final_card(dataset_dir: str | Path, out_path: Path, site: _Site, config: TrainConfig,
                loops: int, dev: str, command: str | None, records: list[dict[str, Any]],
                total_seconds: float) -> dict[str, Any]:
    final = records[-1]
    return {
        "name": out_path.stem,
        "training": {
            "dataset": str(Path(dataset_dir)),
            "command": command,
            "loops": loops,
            "seed": config.seed,
            "frames": len(site.train_frames),
            "cameras": site.calib.names,
            "superpixels": config.superpixels,
            "device": dev,
            "seconds": total_seconds,
            "labels_used": "none (masks from background subtraction; GT only for metrics)",
            "config": _config_dict(config),
        },
        "metrics": {
            "per_loop": records,
            "final": {k: final.get(k) for k in ("valid_fraction", "pseudo_absrel",
                                                "agreement_network", "agreement_cardboard",
                                                "misalignment_m", "depth_absrel", "moda", "modp",
                                                "precision", "recall")},
            "test_frames": len(site.test_frames),
        },
    }


def default_work_dir(out_path: str | Path) -> Path:
    """``<model folder>/../<model folder name>.work/<model name>/``: beside the folder the
    model is written to, so that the folder a service serves holds no checkpoints, and one
    work folder per model (``models/site.onnx`` -> ``models.work/site/``)."""
    folder = Path(out_path).absolute().parent
    return folder.parent / f"{folder.name or 'models'}.work" / Path(out_path).stem


def train(
    dataset_dir: str | Path,
    out_path: str | Path,
    config: TrainConfig | None = None,
    *,
    loops: int = 3,
    resume: bool = True,
    device: str | None = None,
    work_dir: str | Path | None = None,
    progress: bool = True,
    command: str | None = None,
    evaluate: bool = True,
    test_frames: tuple[int, int] | None = None,
    on_loop: Callable[[dict[str, Any]], None] | None = None,
) -> TrainReport:
    """Run the label-free training loop and export the network to ONNX + model card.

    Parameters
    ----------
    dataset_dir: a dataset folder ``dchm.datasets.Dataset.open`` reads.
    out_path: the final ``.onnx`` (its card ``.json`` is written beside it).
    config: all settings (default ``TrainConfig()``).
    loops: number of GS -> filter -> fine-tune -> compensation rounds (paper: 3).
    resume: continue from the last complete ``work/loop{k}.pt``.
    device: "cpu", "cuda[:N]" or None (CUDA when available).
    work_dir: checkpoints and logs; default :func:`default_work_dir` (beside the model
        folder, never inside it: the service's model folder holds models only).
    command: the command line recorded in the card.
    evaluate: compute the test-split metrics (MODA, misalignment) each loop.
    test_frames: optional inclusive ``(first, last)`` test-split override (else the
        dataset's own split rule).
    on_loop: called with each loop's record (the CLI and benchmarks print from it).
    """
    t_start = time.perf_counter()
    config = config or TrainConfig()
    if loops < 1:
        raise ValueError(f"loops: must be >= 1, got {loops}")
    out_path = Path(out_path)
    if out_path.suffix != ".onnx":
        raise ValueError(f"--out {out_path}: must end in .onnx")
    dev = resolve_device(device)
    work = Path(work_dir) if work_dir is not None else default_work_dir(out_path)
    work.mkdir(parents=True, exist_ok=True)
    site = _open_site(dataset_dir, config, test_frames, progress)
    setup_seconds = time.perf_counter() - t_start
    log.info("setup (background model, the detector's masks): %.1f s", setup_seconds)
    if config.auto_input_size:
        h, w = auto_input_size(site.calib, config.net)
        config = dataclasses.replace(config, net=dataclasses.replace(
            config.net, input_height=h, input_width=w))
    torch.manual_seed(config.seed)
    np.random.seed(config.seed % (2**32))
    log.info("training on %d frames x %d cameras (device %s, network input %dx%d, work %s)",
             len(site.train_frames), len(site.calib), dev, config.net.input_height,
             config.net.input_width, work)

    net = load_backbone(config.backbone, config.net) if config.backbone else DepthNet(config.net)
    net.to(dev)
    start, masks, records = (_resume(work, loops, config, net, site) if resume else
                             (0, {f: dict(m) for f, m in site.base_masks.items()}, []))
    for k in range(start + 1, loops + 1):
        t_loop = time.perf_counter()
        rec: dict[str, Any] = {"loop": k, "frames": len(site.train_frames), "device": dev}
        samples, figures = _pseudo_depth_step(k, net, site, masks, config, dev, progress)
        rec.update(figures)
        rec.update(_finetune_step(k, net, samples, config, dev, progress))
        rec.update(_compensation_step(k, net, site, masks, config, dev, progress))
        # 5. export + the logged evaluation (the only place annotations are read).
        onnx_k = work / f"loop{k}.onnx"
        export_onnx(net, onnx_k, {"training": {"loop": k}})
        t0 = time.perf_counter()
        if evaluate and site.test_frames:
            # a fresh background model each loop, seeded as replay seeds it, then learning
            # along the test frames: the loops' figures are comparable
            seg = fit_segmenter(site.ds, site.ds.split("train"),
                                background_frames=config.background_frames)
            rec.update(_evaluate(site.ds, site.test_frames, onnx_k, seg, config, progress))
        rec["eval_seconds"] = time.perf_counter() - t0
        rec["loop_seconds"] = time.perf_counter() - t_loop
        records.append(rec)
        _checkpoint(work, k, net, masks, config, records)
        log.info("loop %d: %s", k, _summary(rec))
        if on_loop is not None:
            on_loop(rec)

    if not records:
        raise ValueError(f"work folder {work}: no loop records (checkpoints without a log?)")
    onnx_final = work / f"loop{records[-1]['loop']}.onnx"
    if not onnx_final.is_file():  # resumed past the last loop without its ONNX: re-export
        export_onnx(net, onnx_final, {})
    out_path.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(onnx_final, out_path)
    total = time.perf_counter() - t_start
    card = _final_card(dataset_dir, out_path, site, config, loops, dev, command, records, total)
    card["training"]["setup_seconds"] = setup_seconds
    _, card_path = _write_card(net, out_path, card)
    log.info("wrote %s and %s (%.1f s)", out_path, card_path, total)
    return TrainReport(out_path, card_path, work, records, resumed_from=start,
                       seconds=total, setup_seconds=setup_seconds)


def _write_card(net, out_path: Path, card: dict[str, Any]):  # type: ignore[no-untyped-def]
    from .export import base_card, card_path

    full = base_card(net, out_path.stem)
    full.update(card)
    cp = card_path(out_path)
    cp.write_text(json.dumps(full, indent=1, default=_jd))
    return out_path, cp


def evaluate_depth(ds, frames: Sequence[int], depth, seg, *,  # type: ignore[no-untyped-def]
                   point_step: int = 2, progress: bool = False,
                   detector_config=None) -> dict[str, Any]:
    """Test-split figures of a depth provider with the training segmenter.

    Returns ``misalignment_m`` (see :func:`misalignment`), ``depth_absrel`` (the provider's
    AbsRel on GT person pixels inside the segmenter's foreground, where the dataset has GT
    depth) and the :func:`evaluate_moda` fields (``moda``, ``modp``, ...); each
    ``per_frame`` row is ``[frame, TP, FP, FN, GT, misalignment sum (m), pairs]``. The
    depth figures are the provider's own (no consistency gate); MODA is the detector's with
    ``detector_config`` (default: the service's, gate included).
    """
    out: dict[str, Any] = {}
    mis, pairs = 0.0, 0
    per_mis: dict[int, tuple[float, int]] = {}
    ar_sum, ar_n = 0.0, 0
    for f in frames:
        fs = ds.load_frame(f)
        if fs.masks is None:
            continue
        dm, fgm = {}, {}
        for n, img in fs.images.items():
            cam = ds.calibration.camera(n)
            lab = np.asarray(seg.segment(img, n), np.int32)
            gd = ground_depth_map(cam, ds.calibration.ground)
            dm[n] = depth.estimate(img, cam, ground_depth=gd, mask=lab)
            fgm[n] = lab > 0
            if fs.depths is not None:
                g = fs.depths[n]
                m = (fs.masks[n] > 0) & fgm[n] & (g > 0) & (dm[n] > 0)
                ar_sum += float((np.abs(dm[n][m] - g[m]) / g[m]).sum())
                ar_n += int(m.sum())
        m_, p = misalignment(ds.calibration, fs.masks, dm, fgm, step=point_step)
        if p:
            mis += m_ * p
            pairs += p
            per_mis[int(f)] = (m_ * p, p)
    out["misalignment_m"] = mis / pairs if pairs else None
    out["depth_absrel"] = ar_sum / ar_n if ar_n else None
    out.update(evaluate_moda(ds, frames, depth, seg, progress=progress,
                             detector_config=detector_config))
    for row in out["per_frame"]:
        row.extend(per_mis.get(row[0], (0.0, 0)))
    return out


def _evaluate(ds, frames: Sequence[int], onnx_path: Path, seg, config: TrainConfig,
              progress: bool) -> dict[str, Any]:  # type: ignore[no-untyped-def]
    from dchm.depth import OnnxDepth

    return evaluate_depth(ds, frames, OnnxDepth(onnx_path), seg,
                          point_step=config.metric_point_step, progress=progress)


def _fmt(v: Any, digits: int = 2) -> str:
    return "n/a" if v is None else f"{v:.{digits}f}"


def _summary(rec: Mapping[str, Any]) -> str:
    return (f"valid {rec['valid_fraction']:.3f}, "
            f"agreement {_fmt(rec.get('agreement_network'), 3)} "
            f"(cardboard {_fmt(rec.get('agreement_cardboard'), 3)}), "
            f"Gaussians/frame {rec.get('gaussians_initial_per_frame', 0):.0f}->"
            f"{rec.get('gaussians_final_per_frame', 0):.0f}, "
            f"skipped {rec.get('frames_skipped', 0)}, "
            + "".join(f"{label} {rec[key]:.2f}{unit}, " for key, label, unit in (
                ("pseudo_absrel", "AbsRel", ""), ("misalignment_m", "misalignment", " m"),
                ("moda", "MODA", "")) if rec.get(key) is not None)  # a real site has none
            + f"+{rec.get('compensation_added', 0)} masks, {rec['loop_seconds']:.1f} s")


def _jd(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, (Path,)):
        return str(o)
    if isinstance(o, (set, tuple)):
        return list(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")

