# syntax=docker/dockerfile:1.7
# Multi-stage build of the strm service. Build from the repository root:
#   docker build -f deploy/Dockerfile --target serve -t strm:latest .
#   docker build -f deploy/Dockerfile --target train -t strm-train:latest .   # adds torch, for training jobs
#   docker build -f deploy/Dockerfile --target tune -t strm-tune:latest .     # adds Ray Tune, for `strm tune` nodes
# The serving image carries no torch, matplotlib, rasterio or h5py (the base dependencies never pull
# them: they are the [data] and [train] extras; the build checks),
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
COPY strm_cli strm_cli
COPY clients/python clients/python
COPY protos protos
# ./protos (strm-protos) generates the wire contract's Python code while it builds: grpcio-tools is a
# build requirement there and never lands in the virtualenv (checked, like torch).
RUN /opt/strm/bin/pip install ./protos ./clients/python . \
 && cd / && /opt/strm/bin/python -c "import strm_protos.localizer_pb2_grpc, strm_protos.model_registry_pb2_grpc" \
 && ! /opt/strm/bin/python -c "import torch" 2>/dev/null \
 && ! /opt/strm/bin/python -c "import matplotlib" 2>/dev/null \
 && ! /opt/strm/bin/python -c "import rasterio" 2>/dev/null \
 && ! /opt/strm/bin/python -c "import h5py" 2>/dev/null \
 && /opt/strm/bin/strm --help >/dev/null \
 && ! /opt/strm/bin/python -c "import grpc_tools" 2>/dev/null

# ---------------------------------------------------------------- serve: the runtime image
FROM python:${PYTHON_VERSION}-slim AS serve
RUN groupadd --system --gid 10001 strm \
 && useradd --system --uid 10001 --gid strm --home-dir /var/lib/strm --create-home strm \
 && mkdir -p /var/lib/strm/registry && chown -R strm:strm /var/lib/strm
COPY --from=build /opt/strm /opt/strm
ENV PATH=/opt/strm/bin:$PATH \
    PYTHONUNBUFFERED=1 \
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

# ---------------------------------------------------------------- train: serve + the [train] extra (data + torch)
FROM serve AS train
USER root
COPY --from=build /src /tmp/strm-src
RUN /opt/strm/bin/pip install --no-cache-dir "/tmp/strm-src[data]" \
 && /opt/strm/bin/pip install --no-cache-dir "torch==2.13.0" --index-url https://download.pytorch.org/whl/cpu \
 && rm -rf /tmp/strm-src
USER 10001:10001
CMD ["train", "--help"]

# ---------------------------------------------------------------- tune: train + the [tune] extra (Ray Tune, Optuna)
# The image of every node of a `strm tune` Ray cluster (deploy/ray/). The pins are pyproject.toml's [tune]
# extra (tests/deploy/test_deploy_manifests.py holds them equal); torch stays the CPU wheel installed above.
FROM train AS tune
USER root
RUN /opt/strm/bin/pip install --no-cache-dir "ray[tune]==2.61.0" "optuna==4.6.0" "pyyaml>=6,<7" \
 && /opt/strm/bin/strm tune --help >/dev/null
USER 10001:10001
CMD ["tune", "--help"]
