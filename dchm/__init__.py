"""DCHM core library: calibrated geometry, datasets, simulation, segmentation, depth
runtime, fusion, matching, clustering, evaluation and pictures. No torch, no web.

``from dchm import Detector`` gives the service's detector: the shipped ONNX depth model
by default (cardboard depth when none is found), the background segmenter, DCHM fusion.
"""

from __future__ import annotations

from typing import Any

__version__ = "0.1.0"

__all__ = ["Detector", "__version__"]


def __getattr__(name: str) -> Any:  # lazy, so that ``import dchm`` stays light
    if name == "Detector":
        from .detector import Detector

        return Detector
    raise AttributeError(f"module 'dchm' has no attribute {name!r}")
