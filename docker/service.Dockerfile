# Slim image of the detection service: the core library + the service extra, no torch.
# Build from the repository root:
#   docker build -f docker/service.Dockerfile -t dchm-service .
#   docker run --rm -p 8000:8000 dchm-service
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    DCHM_HOST=0.0.0.0 \
    DCHM_PORT=8000 \
    DCHM_STATE_DIR=/var/lib/dchm

WORKDIR /app

# Dependencies first (cached while only the code changes). opencv-python-headless needs no
# system X / GL libraries; libgomp is onnxruntime's OpenMP runtime.
RUN apt-get update \
    && apt-get install -y --no-install-recommends libgomp1 \
    && rm -rf /var/lib/apt/lists/*

COPY pyproject.toml setup.py README.md LICENSE ./
COPY dchm ./dchm
COPY service ./service
# training/ is left out on purpose: `dchm train` then reports itself unavailable.
# The shipped ONNX depth model(s) and their cards: installed as package data
# (dchm/shipped_models), the default model folder. Mount a folder of site models and set
# DCHM_MODEL_DIR to serve those; set DCHM_AUTH_TOKEN so that every route but /health needs
# `Authorization: Bearer <token>` (the image binds 0.0.0.0).
COPY models ./models

# The service extra only: fastapi, uvicorn, python-multipart, pydantic(-settings), httpx,
# simplejpeg, prometheus-client, swagger-ui-bundle-v2.
RUN pip install '.[service]' \
    && useradd --create-home --uid 10001 dchm \
    && mkdir -p /var/lib/dchm && chown dchm /var/lib/dchm

# The scene registry (SQLite; scenes and streams come back after a restart): mount a
# volume here to keep it across containers. Camera URLs need DCHM_STREAM_ALLOW (the
# camera hosts / networks); see docs/security.md.
VOLUME /var/lib/dchm
USER dchm
EXPOSE 8000

HEALTHCHECK --interval=30s --timeout=5s --start-period=20s --retries=3 \
    CMD python -c "import urllib.request,sys; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/health', timeout=4).status == 200 else 1)"

CMD ["dchm", "serve", "--host", "0.0.0.0", "--port", "8000"]
