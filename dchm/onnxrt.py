"""Where the ONNX models run: the ``device`` setting (``cpu`` or ``cuda``).

Every onnxruntime session of the product (the depth network, the person boxes, a YOLO-seg
segmenter) takes its execution providers from :func:`providers`. The process default is
``DCHM_DEVICE`` (``cpu`` when unset); ``dchm serve --device`` and the service setting
``device`` set it, as does :func:`set_default_device`. ``cuda`` needs the
``onnxruntime-gpu`` package in place of ``onnxruntime`` (and a CUDA GPU); without it the
choice is refused with one line that says so, never silently run on the CPU.
"""

from __future__ import annotations

import os

__all__ = ["DEVICES", "DeviceError", "default_device", "set_default_device", "providers"]

DEVICES = ("cpu", "cuda")

_default: str | None = None


class DeviceError(ValueError):
    """The device asked for cannot run ONNX models here; the message says why."""


def _check(device: str) -> str:
    d = str(device).strip().lower()
    if d not in DEVICES:
        raise DeviceError(f"device {device!r}: expected one of {list(DEVICES)}")
    return d


def default_device() -> str:
    """The process default: :func:`set_default_device`'s, else ``DCHM_DEVICE``, else cpu."""
    return _default if _default is not None else _check(os.environ.get("DCHM_DEVICE") or "cpu")


def set_default_device(device: str | None) -> str:
    """Set (None: reset) the process default after checking that it can run; returns it."""
    global _default
    if device is None:
        _default = None
        return os.environ.get("DCHM_DEVICE") or "cpu"
    providers(device)  # refuse cuda here, at start-up, not at the first frame
    _default = _check(device)
    return _default


def providers(device: str | None = None) -> list[str]:
    """onnxruntime execution providers for ``device`` (default :func:`default_device`).

    ``cuda`` gives ``["CUDAExecutionProvider", "CPUExecutionProvider"]`` (operators CUDA
    lacks fall back to the CPU) and raises :class:`DeviceError` when this onnxruntime has
    no CUDA provider.
    """
    d = _check(device) if device is not None else default_device()
    if d == "cpu":
        return ["CPUExecutionProvider"]
    import onnxruntime as ort

    have = ort.get_available_providers()
    if "CUDAExecutionProvider" not in have:
        raise DeviceError(
            "device 'cuda': this onnxruntime has no CUDA provider (it has "
            f"{', '.join(have)}); install onnxruntime-gpu in place of onnxruntime "
            "(pip uninstall onnxruntime && pip install onnxruntime-gpu), or use device cpu")
    return ["CUDAExecutionProvider", "CPUExecutionProvider"]
