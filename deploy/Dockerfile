# syntax=docker/dockerfile:1.7
# Multi-stage build of the strm service. Build from the repository root:
#   docker build -f deploy/Dockerfile --target serve -t strm:latest .
#   docker build -f deploy/Dockerfile --target train -t strm-train:latest .   # adds torch, for training jobs
# The serving image carries no torch (the base dependencies never pull it; the build checks),
# runs as an unprivileged user and reports its health from /healthz.
ARG PYTHON_VERSION=3.11

# ---------------------------------------------------------------- build: a virtualenv with the base package
FROM python:${PYTHON_VERSION}-slim AS build
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /src
RUN python -m venv /opt/strm
COPY pyproject.toml README.md ./
COPY strm strm
COPY model_registry model_registry
COPY service service
COPY protos protos
RUN /opt/strm/bin/pip install . \
 && cd / && STRM_PROTOS_DIR=/src/protos /opt/strm/bin/python -m service.protos \
 && ! /opt/strm/bin/python -c "import torch" 2>/dev/null

# ---------------------------------------------------------------- serve: the runtime image
FROM python:${PYTHON_VERSION}-slim AS serve
RUN groupadd --system --gid 10001 strm \
 && useradd --system --uid 10001 --gid strm --home-dir /var/lib/strm --create-home strm \
 && mkdir -p /var/lib/strm/registry && chown -R strm:strm /var/lib/strm
COPY --from=build /opt/strm /opt/strm
COPY protos /opt/strm/protos
ENV PATH=/opt/strm/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    STRM_PROTOS_DIR=/opt/strm/protos \
    STRM_REGISTRY_ROOT=/var/lib/strm/registry \
    STRM_REST_PORT=8080 \
    STRM_GRPC_PORT=50051
WORKDIR /var/lib/strm
USER 10001:10001
EXPOSE 8080 50051
VOLUME ["/var/lib/strm/registry"]
HEALTHCHECK --interval=10s --timeout=3s --start-period=30s --retries=3 \
  CMD ["python", "-c", "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:%s/healthz' % os.environ.get('STRM_REST_PORT', '8080'), timeout=2)"]
STOPSIGNAL SIGTERM
ENTRYPOINT ["strm"]
CMD ["serve"]

# ---------------------------------------------------------------- train: serve + torch (the [train] extra's pin)
FROM serve AS train
USER root
RUN /opt/strm/bin/pip install --no-cache-dir "torch==2.13.0" --index-url https://download.pytorch.org/whl/cpu
USER 10001:10001
CMD ["train", "--help"]
