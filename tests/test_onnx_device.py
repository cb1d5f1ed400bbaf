"""The ``device`` setting: onnxruntime providers for cpu / cuda, a clear refusal where
``onnxruntime-gpu`` is not installed (the CI has none)."""

from __future__ import annotations

import pytest

ort = pytest.importorskip("onnxruntime")

from dchm import onnxrt  # noqa: E402
from dchm.cli import main  # noqa: E402


@pytest.fixture(autouse=True)
def _reset(monkeypatch):  # type: ignore[no-untyped-def]
    monkeypatch.delenv("DCHM_DEVICE", raising=False)
    yield
    onnxrt.set_default_device(None)


def test_cpu_by_default_and_from_the_environment(monkeypatch) -> None:  # type: ignore[no-untyped-def]
    # a service started earlier in this process may have set the process default
    monkeypatch.setattr(onnxrt, "_default", None)
    monkeypatch.delenv("DCHM_DEVICE", raising=False)
    assert onnxrt.default_device() == "cpu"
    assert onnxrt.providers() == ["CPUExecutionProvider"]
    monkeypatch.setenv("DCHM_DEVICE", "tpu")
    with pytest.raises(onnxrt.DeviceError, match="expected one of"):
        onnxrt.providers()


def test_cuda_where_onnxruntime_gpu_is_installed(monkeypatch) -> None:  # type: ignore[no-untyped-def]
    monkeypatch.setattr(ort, "get_available_providers",
                        lambda: ["CUDAExecutionProvider", "CPUExecutionProvider"])
    assert onnxrt.providers("cuda") == ["CUDAExecutionProvider", "CPUExecutionProvider"]
    assert onnxrt.set_default_device("cuda") == "cuda"
    assert onnxrt.providers()[0] == "CUDAExecutionProvider"


def test_cuda_without_onnxruntime_gpu_is_refused(monkeypatch) -> None:  # type: ignore[no-untyped-def]
    monkeypatch.setattr(ort, "get_available_providers", lambda: ["CPUExecutionProvider"])
    with pytest.raises(onnxrt.DeviceError, match="install onnxruntime-gpu"):
        onnxrt.set_default_device("cuda")
    assert onnxrt.default_device() == "cpu"


def test_serve_refuses_cuda_in_one_line(monkeypatch, capsys) -> None:  # type: ignore[no-untyped-def]
    pytest.importorskip("fastapi")
    monkeypatch.setattr(ort, "get_available_providers", lambda: ["CPUExecutionProvider"])
    assert main(["serve", "--device", "cuda", "--port", "0"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("dchm serve: error: device 'cuda'") and "\n" not in err


def test_depth_model_runs_on_the_device_asked(monkeypatch) -> None:  # type: ignore[no-untyped-def]
    from dchm.depth import OnnxDepth
    from dchm.models import SHIPPED_MODELS_DIR

    d = OnnxDepth(SHIPPED_MODELS_DIR / "dchm-depth.onnx", device="cpu")
    assert d.session.get_providers() == ["CPUExecutionProvider"]
    monkeypatch.setattr(ort, "get_available_providers", lambda: ["CPUExecutionProvider"])
    with pytest.raises(onnxrt.DeviceError):
        OnnxDepth(SHIPPED_MODELS_DIR / "dchm-depth.onnx", device="cuda")
