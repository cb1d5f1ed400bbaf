"""ONNX export of the depth network with its model card (``docs/ARCHITECTURE.md``).

``export_onnx(net, "models/NAME.onnx", card)`` writes ``NAME.onnx`` (input ``"input"``
``(1, C, H, W)`` float32, output ``"depth"`` ``(1, 1, H, W)`` float32, fixed size = the card's
``input_size``) and ``NAME.json`` beside it. The card gets the contract fields from the
network's :class:`~training.config.NetConfig`; the caller's ``card`` adds or overrides the
rest (``name``, ``training``, ``metrics``).
"""

from __future__ import annotations

import copy
import json
import logging
import warnings
from pathlib import Path
from typing import Any

import torch
from torch import nn

from .depthnet import count_parameters

__all__ = ["export_onnx", "base_card", "card_path", "FORMAT_VERSION", "OPSET"]

log = logging.getLogger(__name__)

#: Model card format version written by this exporter.
FORMAT_VERSION = 1
#: ONNX opset of the export (onnxruntime >= 1.16 runs it).
OPSET = 17


def card_path(onnx_path: str | Path) -> Path:
    """``models/NAME.onnx`` -> ``models/NAME.json``."""
    return Path(onnx_path).with_suffix(".json")


def base_card(net: nn.Module, name: str) -> dict[str, Any]:
    """The contract fields of a model card, from the network's config."""
    cfg = net.config  # type: ignore[attr-defined]
    return {
        "name": name,
        "format_version": FORMAT_VERSION,
        **cfg.input_contract(),
        "output": "metric",
        "architecture": {
            "type": type(net).__name__,
            "description": ("U-Net predicting a log-ratio to a geometric prior: the cardboard "
                            "depth channel on person pixels (if present), the calibrated "
                            "ground depth elsewhere"),
            "net_config": cfg.to_dict(),
        },
        "parameters": count_parameters(net),
        # the cardboard input channel's settings in training (DepthConfig() at export):
        # the service builds that channel the same way even if its own defaults change
        "cardboard": _cardboard_settings(),
    }


def _cardboard_settings() -> dict[str, float]:
    from dchm.config import DepthConfig

    dc = DepthConfig()
    return {"window": dc.cardboard_window, "half_width": dc.cardboard_half_width,
            "offset": dc.cardboard_offset}


def export_onnx(net: nn.Module, path: str | Path, card: dict[str, Any] | None = None,
                ) -> tuple[Path, Path]:
    """Write ``path`` (ONNX) and its card ``path.with_suffix('.json')``.

    Parameters
    ----------
    net: a :class:`~training.depthnet.DepthNet` (or anything with ``.config: NetConfig``);
        it is exported from a CPU copy in eval mode, the original is left untouched.
    path: output ``.onnx`` path; parent folders are created.
    card: extra card fields (``training``, ``metrics``, ...), merged over the base card.

    Returns
    -------
    (onnx_path, card_path).
    """
    path = Path(path)
    if path.suffix != ".onnx":
        raise ValueError(f"export path {path}: must end in .onnx")
    path.parent.mkdir(parents=True, exist_ok=True)
    cfg = net.config  # type: ignore[attr-defined]
    c = 3 + len(cfg.extra_channels)
    cpu = copy.deepcopy(net).to("cpu").eval()
    dummy = torch.zeros(1, c, cfg.input_height, cfg.input_width)
    dummy[:, 3] = 1.0
    tmp = path.with_name(path.name + ".tmp")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with torch.no_grad():
            torch.onnx.export(cpu, (dummy,), str(tmp), input_names=["input"],
                              output_names=["depth"], opset_version=OPSET, dynamo=False)
    tmp.replace(path)
    full = base_card(cpu, path.stem)
    full.update(card or {})
    cp = card_path(path)
    cp.write_text(json.dumps(full, indent=1, default=_json_default))
    log.info("exported %s (%.1f MB) + %s", path, path.stat().st_size / 1e6, cp.name)
    return path, cp


def _json_default(o: Any) -> Any:
    try:
        import numpy as np

        if isinstance(o, np.generic):
            return o.item()
        if isinstance(o, np.ndarray):
            return o.tolist()
    except ImportError:  # pragma: no cover
        pass
    if isinstance(o, (tuple, set)):
        return list(o)
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
