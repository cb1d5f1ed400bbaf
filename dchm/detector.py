"""``dchm.Detector``: the service's detector for a notebook, in one import.

:class:`Detector` is :class:`dchm.pipeline.Detector` with the service's defaults: the
shipped ONNX depth model when no ``config`` chooses depth (cardboard depth when no model is
shipped), the background segmenter and DCHM fusion.
"""

from __future__ import annotations

from pathlib import Path

from .calibration import Calibration
from .config import DetectorConfig
from .depth import DepthProvider
from .models import shipped_model
from .pipeline import Detector as _PipelineDetector
from .segmentation import Segmenter

__all__ = ["Detector"]


class Detector(_PipelineDetector):
    """The service's detector (see :class:`dchm.pipeline.Detector` for ``detect``).

    Parameters
    ----------
    calibration: the site.
    config: all thresholds; default: :class:`DetectorConfig` with ONNX depth from ``model``.
    segmenter, depth: replace the configured segmenter / depth provider.
    model: an ONNX depth model (its card beside it); default: the shipped one. Used only
        when ``config`` is not given.
    """

    def __init__(self, calibration: Calibration, config: DetectorConfig | None = None,
                 segmenter: Segmenter | None = None, depth: DepthProvider | None = None,
                 *, model: str | Path | None = None) -> None:
        if config is None:
            path = Path(model) if model is not None else shipped_model()
            config = DetectorConfig()
            if path is not None and depth is None:
                config = config.replace(depth={"kind": "onnx", "model_path": str(path)})
        super().__init__(calibration, config=config, segmenter=segmenter, depth=depth)
