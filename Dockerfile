# syntax=docker/dockerfile:1
# Two images from one file:
#   docker build --target api    -t regiontx-api .     # HTTP front end: no torch, small
#   docker build --target worker -t regiontx-worker .  # Celery worker with CUDA torch
# docker-compose.yml builds both and wires them to Redis and a shared data volume.

ARG PYTHON_VERSION=3.11

FROM python:${PYTHON_VERSION}-slim AS base
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    REGIONTX_DATA_DIR=/data
WORKDIR /app
RUN useradd --create-home --uid 1000 regiontx \
    && mkdir -p /data \
    && chown regiontx:regiontx /data
COPY pyproject.toml README.md ./
COPY model ./model
COPY service ./service
COPY worker ./worker

# The API: the core dependencies only (FastAPI, Celery client, point cloud readers).
FROM base AS api
RUN pip install .
USER regiontx
EXPOSE 8000
HEALTHCHECK --interval=10s --timeout=3s --retries=5 \
    CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=2)"]
CMD ["uvicorn", "service.app:app", "--host", "0.0.0.0", "--port", "8000", "--proxy-headers"]

# The worker: torch pinned (the PyPI Linux wheel of torch is the CUDA build, with its CUDA
# runtime libraries; the host needs only the NVIDIA driver and container toolkit).
FROM base AS worker
RUN apt-get update \
    && apt-get install -y --no-install-recommends libgomp1 libusb-1.0-0 \
    && rm -rf /var/lib/apt/lists/*
RUN pip install torch==2.13.0 \
    && pip install ".[model]"
USER regiontx
ENV REGIONTX_DEVICE=cuda
# One pool process per GPU; scale with `docker compose up --scale worker=N` (one GPU each).
CMD ["regiontx", "worker", "--device", "cuda", "--concurrency", "1"]
