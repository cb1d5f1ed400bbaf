"""Per-frame superpixel-wise Gaussian Splatting (DCHM's pseudo-depth generator).

:func:`optimize_frame` is a pure function of (images, masks, calibration, config, seed):
it resizes the frame to the processing resolution, seeds Gaussians from superpixel rays
(:mod:`training.superpixels`), and optimises them with Adam against the paper's loss

    L = L_sp + lambda_m L_m + lambda_d L_d + lambda_o L_o

averaged over the views:

* ``L_sp`` superpixel-wise photometric L1 inside the person masks. Our choice among the
  two readings of the paper: the target is the image *after averaging within each
  superpixel* (every pixel carries its superpixel's mean colour), compared per pixel with
  the rendered colour; mean over mask pixels and channels. (The pixel-wise ablation,
  ``GSConfig.superpixels = False``, compares with the raw image.)
* ``L_m`` mask L2: mean over all pixels of ``(alpha - [mask > 0])^2``.
* ``L_d`` per-instance depth variance: for each person instance, the variance (m^2) of the
  rendered, alpha-normalised depth over its mask pixels that are covered (alpha > 0.1);
  mean over instances.
* ``L_o`` opacity binarisation: ``mean(o (1 - o))`` over the Gaussians.

Gaussians whose opacity falls below ``prune_opacity`` are removed every ``prune_every``
iterations. Everything runs on ``device`` (CPU or CUDA, same code).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping
from dataclasses import dataclass, field

import cv2
import numpy as np
import torch

from dchm.calibration import Calibration, Camera
from dchm.geometry import ShapeError
from dchm.imageio import shrink_image

from .config import GSConfig
from .rasterizer import camera_tensors, rasterize
from .superpixels import (
    GaussianInit,
    Superpixels,
    init_gaussians,
    site_volume,
    view_depth_range,
)

__all__ = ["Gaussians", "GSResult", "optimize_frame", "prepare_views", "processing_size"]

log = logging.getLogger(__name__)


class FrameInputError(ValueError):
    """A frame's images / masks / calibration do not fit together."""


@dataclass(frozen=True)
class Gaussians:
    """Final Gaussians of one frame (numpy, world frame).

    means: (N, 3) metres. quats: (N, 4) unit (w, x, y, z). scales: (N, 3) metres.
    opacities: (N,). colors: (N, 3) RGB in [0, 1]. view, instance: (N,) int32 origin of each
    Gaussian (seeding view index, instance label there).
    """

    means: np.ndarray
    quats: np.ndarray
    scales: np.ndarray
    opacities: np.ndarray
    colors: np.ndarray
    view: np.ndarray
    instance: np.ndarray

    def __len__(self) -> int:
        return int(self.means.shape[0])


@dataclass
class GSResult:
    """Result of :func:`optimize_frame`; all maps at the processing resolution.

    cameras: view name -> camera resized to the processing resolution.
    depth: view name -> (h, w) float32 rendered z-depth, metres (``config.depth_readout``:
        median depth, or the alpha-normalised expected depth; 0 where nothing was rendered).
    alpha: view name -> (h, w) float32 rendered opacity in [0, 1].
    masks: view name -> (h, w) int32 instance labels at the processing resolution.
    gaussians: the final Gaussians.
    loss_history: total loss per iteration.
    n_initial: Gaussians after initialisation (before pruning).
    seconds: wall time of the optimisation (information only).
    """

    cameras: dict[str, Camera]
    depth: dict[str, np.ndarray]
    alpha: dict[str, np.ndarray]
    masks: dict[str, np.ndarray]
    gaussians: Gaussians
    loss_history: list[float] = field(default_factory=list)
    n_initial: int = 0
    seconds: float = 0.0


def processing_size(cam: Camera, processing_width: int) -> tuple[int, int]:
    """(width, height) of the processing resolution for ``cam`` (aspect kept)."""
    if processing_width <= 0 or cam.width <= processing_width:
        return cam.width, cam.height
    s = processing_width / cam.width
    return processing_width, max(1, int(round(cam.height * s)))


def prepare_views(
    images: Mapping[str, np.ndarray],
    masks: Mapping[str, np.ndarray],
    calibration: Calibration,
    processing_width: int,
    init_depth: Mapping[str, np.ndarray] | None = None,
) -> tuple[list[str], list[Camera], list[np.ndarray], list[np.ndarray], list[np.ndarray | None]]:
    """Check and resize a frame to the processing resolution.

    Returns names, resized cameras, RGB images (uint8, INTER_AREA), masks (int32, nearest)
    and initial depths (float32, nearest; None where not given), in calibration order.
    """
    names = [n for n in calibration.names if n in images]
    extra = sorted(set(images) - set(calibration.names))
    if extra:
        raise FrameInputError(f"images: cameras {extra} are not in the calibration")
    if not names:
        raise FrameInputError("images: no view of the calibration was given")
    cams, imgs, msks, deps = [], [], [], []
    for n in names:
        cam = calibration.camera(n)
        img = np.asarray(images[n])
        if n not in masks:
            raise FrameInputError(f"masks: missing view {n!r}")
        m = np.asarray(masks[n])
        if img.shape != (cam.height, cam.width, 3):
            raise ShapeError(f"images[{n!r}]: expected shape {(cam.height, cam.width, 3)}, "
                             f"got {img.shape}")
        if m.shape != (cam.height, cam.width):
            raise ShapeError(f"masks[{n!r}]: expected shape {(cam.height, cam.width)}, "
                             f"got {m.shape}")
        w, h = processing_size(cam, processing_width)
        d = None if init_depth is None else init_depth.get(n)
        if d is not None and np.shape(d) != (cam.height, cam.width):
            raise ShapeError(f"init_depth[{n!r}]: expected shape {(cam.height, cam.width)}, "
                             f"got {np.shape(d)}")
        if (w, h) != (cam.width, cam.height):
            img = shrink_image(img, w, h)
            m = cv2.resize(m.astype(np.int32), (w, h), interpolation=cv2.INTER_NEAREST)
            if d is not None:
                d = cv2.resize(np.asarray(d, np.float32), (w, h),
                               interpolation=cv2.INTER_NEAREST)
            cam = cam.resized(w, h)
        cams.append(cam)
        imgs.append(np.ascontiguousarray(img, dtype=np.uint8))
        msks.append(np.asarray(m, np.int32))
        deps.append(None if d is None else np.asarray(d, np.float32))
    return names, cams, imgs, msks, deps


def _slice_adam(opt: torch.optim.Adam, keep: torch.Tensor) -> list[torch.Tensor]:
    """Keep rows ``keep`` of every parameter and of its Adam moments (pruning)."""
    new_params = []
    for group in opt.param_groups:
        p = group["params"][0]
        st = opt.state.pop(p, {})
        q = torch.nn.Parameter(p.detach()[keep].clone())
        for k in ("exp_avg", "exp_avg_sq"):
            if k in st:
                st[k] = st[k][keep].clone()
        group["params"][0] = q
        if st:
            opt.state[q] = st
        new_params.append(q)
    return new_params


def _view_targets(img: np.ndarray, msk: np.ndarray, sp: Superpixels, device: torch.device,
                  dtype: torch.dtype, superpixel_target: bool = True) -> dict[str, torch.Tensor]:
    fg = msk > 0
    inst_ids, inst_idx = np.unique(msk, return_inverse=True)
    inst_idx = inst_idx.reshape(msk.shape)
    # Target colour: each superpixel's mean colour; person pixels outside any kept
    # superpixel fall back to their own colour.
    target = sp.mean_color_image()
    no_sp = fg & ((sp.labels == 0) | (not superpixel_target))
    target[no_sp] = img[no_sp].astype(np.float32) / 255.0
    return {
        "target": torch.tensor(target, dtype=dtype, device=device),
        "fg": torch.tensor(fg, device=device),
        "fg_f": torch.tensor(fg, dtype=dtype, device=device),
        "inst": torch.tensor(inst_idx.astype(np.int64), device=device),
        "n_inst": torch.tensor(len(inst_ids)),
        "has_bg": torch.tensor(bool(inst_ids[0] == 0)),
    }


def _depth_variance(depth: torch.Tensor, alpha: torch.Tensor, inst: torch.Tensor,
                    n_inst: int, has_bg: bool) -> torch.Tensor:
    """Mean over instances of the variance of depth over covered instance pixels."""
    use = (alpha.detach() > 0.1).reshape(-1)
    idx = inst.reshape(-1)[use]
    d = depth.reshape(-1)[use]
    w = torch.ones_like(d)
    cnt = torch.zeros(n_inst, dtype=d.dtype, device=d.device).index_add(0, idx, w)
    s1 = torch.zeros_like(cnt).index_add(0, idx, d)
    s2 = torch.zeros_like(cnt).index_add(0, idx, d * d)
    ok = cnt > 1
    if has_bg:
        ok[0] = False
    if not bool(ok.any()):
        return depth.sum() * 0.0
    mean = s1[ok] / cnt[ok]
    var = (s2[ok] / cnt[ok] - mean * mean).clamp_min(0.0)
    return var.mean()


def _render_all(params: dict[str, torch.Tensor], views: list[dict], config: GSConfig,
                mode: str = "RGB+D", median_depth: bool = False) -> list:
    means = params["means"]
    quats = params["quats"]
    scales = params["log_scales"].exp()
    opac = torch.sigmoid(params["opacity_logits"])
    cols = torch.sigmoid(params["color_logits"])
    return [rasterize(means, quats, scales, opac, cols, v["viewmat"], v["K"], v["w"], v["h"],
                      near=config.near, radius_clip=config.radius_clip, mode=mode,  # type: ignore[arg-type]
                      median_depth=median_depth)
            for v in views]


def optimize_frame(
    images: Mapping[str, np.ndarray],
    masks: Mapping[str, np.ndarray],
    calibration: Calibration,
    config: GSConfig | None = None,
    *,
    init_depth: Mapping[str, np.ndarray] | None = None,
    device: str | torch.device = "cpu",
    seed: int = 0,
) -> GSResult:
    """Superpixel-wise GS of one frame; see the module docstring for the loss.

    Parameters
    ----------
    images: view name -> (H, W, 3) uint8 RGB at the calibration's resolution.
    masks: view name -> (H, W) int instance labels (0 = background).
    calibration: the site; views are taken in calibration order.
    config: GS settings (default ``GSConfig()``).
    init_depth: optional view name -> (H, W) float32 metres; seeds Gaussians around it.
    device: torch device.
    seed: seeds the sample jitter; the result is deterministic given it (on CPU).

    Returns
    -------
    :class:`GSResult` with rendered depth / alpha per view at the processing resolution.
    """
    config = config or GSConfig()
    dev = torch.device(device)
    threads = torch.get_num_threads()
    if dev.type == "cpu" and config.cpu_threads > 0:
        torch.set_num_threads(config.cpu_threads)
    try:
        return _optimize_frame(images, masks, calibration, config, init_depth, dev, seed)
    finally:
        torch.set_num_threads(threads)


def _optimize_frame(
    images: Mapping[str, np.ndarray],
    masks: Mapping[str, np.ndarray],
    calibration: Calibration,
    config: GSConfig,
    init_depth: Mapping[str, np.ndarray] | None,
    dev: torch.device,
    seed: int,
) -> GSResult:
    t0 = time.perf_counter()
    dtype = torch.float32
    names, cams, imgs, msks, deps = prepare_views(images, masks, calibration,
                                                  config.processing_width, init_depth)
    if config.depth_range is not None:
        ranges = [config.depth_range] * len(cams)
    else:
        ranges = [view_depth_range(c, calibration.ground) for c in cams]
    volume = (site_volume(calibration.ground, config.max_height, config.site_margin)
              if config.max_height > 0 else None)
    init, sps = init_gaussians(imgs, msks, cams, config, depth_ranges=ranges,
                               init_depth=deps if init_depth is not None else None,
                               volume=volume, seed=seed)
    n_initial = len(init)
    log.info("GS frame: %d views, %d initial Gaussians", len(cams), n_initial)

    views = []
    for cam, img, msk, sp in zip(cams, imgs, msks, sps, strict=True):
        V, K = camera_tensors(cam, device=dev, dtype=dtype)
        v = {"viewmat": V, "K": K, "w": cam.width, "h": cam.height}
        v.update(_view_targets(img, msk, sp, dev, dtype, config.superpixels))
        views.append(v)

    params = _init_params(init, dev, dtype)
    view_idx = torch.tensor(init.view, device=dev)
    inst_idx = torch.tensor(init.instance, device=dev)
    lrs = {"means": config.lr_means, "quats": config.lr_quats,
           "log_scales": config.lr_scales, "opacity_logits": config.lr_opacities,
           "color_logits": config.lr_colors}
    keys = list(lrs)
    opt = torch.optim.Adam([{"params": [params[k]], "lr": lrs[k]} for k in keys],
                           eps=1e-15)
    history: list[float] = []
    n_views = len(views)
    for it in range(config.iterations if n_initial else 0):
        opt.zero_grad(set_to_none=True)
        outs = _render_all(params, views, config)
        total = torch.zeros((), device=dev, dtype=dtype)
        for v, out in zip(views, outs, strict=True):
            fg = v["fg"]
            n_fg = fg.sum().clamp_min(1)
            l_sp = ((out.color - v["target"]).abs().sum(-1) * v["fg_f"]).sum() / (3 * n_fg)
            l_m = ((out.alpha - v["fg_f"]) ** 2).mean()
            l_d = _depth_variance(out.depth, out.alpha, v["inst"], int(v["n_inst"]),
                                  bool(v["has_bg"]))
            total = total + l_sp + config.lambda_mask * l_m + config.lambda_depth_var * l_d
        o = torch.sigmoid(params["opacity_logits"])
        total = total / n_views + config.lambda_opacity * (o * (1 - o)).mean()
        total.backward()
        opt.step()
        history.append(float(total.detach()))
        last = it == config.iterations - 1
        if (it + 1) % config.prune_every == 0 and not last:
            with torch.no_grad():
                keep = torch.sigmoid(params["opacity_logits"]) >= config.prune_opacity
            if not bool(keep.all()):
                new = _slice_adam(opt, keep)
                params = dict(zip(keys, new, strict=True))
                view_idx, inst_idx = view_idx[keep], inst_idx[keep]
                log.debug("iteration %d: pruned to %d Gaussians", it + 1, int(keep.sum()))

    with torch.no_grad():
        outs = _render_all(params, views, config, mode="D",
                           median_depth=config.depth_readout == "median")
        q = params["quats"] / params["quats"].norm(dim=-1, keepdim=True).clamp_min(1e-12)
        g = Gaussians(
            means=params["means"].cpu().numpy().astype(np.float64),
            quats=q.cpu().numpy().astype(np.float64),
            scales=params["log_scales"].exp().cpu().numpy().astype(np.float64),
            opacities=torch.sigmoid(params["opacity_logits"]).cpu().numpy().astype(np.float64),
            colors=torch.sigmoid(params["color_logits"]).cpu().numpy().astype(np.float64),
            view=view_idx.cpu().numpy().astype(np.int32),
            instance=inst_idx.cpu().numpy().astype(np.int32),
        )
    depth = {n: (o.depth_median if config.depth_readout == "median" else o.depth)
             .cpu().numpy().astype(np.float32) for n, o in zip(names, outs, strict=True)}
    alpha = {n: o.alpha.cpu().numpy().astype(np.float32) for n, o in zip(names, outs, strict=True)}
    secs = time.perf_counter() - t0
    log.info("GS frame: %d Gaussians left, %.2f s", len(g), secs)
    return GSResult(cameras=dict(zip(names, cams, strict=True)), depth=depth, alpha=alpha,
                    masks=dict(zip(names, msks, strict=True)), gaussians=g, loss_history=history,
                    n_initial=n_initial, seconds=secs)


def _init_params(init: GaussianInit, dev: torch.device, dtype: torch.dtype,
                 ) -> dict[str, torch.Tensor]:
    n = len(init)
    eps = 1e-3
    quats = torch.zeros(n, 4, dtype=dtype, device=dev)
    quats[:, 0] = 1.0
    log_s = torch.tensor(np.log(np.maximum(init.scales, 1e-4)), dtype=dtype, device=dev)
    col = np.clip(init.colors, eps, 1 - eps)
    op = np.clip(init.opacities, eps, 1 - eps)
    return {
        "means": torch.nn.Parameter(torch.tensor(init.means, dtype=dtype, device=dev)),
        "quats": torch.nn.Parameter(quats),
        "log_scales": torch.nn.Parameter(log_s[:, None].repeat(1, 3).contiguous()),
        "opacity_logits": torch.nn.Parameter(
            torch.tensor(np.log(op / (1 - op)), dtype=dtype, device=dev)),
        "color_logits": torch.nn.Parameter(
            torch.tensor(np.log(col / (1 - col)), dtype=dtype, device=dev)),
    }
