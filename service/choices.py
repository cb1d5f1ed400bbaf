"""The service's choices, each a type defined once (everything else derives from these).

``Segmenter``, ``DepthKind`` and ``Method`` are the values of the ``segmenter``, ``depth``
and ``method`` fields; the tuples are the same values for messages and the OpenAPI enums.
"""

from __future__ import annotations

from typing import Literal, get_args

__all__ = ["Segmenter", "DepthKind", "Method", "SEGMENTERS", "DEPTHS", "METHODS"]

Segmenter = Literal["background", "given", "onnx"]
DepthKind = Literal["onnx", "cardboard", "oracle"]
Method = Literal["dchm", "footpoint"]

SEGMENTERS: tuple[str, ...] = get_args(Segmenter)
DEPTHS: tuple[str, ...] = get_args(DepthKind)
METHODS: tuple[str, ...] = get_args(Method)
