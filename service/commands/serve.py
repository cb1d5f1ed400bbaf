"""``dchm serve``: the FastAPI detection service under uvicorn."""

from __future__ import annotations

import argparse
import os

from service.choices import DEPTHS, SEGMENTERS

#: The state folder of ``dchm serve`` when neither ``--state-dir`` nor ``DCHM_STATE_DIR``
#: names one (relative to the working directory).
DEFAULT_STATE_DIR = "dchm-state"

HELP = "run the detection service (FastAPI + uvicorn): GET /health, PUT /scenes/{id}, POST /detect"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--host", default=None, help="bind address (default 127.0.0.1, DCHM_HOST)")
    p.add_argument("--port", type=int, default=None, help="port (default 8000, DCHM_PORT)")
    p.add_argument("--model", default=None,
                   help="ONNX depth model with its card JSON beside it (default: the shipped "
                        "models/*.onnx if any, else depth falls back to cardboard)")
    p.add_argument("--no-model", action="store_true", help="load no default depth model")
    p.add_argument("--model-dir", default=None,
                   help="the model folder: scenes name their depth model from it "
                        "(default: the shipped models/, DCHM_MODEL_DIR); the default model is "
                        "its first unless --model is given")
    p.add_argument("--workers", type=int, default=None,
                   help="detections run at once (default 2, DCHM_WORKERS)")
    p.add_argument("--max-queue", type=int, default=None,
                   help="requests that may wait for a worker before 503 (default 4)")
    p.add_argument("--max-request-mb", type=float, default=None,
                   help="largest request body, MiB (default 64); larger -> 413")
    p.add_argument("--depth", choices=DEPTHS, default=None,
                   help="default depth provider of scenes that choose none")
    p.add_argument("--segmenter", choices=SEGMENTERS, default=None,
                   help="default segmenter of scenes that choose none")
    p.add_argument("--state-dir", default=None,
                   help="folder of the scene registry (SQLite; scenes and streams come back "
                        f"after a restart); default {DEFAULT_STATE_DIR} (DCHM_STATE_DIR); "
                        "':memory:' keeps it in memory only")
    p.add_argument("--device", choices=["cpu", "cuda"], default=None,
                   help="where the ONNX models run (default cpu, DCHM_DEVICE); cuda needs "
                        "onnxruntime-gpu in place of onnxruntime")


def settings_from_args(args: argparse.Namespace):  # -> Settings (import kept lazy)
    from service.core.config import Settings

    over: dict[str, object] = {}
    for arg, key in (("host", "host"), ("port", "port"), ("model", "model_path"),
                     ("model_dir", "model_dir"),
                     ("workers", "workers"), ("max_queue", "max_queue"),
                     ("depth", "depth_default"), ("segmenter", "segmenter_default"),
                     ("device", "device")):
        v = getattr(args, arg, None)
        if v is not None:
            over[key] = v
    if getattr(args, "no_model", False):
        over["no_model"] = True
    state_dir = getattr(args, "state_dir", None)
    if state_dir is not None:
        over["state_dir"] = state_dir
    elif not os.environ.get("DCHM_STATE_DIR"):
        over["state_dir"] = DEFAULT_STATE_DIR
    if getattr(args, "max_request_mb", None) is not None:
        over["max_request_bytes"] = int(args.max_request_mb * 1024 * 1024)
    return Settings(**over)


def run(args: argparse.Namespace) -> int:
    import uvicorn
    from pydantic import ValidationError

    from service.main import create_app
    from service.runtime import Runtime
    from service.streams import StreamSettings

    try:
        settings = settings_from_args(args)
        StreamSettings()  # DCHM_STREAM_* checked now (a bad allow list: one line, exit 2)
    except ValidationError as exc:
        raise ValueError(f"bad settings: {exc.errors()[0]['loc']}: {exc.errors()[0]['msg']}"
                         ) from None
    from dchm.onnxrt import set_default_device

    set_default_device(settings.device)  # cuda without onnxruntime-gpu: one line, exit 2
    # Load the model here, so that a bad model is one error line (exit 2), not a traceback
    # from inside uvicorn's lifespan.
    runtime = Runtime.start(settings)
    app = create_app(settings, runtime=runtime)
    m = runtime.model
    print(f"dchm serve: http://{settings.host}:{settings.port} (docs at /docs); depth model "
          f"{m.name + ' (' + m.path + ')' if m else 'none (cardboard)'}; model folder "
          f"{runtime.models.folder}: {runtime.models.available()}"
          f"{'; bearer token required' if settings.auth_token else ''}; scene registry "
          f"{settings.state_dir or ':memory:'} ({len(runtime.store)} scenes)", flush=True)
    from service.server import header_timeout_protocol

    uvicorn.run(app, host=settings.host, port=settings.port,
                log_level=settings.log_level, access_log=False,
                http=header_timeout_protocol(settings.header_timeout_s))
    return 0
