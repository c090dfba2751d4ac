# bluevla's serving image (not built on the machine this was written on: no Docker engine there; the tests check
# this file against the real CLI and endpoints and start the service with this image's entry command and ENV).
#
#   CPU (default):  docker build -f deploy/Dockerfile -t bluevla:cpu .
#   CUDA:           docker build -f deploy/Dockerfile -t bluevla:cuda \
#                     --build-arg BASE_IMAGE=nvidia/cuda:12.8.1-cudnn-runtime-ubuntu24.04 \
#                     --build-arg TORCH_INDEX_URL=https://download.pytorch.org/whl/cu128 .
#   Ray nodes:      add --build-arg EXTRAS="[ray]" (deploy/ is copied into /app either way)
#   Run:            docker run -p 8000:8000 bluevla:cpu                       # drive backbone + its default gate
#                   docker run -p 8000:8000 -v /srv/bluevla:/models:ro \
#                     -e BLUEVLA_BACKBONE=/models/simlingo-1b -e BLUEVLA_GATE=/models/gate.onnx bluevla:cuda
ARG BASE_IMAGE=python:3.11-slim-bookworm

# ---- build: a virtual environment with torch and bluevla (no compilers needed: all wheels) -----------------------
FROM ${BASE_IMAGE} AS build
ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
ARG EXTRAS=""
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
# CUDA bases have no Python: take the distribution's (both stages use the same base, so the venv's links hold).
RUN if ! command -v python3 >/dev/null; then \
      apt-get update && apt-get install -y --no-install-recommends python3 python3-venv \
      && rm -rf /var/lib/apt/lists/*; \
    fi \
    && python3 -m venv /opt/bluevla
ENV PATH=/opt/bluevla/bin:$PATH
# torch first, from the index that matches the base (CPU or a CUDA build); then the project (not editable).
RUN pip install --upgrade pip && pip install --index-url ${TORCH_INDEX_URL} torch==${TORCH_VERSION}
WORKDIR /src
COPY pyproject.toml README.md ./
COPY models models
COPY service service
COPY clients clients
RUN pip install ".${EXTRAS}"
# The default must load in the image as built: the trained drive backbone + its shipped gate, one frame per branch.
RUN HF_HUB_OFFLINE=1 python -c "from bluevla.models import load_policy; load_policy(backbone='drive').warmup()"

# ---- runtime: the venv, a non-root user, the model volume --------------------------------------------------------
FROM ${BASE_IMAGE} AS runtime
RUN if ! command -v python3 >/dev/null; then \
      apt-get update && apt-get install -y --no-install-recommends python3 && rm -rf /var/lib/apt/lists/*; \
    fi \
    && useradd --create-home --uid 10001 --shell /usr/sbin/nologin bluevla \
    && mkdir -p /models /data && chown bluevla:bluevla /data
COPY --from=build /opt/bluevla /opt/bluevla
COPY deploy /app/deploy
# Settings come from BLUEVLA_* variables (service/settings.py); flags given to `docker run IMAGE --flag` win.
# /models: backbone directories and gate files, mounted read-only. /data: feature recordings (BLUEVLA_RECORD).
# PYTHONPATH: `deploy.ray_serve` imports from any process here (Ray workers, `serve deploy` on a cluster).
ENV PATH=/opt/bluevla/bin:$PATH \
    PYTHONPATH=/app \
    PYTHONUNBUFFERED=1 \
    HF_HUB_OFFLINE=1 \
    BLUEVLA_HOST=0.0.0.0 \
    BLUEVLA_PORT=8000 \
    BLUEVLA_BACKBONE=drive
VOLUME ["/models", "/data"]
USER bluevla
WORKDIR /app
EXPOSE 8000
# Liveness: /healthz answers while the model still loads; /readyz (503 until warmed up) is for load balancers.
HEALTHCHECK --interval=10s --timeout=3s --start-period=30s --retries=3 \
  CMD ["python3", "-c", "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:%s/healthz' % os.environ.get('BLUEVLA_PORT', '8000'), timeout=2)"]
ENTRYPOINT ["bluevla", "serve"]
CMD []
