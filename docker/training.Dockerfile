# Offline training image (per site, label-free): core + training extra with the CPU torch.
# Build from the repository root:
#   docker build -f docker/training.Dockerfile -t dchm-training .
#   docker run --rm -v "$PWD/site:/data/site:ro" -v "$PWD/models:/models" dchm-training \
#       dchm train --dataset /data/site --out /models/site.onnx
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /app

RUN apt-get update \
    && apt-get install -y --no-install-recommends libgomp1 \
    && rm -rf /var/lib/apt/lists/*

# torch 2.13.0 CPU wheel first, from the PyTorch CPU index (a plain PyPI torch pulls CUDA).
RUN pip install --index-url https://download.pytorch.org/whl/cpu torch==2.13.0

# Exactly what the wheel is built from (tests/test_packaging.py builds and runs a wheel
# from a folder holding only these files): setup.py names the packages and the shipped
# models, LICENSE is the wheel's licence file.
COPY pyproject.toml setup.py README.md LICENSE ./
COPY dchm ./dchm
COPY service ./service
COPY training ./training
COPY models ./models

# The core's dependencies and the training extra (scikit-image, onnx, pyyaml); torch is
# already the pinned CPU wheel, so pip keeps it.
RUN pip install '.[training]'

CMD ["dchm", "train", "--help"]
