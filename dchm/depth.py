"""Depth per view (DESIGN.md step 3), pluggable behind :class:`DepthProvider`.

``provider.estimate(image, cam, *, ground_depth, mask) -> (H, W) float32`` z-depth in
metres (0 = unknown), where ``image`` is the (H, W, 3) uint8 RGB view, ``cam`` its camera at
that size, ``ground_depth`` = ``geometry.ground_depth_map(cam, ground)`` and ``mask`` the
view's (H, W) int32 label image.

* :class:`CardboardDepth`: no model; each person's pixels stand upright at the depth where
  the mask meets the ground (per blob and column).
* :class:`OracleDepth`: ground-truth depth supplied with the frame set (synthetic scenes).
* :class:`OnnxDepth`: an ONNX network and its model card (docs/ARCHITECTURE.md); relative
  outputs get the ground-median scale of DESIGN.md.
"""

from __future__ import annotations

import dataclasses
import json
import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import cv2
import numpy as np
from scipy.ndimage import maximum_filter1d

from .calibration import Camera
from .config import ConfigError, DepthConfig
from .geometry import backproject, pixel_rays

__all__ = [
    "DepthError",
    "DepthProvider",
    "CardboardDepth",
    "OracleDepth",
    "OnnxDepth",
    "card_cardboard",
    "ModelCard",
    "load_card",
    "ground_median_scale",
    "network_input",
    "refine_full_resolution",
    "view_cardboard",
    "board_height",
    "BOARD_HEIGHT_SCALE",
    "cardboard_boards",
    "cardboard_depth",
    "make_depth",
]

log = logging.getLogger(__name__)


class DepthError(ValueError):
    """Bad depth input, a missing model or card, or no supplied depth."""


@runtime_checkable
class DepthProvider(Protocol):
    """Depth per view; see the module docstring for the contract."""

    def estimate(self, image: np.ndarray, cam: Camera, *, ground_depth: np.ndarray,
                 mask: np.ndarray) -> np.ndarray: ...


def _check_map(a: np.ndarray, shape: tuple[int, int], name: str) -> np.ndarray:
    arr = np.asarray(a)
    if arr.shape != shape:
        raise DepthError(f"{name}: expected shape {shape}, got {arr.shape}")
    return arr


# -- ground-median scale ------------------------------------------------------------------
def ground_median_scale(pred: np.ndarray, ground_depth: np.ndarray,
                        mask: np.ndarray | None = None, min_pixels: int = 100) -> float | None:
    """Metric scale of a relative depth map from the calibrated ground.

    ``scale = median over ground pixels of ground_depth / pred`` (DESIGN.md step 3), over
    pixels with ground (``ground_depth > 0``), a positive prediction and no person
    (``mask == 0``). Returns None when fewer than ``min_pixels`` such pixels exist.

    pred, ground_depth: (H, W) float; mask: (H, W) labels or None.
    """
    ok = (ground_depth > 0) & (pred > 1e-6) & np.isfinite(pred)
    if mask is not None:
        ok &= mask == 0
    if int(ok.sum()) < min_pixels:
        return None
    return float(np.median(ground_depth[ok] / pred[ok]))


# -- cardboard ------------------------------------------------------------------------------
def cardboard_depth(labels: np.ndarray, ground_depth: np.ndarray, window: int = 3, *,
                    cam: Camera | None = None, half_width: float = 0.2, offset: float = 0.0,
                    foot_floor: Mapping[int, np.ndarray] | None = None,
                    foot_rows: Mapping[int, np.ndarray] | None = None) -> np.ndarray:
    """The geometric baseline: every blob stands upright where it meets the ground.

    One board at ``offset``: :func:`cardboard_boards` with ``offsets=(offset,)``.
    """
    return cardboard_boards(labels, ground_depth, window, cam=cam, half_width=half_width,
                            offsets=(offset,), foot_floor=foot_floor, foot_rows=foot_rows)[0]


def cardboard_boards(labels: np.ndarray, ground_depth: np.ndarray, window: int = 3, *,
                     cam: Camera | None = None, half_width: float = 0.2,
                     offsets: Sequence[float] = (0.0,),
                     foot_floor: Mapping[int, np.ndarray] | None = None,
                     foot_rows: Mapping[int, np.ndarray] | None = None) -> list[np.ndarray]:
    """Cardboard depth of one view at several board offsets, the blobs' feet found once.

    For each label and column, the foot row is the lowest pixel of that label within
    +- ``window`` columns; with ``cam`` the window grows to a person's half width at that
    column's foot depth, ``ceil(f * half_width / depth)`` columns, so that the gap between
    the legs and the arms take the feet's depth. The foot depth is the ground's at the foot
    pixel's lower edge (the pixel centre's ray meets the ground behind the contact point).
    Columns whose foot sees no ground take the nearest column of the same label that does;
    labels without any ground foot get 0 (unknown).

    Without ``cam`` every pixel of the column takes the foot depth (a board perpendicular to
    the optical axis). With ``cam`` the board is vertical: each pixel's depth puts it on the
    vertical plane through the foot point that faces the camera, moved ``offset`` metres
    further away (the body axis lies behind the visible foot).

    ``foot_floor`` (label -> (W,) int rows, -1 = none) lowers a label's foot row in a column
    to at least that row before the window search: feet that the mask lost but something else
    found (a person box's bottom, :func:`dchm.box_feet.box_foot_rows`). ``foot_rows`` (same
    form) sets it to that row, higher or lower (a part of a blob cut per person,
    :func:`dchm.box_feet.split_by_boxes`, stands on its own person's feet).

    labels: (H, W) int labels, 0 = background. ground_depth: (H, W) float metres, 0 = none.
    cam: the camera at (H, W). offsets: metres, one board per entry. Returns a list of
    (H, W) float32 metres, one per offset, non-zero only on labelled pixels with a known
    foot.
    """
    H, W = labels.shape
    outs = [np.zeros((H, W), np.float32) for _ in offsets]
    fg = labels > 0
    if not fg.any():
        return outs
    rows, cols = np.nonzero(fg)
    vals = labels[rows, cols].astype(np.int64, copy=False)
    top = int(vals.max())
    if top <= 1 << 20:  # label -> index by a lookup table (np.unique sorts every pixel)
        held = np.bincount(vals, minlength=top + 1) > 0
        inv = (np.cumsum(held) - 1)[vals]
        uniq = np.flatnonzero(held)                    # label of each index, ascending
    else:
        uniq, inv = np.unique(vals, return_inverse=True)
        inv = inv.reshape(-1)
    nl = int(uniq.size)
    bottom = np.full((nl, W), -1, np.int64)
    np.maximum.at(bottom, (inv, cols), rows)
    present = bottom >= 0
    if foot_floor or foot_rows:
        for given, exact in ((foot_floor, False), (foot_rows, True)):
            for key, fr in (given or {}).items():
                i = int(np.searchsorted(uniq, int(key)))
                if i >= uniq.size or uniq[i] != int(key):
                    continue                           # a label this image does not hold
                fr = np.clip(np.asarray(fr, np.int64).reshape(W), -1, H - 1)
                new = np.where(fr >= 0, fr, bottom[i]) if exact else np.maximum(bottom[i], fr)
                bottom[i] = np.where(present[i], new, -1)
    colidx = np.broadcast_to(np.arange(W), (nl, W))
    win = np.full((nl, W), int(window), np.int64)
    if cam is not None:
        focal = 0.5 * (cam.K[0, 0] + cam.K[1, 1])
        d0 = ground_depth[np.clip(bottom, 0, H - 1), colidx]
        w_geo = np.where(d0 > 0, np.ceil(focal * half_width / np.maximum(d0, 1e-3)), 0)
        win = np.maximum(win, np.minimum(w_geo, W).astype(np.int64))
    if win.max() > 0:  # running max over +- win columns, per label (a few window sizes)
        best = bottom.copy()
        sizes = np.unique(np.minimum(2 ** np.ceil(np.log2(np.maximum(win[present], 1))), W))
        for k in sizes.astype(np.int64):
            mx = maximum_filter1d(bottom, size=2 * k + 1, axis=1, mode="constant", cval=-1)
            sel = present & (win > k // 2) & (win <= k)
            best = np.where(sel, mx, best)
        bottom = np.where(present, best, -1)
    gd_c = ground_depth[np.clip(bottom, 0, H - 1), colidx]
    gd_n = ground_depth[np.clip(bottom + 1, 0, H - 1), colidx]
    gd = np.where(present, np.where((gd_n > 0) & (bottom + 1 < H), 0.5 * (gd_c + gd_n), gd_c),
                  0.0)
    valid = gd > 0
    # nearest valid column per label (forward / backward fill, pick the closer)
    big = np.iinfo(np.int64).max
    idx_f = np.maximum.accumulate(np.where(valid, colidx, -1), axis=1)
    idx_b = np.minimum.accumulate(np.where(valid, colidx, W * 4)[:, ::-1], axis=1)[:, ::-1]
    dist_f = np.where(idx_f >= 0, colidx - idx_f, big)
    dist_b = np.where(idx_b < W * 4, idx_b - colidx, big)
    near = np.clip(np.where(dist_f <= dist_b, idx_f, idx_b), 0, W - 1)
    has = (dist_f < big) | (dist_b < big)
    depth_lc = np.where(has, np.take_along_axis(gd, near, axis=1), 0.0)   # (nl, W)
    known = depth_lc[inv, cols] > 0
    if cam is None:
        for out, offset in zip(outs, offsets, strict=True):
            out[rows, cols] = np.where(known, depth_lc[inv, cols] + offset, 0.0)
        return outs
    # vertical board: foot point F of the (label, source column); plane normal n = the
    # horizontal direction camera -> F; pixel depth s = (|F - o|_xy + offset) / (n . ray)
    src = np.take_along_axis(np.where(has, near, 0), np.zeros((nl, 1), np.int64) + colidx, 1)
    fr = np.take_along_axis(bottom, src, axis=1).astype(np.float64) + 0.5
    li, ci = np.nonzero(has & present)
    o, dirs = pixel_rays(np.stack([src[li, ci], fr[li, ci]], axis=1).astype(np.float64), cam)
    F = o + dirs * depth_lc[li, ci][:, None]
    hv = F[:, :2] - o[:2]
    hdist = np.linalg.norm(hv, axis=1)
    n = np.zeros((li.size, 3))
    n[:, :2] = hv / np.maximum(hdist, 1e-9)[:, None]
    key = np.full((nl, W), -1, np.int64)
    key[li, ci] = np.arange(li.size)
    k = key[inv, cols]
    ok = known & (k >= 0)
    _, pdirs = pixel_rays(np.stack([cols[ok], rows[ok]], axis=1).astype(np.float64), cam)
    kk = k[ok]
    denom = np.einsum("ij,ij->i", n[kk], pdirs)
    denom = np.where(denom > 1e-6, denom, np.nan)
    hk = hdist[kk]
    for out, offset in zip(outs, offsets, strict=True):
        s = (hk + offset) / denom
        out[rows[ok], cols[ok]] = np.where(np.isfinite(s) & (s > 0), s, 0.0)
    return outs


class CardboardDepth:
    """:func:`cardboard_depth` as a :class:`DepthProvider` (no model, no weights)."""

    def __init__(self, config: DepthConfig | None = None) -> None:
        self.config = config or DepthConfig()

    def estimate(self, image: np.ndarray, cam: Camera, *, ground_depth: np.ndarray,
                 mask: np.ndarray) -> np.ndarray:
        shape = (cam.height, cam.width)
        _check_map(ground_depth, shape, f"ground_depth {cam.name!r}")
        _check_map(mask, shape, f"mask {cam.name!r}")
        cfg = self.config
        return cardboard_depth(mask, ground_depth, cfg.cardboard_window, cam=cam,
                               half_width=cfg.cardboard_half_width, offset=cfg.cardboard_offset)


class OracleDepth:
    """Ground-truth depth supplied per frame set (``set_depths({name: (H, W) metres})``);
    resized (nearest) to the requested view size."""

    def __init__(self, depths: Mapping[str, np.ndarray] | None = None) -> None:
        self.depths: dict[str, np.ndarray] = dict(depths or {})

    def set_depths(self, depths: Mapping[str, np.ndarray]) -> None:
        self.depths = dict(depths)

    def estimate(self, image: np.ndarray, cam: Camera, *, ground_depth: np.ndarray,
                 mask: np.ndarray) -> np.ndarray:
        if cam.name not in self.depths:
            raise DepthError(f"camera {cam.name!r}: oracle depth needs a supplied depth map")
        return resize_depth(self.depths[cam.name], cam.height, cam.width, cam.name)


def resize_depth(depth: np.ndarray, height: int, width: int, name: str = "depth"
                 ) -> np.ndarray:
    """(h, w) metres -> (height, width) float32 by nearest neighbour (keeps edges sharp)."""
    d = np.asarray(depth, np.float32)
    if d.ndim != 2:
        raise DepthError(f"depth {name!r}: expected a (H, W) map, got shape {d.shape}")
    d = np.where(np.isfinite(d) & (d > 0), d, 0.0).astype(np.float32)
    if d.shape != (height, width):
        d = cv2.resize(d, (width, height), interpolation=cv2.INTER_NEAREST)
    return d


# -- ONNX ------------------------------------------------------------------------------------
_CARD_KEYS = ("input_size", "mean", "std", "extra_channels", "depth_scale", "output")
_EXTRA = ("ground_depth", "mask", "cardboard", "board_height")

#: metres per unit of the ``board_height`` input channel
BOARD_HEIGHT_SCALE = 2.0


class ModelCard(dict):  # type: ignore[type-arg]
    """The model card JSON (a dict), validated; see docs/ARCHITECTURE.md."""

    @property
    def input_size(self) -> tuple[int, int]:
        h, w = self["input_size"]
        return int(h), int(w)


def load_card(model_path: str | Path) -> ModelCard:
    """Read and check ``<model>.json`` beside ``<model>.onnx``."""
    card_path = Path(model_path).with_suffix(".json")
    if not card_path.is_file():
        raise DepthError(f"model card not found: {card_path}")
    try:
        card: dict[str, Any] = json.loads(card_path.read_text())
    except json.JSONDecodeError as exc:
        raise DepthError(f"model card {card_path.name}: not valid JSON ({exc})") from None
    for key in _CARD_KEYS:
        if key not in card:
            raise DepthError(f"model card {card_path.name}: missing field '{key}'")
    size = card["input_size"]
    if not (isinstance(size, list) and len(size) == 2 and all(int(s) > 0 for s in size)):
        raise DepthError(f"model card {card_path.name}: field 'input_size' must be [H, W]")
    for key in ("mean", "std"):
        v = card[key]
        if not (isinstance(v, list) and len(v) == 3):
            raise DepthError(f"model card {card_path.name}: field '{key}' needs 3 numbers")
    if any(float(s) <= 0 for s in card["std"]):
        raise DepthError(f"model card {card_path.name}: field 'std' must be positive")
    bad = [c for c in card["extra_channels"] if c not in _EXTRA]
    if bad:
        raise DepthError(f"model card {card_path.name}: unknown extra_channels {bad}; "
                         f"known {list(_EXTRA)}")
    if card["output"] not in ("metric", "relative"):
        raise DepthError(f"model card {card_path.name}: field 'output' must be 'metric' or "
                         f"'relative', got {card['output']!r}")
    if float(card["depth_scale"]) <= 0:
        raise DepthError(f"model card {card_path.name}: field 'depth_scale' must be positive")
    return ModelCard(card)


def card_cardboard(card: Mapping[str, Any], config: DepthConfig) -> DepthConfig:
    """``config`` with the cardboard settings a network was trained with, when its card
    records them (field ``cardboard``: ``window``, ``half_width``, ``offset``), so that its
    cardboard input channel means what it meant in training whatever the detector's own
    cardboard depth uses. A card without the field takes ``config`` as it is."""
    cb = card.get("cardboard")
    if not isinstance(cb, Mapping):
        return config
    try:
        return dataclasses.replace(
            config, cardboard_window=int(cb.get("window", config.cardboard_window)),
            cardboard_half_width=float(cb.get("half_width", config.cardboard_half_width)),
            cardboard_offset=float(cb.get("offset", config.cardboard_offset)))
    except (TypeError, ValueError, ConfigError) as exc:
        raise DepthError(f"model card: field 'cardboard' is not valid: {exc}") from None


def view_cardboard(mask: np.ndarray, ground_depth: np.ndarray, cam: Camera,
                   depth_config: DepthConfig | None = None,
                   foot_floor: Mapping[int, np.ndarray] | None = None,
                   foot_rows: Mapping[int, np.ndarray] | None = None) -> np.ndarray:
    """:func:`cardboard_depth` with the settings of ``depth_config`` (H, W) metres
    (``foot_floor``, ``foot_rows``: see :func:`cardboard_boards`)."""
    cfg = depth_config or DepthConfig()
    return cardboard_depth(np.asarray(mask), np.asarray(ground_depth, np.float32),
                           cfg.cardboard_window, cam=cam, half_width=cfg.cardboard_half_width,
                           offset=cfg.cardboard_offset, foot_floor=foot_floor,
                           foot_rows=foot_rows)


def board_height(cardboard: np.ndarray, cam: Camera) -> np.ndarray:
    """Height above the ground of each pixel's point on its cardboard board.

    cardboard: (H, W) float32 z-depth, metres (0 = unknown), e.g. :func:`view_cardboard`;
    cam: the camera at (H, W). Returns (H, W) float32 metres, 0 where the depth is unknown.
    A pixel standing higher than a person can be (about 2 m) cannot lie on the board of the
    blob's visible foot: it belongs to someone farther away whose feet are hidden.
    """
    d = np.asarray(cardboard, np.float32)
    out = np.zeros(d.shape, np.float32)
    vv, uu = np.nonzero(d > 0)
    if vv.size:
        X = backproject(np.stack([uu, vv], axis=1).astype(np.float64),
                        d[vv, uu].astype(np.float64), cam)
        out[vv, uu] = X[:, 2].astype(np.float32)
    return out


def network_input(image: np.ndarray, ground_depth: np.ndarray, mask: np.ndarray,
                  card: Mapping[str, Any], *, cam: Camera | None = None,
                  depth_config: DepthConfig | None = None,
                  cardboard: np.ndarray | None = None) -> np.ndarray:
    """One view's depth-network input, the ONNX card contract (docs/ARCHITECTURE.md).

    The single implementation shared by inference (:class:`OnnxDepth`) and training
    (``training.depthnet.make_input``), so the two cannot drift apart.

    Parameters
    ----------
    image: (H, W, 3) uint8 RGB.
    ground_depth: (H, W) float32 ground z-depth, metres (0 = no calibrated ground).
    mask: (H, W) label image (> 0 = person).
    card: needs ``input_size`` [h, w], ``mean``, ``std``, ``extra_channels``,
        ``depth_scale``.
    cam: the view's camera at (H, W); needed by the ``"cardboard"`` channel.
    depth_config: cardboard settings (default :class:`DepthConfig`).
    cardboard: the view's :func:`view_cardboard` (H, W) metres, if already computed.

    Returns
    -------
    (C, h, w) float32: normalised RGB (``INTER_AREA``), then per extra channel:
    ``ground_depth / depth_scale`` (nearest), ``mask`` 0/1 (nearest), ``cardboard``:
    :func:`cardboard_depth` at full resolution / depth_scale (nearest), 0 off people,
    ``board_height``: :func:`board_height` of that cardboard / ``BOARD_HEIGHT_SCALE``
    (nearest), 0 off people.
    """
    h, w = (int(v) for v in card["input_size"])
    scale = float(card["depth_scale"])
    mean = np.asarray(card["mean"], np.float32).reshape(3, 1, 1)
    std = np.asarray(card["std"], np.float32).reshape(3, 1, 1)
    rgb = cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0
    chans = [(rgb.transpose(2, 0, 1) - mean) / std]
    for extra in card["extra_channels"]:
        if extra == "ground_depth":
            src = np.asarray(ground_depth, np.float32) / scale
        elif extra == "mask":
            src = (np.asarray(mask) > 0).astype(np.float32)
        elif extra in ("cardboard", "board_height"):
            # the camera builds the cardboard (unless given) and lifts it to heights
            if cam is None and (cardboard is None or extra == "board_height"):
                raise DepthError(f"the {extra!r} input channel needs the view's camera")
            if cardboard is None:
                cardboard = view_cardboard(mask, ground_depth, cam, depth_config)
            if extra == "cardboard":
                src = np.asarray(cardboard, np.float32) / scale
            else:
                src = board_height(cardboard, cam) / BOARD_HEIGHT_SCALE
        else:
            raise DepthError(f"unknown extra channel {extra!r}; known {list(_EXTRA)}")
        chans.append(cv2.resize(src, (w, h), interpolation=cv2.INTER_NEAREST)[None])
    return np.concatenate(chans, axis=0).astype(np.float32)


def refine_full_resolution(pred_low: np.ndarray, cardboard_low: np.ndarray,
                           cardboard_full: np.ndarray) -> np.ndarray:
    """Carry a low-resolution network's correction onto the full-resolution cardboard.

    pred_low: (h, w) network depth, metres; cardboard_low: (h, w) the cardboard channel it
    saw, metres (0 = unknown); cardboard_full: (H, W) cardboard depth, metres.
    Returns (H, W) float32 metres: on pixels with full-resolution cardboard depth,
    ``cardboard_full * upsample(pred_low / cardboard_low)`` (ratio 1 where the low-res
    cardboard is unknown); elsewhere the bilinearly upsampled ``pred_low``.
    """
    H, W = cardboard_full.shape
    known = cardboard_low > 0
    ratio = np.ones_like(pred_low, dtype=np.float32)
    ratio[known] = pred_low[known] / cardboard_low[known]
    ratio_full = cv2.resize(ratio, (W, H), interpolation=cv2.INTER_LINEAR)
    out = cv2.resize(pred_low.astype(np.float32), (W, H), interpolation=cv2.INTER_LINEAR)
    on = cardboard_full > 0
    out[on] = cardboard_full[on] * ratio_full[on]
    return out.astype(np.float32)


class OnnxDepth:
    """An ONNX depth network with its model card (docs/ARCHITECTURE.md contract).

    Input ``"input"`` (1, 3 + len(extra_channels), H, W): RGB in [0, 1] normalised with the
    card's mean / std, then ``ground_depth / depth_scale`` and / or the person ``mask``.
    Output ``"depth"`` (1, 1, H, W): metres = output * depth_scale (``"metric"``) or scaled
    per view by :func:`ground_median_scale` (``"relative"``). The prediction is resized back
    to the view (bilinear) and kept where positive.
    """

    def __init__(self, model_path: str | Path, config: DepthConfig | None = None, *,
                 device: str | None = None) -> None:
        import onnxruntime as ort

        from .onnxrt import providers

        path = Path(model_path)
        if not path.is_file():
            raise DepthError(f"depth model not found: {path}")
        self.path = path
        self.card = load_card(path)
        self.config = card_cardboard(self.card, config or DepthConfig())
        so = ort.SessionOptions()
        so.intra_op_num_threads = 2
        # device: "cpu" | "cuda" (default: dchm.onnxrt.default_device(), DCHM_DEVICE)
        self.session = ort.InferenceSession(str(path), so, providers=providers(device))
        names = [i.name for i in self.session.get_inputs()]
        self.input_name = "input" if "input" in names else names[0]
        outs = [o.name for o in self.session.get_outputs()]
        self.output_name = "depth" if "depth" in outs else outs[0]
        self.depth_scale = float(self.card["depth_scale"])

    @property
    def name(self) -> str:
        return str(self.card.get("name", self.path.stem))

    def prepare(self, image: np.ndarray, ground_depth: np.ndarray, mask: np.ndarray,
                cam: Camera | None = None, cardboard: np.ndarray | None = None) -> np.ndarray:
        """The network input (1, C, H, W) float32 for one view (see :func:`network_input`)."""
        return network_input(image, ground_depth, mask, self.card, cam=cam,
                             depth_config=self.config, cardboard=cardboard)[None]

    def estimate(self, image: np.ndarray, cam: Camera, *, ground_depth: np.ndarray,
                 mask: np.ndarray, cardboard: np.ndarray | None = None) -> np.ndarray:
        """Depth (H, W) float32 metres of one view.

        cardboard: optional (H, W) cardboard depth of this view, metres, made with this
        provider's settings (``view_cardboard(mask, ground_depth, cam, self.config)``),
        when the caller already has it; computed here otherwise.
        """
        shape = (cam.height, cam.width)
        _check_map(image[..., 0], shape, f"image {cam.name!r}")
        _check_map(ground_depth, shape, f"ground_depth {cam.name!r}")
        _check_map(mask, shape, f"mask {cam.name!r}")
        extra = list(self.card["extra_channels"])
        board = None
        if "cardboard" in extra:
            board = (_check_map(cardboard, shape, f"cardboard {cam.name!r}")
                     if cardboard is not None else
                     view_cardboard(mask, ground_depth, cam, self.config))
        x = self.prepare(image, ground_depth, mask, cam, board)
        (y,) = self.session.run([self.output_name], {self.input_name: x})
        y = np.asarray(y, np.float32)
        if y.ndim != 4 or y.shape[:2] != (1, 1):
            raise DepthError(f"{self.path.name}: expected output (1, 1, H, W), got {y.shape}")
        metric = self.card["output"] == "metric"
        if metric and board is not None and self.config.full_res_refine:
            low = x[0, 3 + extra.index("cardboard")] * self.depth_scale
            depth = refine_full_resolution(y[0, 0] * self.depth_scale, low, board)
        else:
            pred = cv2.resize(y[0, 0], (cam.width, cam.height), interpolation=cv2.INTER_LINEAR)
            if metric:
                depth = pred * self.depth_scale
            else:
                scale = ground_median_scale(pred, ground_depth, mask,
                                            self.config.min_ground_pixels)
                if scale is None:
                    log.warning("camera %s: too few ground pixels for the depth scale",
                                cam.name)
                    return np.zeros(shape, np.float32)
                depth = pred * scale
        return np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32)


def make_depth(config: DepthConfig) -> DepthProvider:
    """The provider ``config.kind`` names."""
    if config.kind == "cardboard":
        return CardboardDepth(config)
    if config.kind == "onnx":
        assert config.model_path is not None  # checked by the config
        return OnnxDepth(config.model_path, config)
    return OracleDepth()
