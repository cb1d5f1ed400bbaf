"""Fine-tuning the depth network on filtered pseudo-depth (plus ground depth).

Loss per view (documented in :class:`~training.config.FinetuneConfig`)::

    e      = log d_pred - log d_pseudo         on valid pseudo-depth pixels
    L_si   = mean(e^2) - si_lambda * mean(e)^2                  (Eigen et al. 2014)
    L_gnd  = mean (log d_pred - log d_ground)^2  on background pixels with calibrated ground
    L_pri  = mean (log d_pred - log d_cardboard)^2  on person pixels without valid pseudo-depth
    L      = L_si + ground_weight * L_gnd + prior_weight * L_pri

The anchor terms are squared, not absolute: an L1 pull has a gradient of constant size at
the prior, which kept the residual network at exactly its prior (the identity) for most
initialisations, whatever the pseudo-depth said.

The ground term fixes the metric scale that the scale-invariant term leaves (partly) free.
Targets are resampled to the network resolution with nearest-neighbour sampling of the
valid pixels only (a pixel is a target where its nearest source pixel is valid).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import torch
from torch import nn

from dchm.box_feet import ViewFeet, foot_args
from dchm.calibration import Camera
from dchm.depth import refine_full_resolution, view_cardboard

from .config import FinetuneConfig, NetConfig
from .depthnet import make_input

__all__ = ["Sample", "make_sample", "scale_invariant_loss", "depth_loss", "finetune",
           "predict_depth"]

log = logging.getLogger(__name__)


@dataclass
class Sample:
    """One training view at network resolution ``(h, w)``.

    x: (C, h, w) float32 network input.
    target: (h, w) float32 pseudo-depth / depth_scale (0 where invalid).
    valid: (h, w) bool, pseudo-depth targets.
    ground: (h, w) float32 ground depth / depth_scale on ground target pixels, else 0.
    """

    x: np.ndarray
    target: np.ndarray
    valid: np.ndarray
    ground: np.ndarray


def _nearest(a: np.ndarray, h: int, w: int) -> np.ndarray:
    return cv2.resize(a, (w, h), interpolation=cv2.INTER_NEAREST)


def make_sample(image: np.ndarray, mask: np.ndarray, ground_depth: np.ndarray,
                pseudo_depth: np.ndarray | None, valid: np.ndarray | None,
                config: NetConfig, cam: Camera | None = None, *,
                feet: ViewFeet | None = None) -> Sample:
    """Build a :class:`Sample` from full-resolution arrays.

    image: (H, W, 3) uint8 RGB; mask: (H, W) labels (training masks, never GT);
    ground_depth: (H, W) float32 m; pseudo_depth: (H, W) float32 m or None;
    valid: (H, W) bool or None; feet: the person boxes' feet of ``mask``
    (:class:`dchm.box_feet.ViewFeet`) for the cardboard channel, as the detector gives them.
    """
    h, w = config.input_height, config.input_width
    board = None
    if feet is not None and cam is not None and "cardboard" in config.extra_channels:
        board = view_cardboard(mask, ground_depth, cam, **foot_args(feet))
    x = make_input(image, ground_depth, mask, config, cam, board)
    fg = _nearest((np.asarray(mask) > 0).astype(np.uint8), h, w) > 0
    # A ground target must be background at full resolution around it: erode the
    # background so that mask boundaries do not leak ground depth onto people.
    bg_full = (np.asarray(mask) == 0).astype(np.uint8)
    bg_full = cv2.erode(bg_full, np.ones((5, 5), np.uint8))
    g = _nearest(ground_depth.astype(np.float32), h, w)
    gmask = (g > 0) & (_nearest(bg_full, h, w) > 0) & ~fg
    ground = np.where(gmask, g / config.depth_scale, 0.0).astype(np.float32)
    if pseudo_depth is None or valid is None:
        target = np.zeros((h, w), np.float32)
        vmask = np.zeros((h, w), bool)
    else:
        ok = (np.asarray(valid) & (pseudo_depth > 0)).astype(np.uint8)
        vmask = _nearest(ok, h, w) > 0
        d = _nearest(pseudo_depth.astype(np.float32), h, w)
        vmask &= d > 0
        target = np.where(vmask, d / config.depth_scale, 0.0).astype(np.float32)
    return Sample(x, target, vmask, ground)


def scale_invariant_loss(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor,
                         si_lambda: float) -> torch.Tensor:
    """Eigen's scale-invariant log loss per image, averaged over images with targets.

    pred, target: (B, H, W) positive depths (same units); valid: (B, H, W) bool.
    Returns a scalar (0 when no image has valid pixels).
    """
    e = torch.where(valid, torch.log(pred.clamp_min(1e-6)) - torch.log(target.clamp_min(1e-6)),
                    torch.zeros_like(pred))
    n = valid.flatten(1).sum(1).float()
    has = n > 0
    if not bool(has.any()):
        return pred.sum() * 0.0
    s1 = e.flatten(1).sum(1)
    s2 = (e * e).flatten(1).sum(1)
    nn_ = n.clamp_min(1.0)
    per = s2 / nn_ - si_lambda * (s1 / nn_) ** 2
    return per[has].mean()


def depth_loss(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor,
               ground: torch.Tensor, config: FinetuneConfig,
               prior: torch.Tensor | None = None) -> tuple[torch.Tensor, dict]:
    """The fine-tuning loss. pred: (B, 1, H, W); target, ground: (B, H, W); valid: (B, H, W);
    prior: optional (B, H, W) cardboard depth (0 = unknown): person pixels without a valid
    pseudo-depth are pulled towards it with weight ``config.prior_weight``."""
    p = pred[:, 0]
    n_valid = valid.flatten(1).sum(1)
    valid = valid & (n_valid >= config.min_valid_pixels)[:, None, None]
    l_si = scale_invariant_loss(p, target, valid, config.si_lambda)
    gm = ground > 0
    if bool(gm.any()):
        l_g = ((torch.log(p.clamp_min(1e-6)) - torch.log(ground.clamp_min(1e-6))) ** 2)[gm].mean()
    else:
        l_g = p.sum() * 0.0
    loss = l_si + config.ground_weight * l_g
    l_p = p.sum() * 0.0
    if prior is not None and config.prior_weight > 0:
        pm = (prior > 0) & ~valid
        if bool(pm.any()):
            e_p = torch.log(p.clamp_min(1e-6)) - torch.log(prior.clamp_min(1e-6))
            l_p = (e_p**2)[pm].mean()
            loss = loss + config.prior_weight * l_p
    return loss, {"si": float(l_si.detach()), "ground": float(l_g.detach()),
                  "prior": float(l_p.detach())}


def finetune(net: nn.Module, samples: Sequence[Sample], config: FinetuneConfig, *,
             device: str = "cpu", seed: int = 0, progress: bool = True,
             desc: str = "fine-tune") -> dict[str, float]:
    """Fine-tune ``net`` in place on ``samples``; returns the last epoch's mean losses."""
    from tqdm.auto import tqdm

    if not samples:
        raise ValueError("finetune: no training samples")
    gen = torch.Generator().manual_seed(seed)
    net.to(device).train()
    opt = torch.optim.AdamW(net.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    X = torch.from_numpy(np.stack([s.x for s in samples]))
    T = torch.from_numpy(np.stack([s.target for s in samples]))
    V = torch.from_numpy(np.stack([s.valid for s in samples]))
    G = torch.from_numpy(np.stack([s.ground for s in samples]))
    n = len(samples)
    steps_per_epoch = max(1, (n + config.batch_size - 1) // config.batch_size)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=config.epochs * steps_per_epoch)
    stats: dict[str, float] = {}
    extra = list(getattr(getattr(net, "config", None), "extra_channels", ()))
    cb = 3 + extra.index("cardboard") if "cardboard" in extra else None
    bar = tqdm(range(config.epochs), desc=desc, disable=not progress, leave=False)
    for _ in bar:
        perm = torch.randperm(n, generator=gen)
        tot = {"loss": 0.0, "si": 0.0, "ground": 0.0, "prior": 0.0}
        for i in range(0, n, config.batch_size):
            idx = perm[i : i + config.batch_size]
            x, t, v, g = X[idx], T[idx], V[idx], G[idx]
            if config.hflip:
                flip = torch.rand(len(idx), generator=gen) < 0.5
                if bool(flip.any()):
                    x, t, v, g = x.clone(), t.clone(), v.clone(), g.clone()
                    x[flip] = x[flip].flip(-1)
                    t[flip] = t[flip].flip(-1)
                    v[flip] = v[flip].flip(-1)
                    g[flip] = g[flip].flip(-1)
            x, t, v, g = x.to(device), t.to(device), v.to(device), g.to(device)
            prior = x[:, cb] if cb is not None else None
            loss, parts = depth_loss(net(x), t, v, g, config, prior)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            nn.utils.clip_grad_norm_(net.parameters(), config.grad_clip)
            opt.step()
            sched.step()
            tot["loss"] += float(loss.detach()) * len(idx)
            tot["si"] += parts["si"] * len(idx)
            tot["ground"] += parts["ground"] * len(idx)
            tot["prior"] += parts["prior"] * len(idx)
        stats = {k: v_ / n for k, v_ in tot.items()}
        bar.set_postfix(loss=f"{stats['loss']:.4f}")
    net.eval()
    log.info("fine-tune: loss %.4f (si %.4f, ground %.4f)", stats["loss"], stats["si"],
             stats["ground"])
    return stats


@torch.no_grad()
def predict_depth(net: nn.Module, image: np.ndarray, ground_depth: np.ndarray,
                  mask: np.ndarray, *, device: str = "cpu", cam: Camera | None = None,
                  feet: ViewFeet | None = None) -> np.ndarray:
    """Full-resolution metric depth from the torch network.

    image: (H, W, 3) uint8; ground_depth: (H, W) float32 m; mask: (H, W) labels; feet: the
    person boxes' feet of ``mask`` for the cardboard channel (as the detector gives them).
    Returns (H, W) float32 z-depth, metres: with the cardboard channel, the network's
    correction carried onto the full-resolution cardboard
    (:func:`dchm.depth.refine_full_resolution`, as at inference), else the bilinearly
    upsampled output.
    """
    cfg: NetConfig = net.config  # type: ignore[assignment]
    net.eval()
    board = None
    if "cardboard" in cfg.extra_channels:
        if cam is None:
            raise ValueError("predict_depth: the 'cardboard' channel needs the view's camera")
        board = view_cardboard(mask, ground_depth, cam, **foot_args(feet))
    x = make_input(image, ground_depth, mask, cfg, cam, board)
    d = net(torch.from_numpy(x)[None].to(device))[0, 0].float().cpu().numpy() * cfg.depth_scale
    if board is not None:  # the same full-resolution composition as dchm.depth.OnnxDepth
        low = x[3 + list(cfg.extra_channels).index("cardboard")] * cfg.depth_scale
        return refine_full_resolution(d, low, board)
    H, W = image.shape[:2]
    return cv2.resize(d, (W, H), interpolation=cv2.INTER_LINEAR).astype(np.float32)
