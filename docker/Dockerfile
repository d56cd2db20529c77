# syntax=docker/dockerfile:1
# The SLPRNet pose service (default target `runtime`) and the simulated UR5 demo, a client of it (`demo`).
# Build from the repository root (the context is the whole tree, trimmed by .dockerignore):
#
#   docker build -f docker/Dockerfile -t slprnet:0.1.0 .
#   docker build -f docker/Dockerfile --target demo -t slprnet-demo:0.1.0 .
#
# The serving image holds the project with its base dependencies only (the serving runtime: onnxruntime,
# Open3D, FastAPI, gRPC; never torch) and the shipped model model_export/artifacts/slprnet.onnx. Without
# that model the build stops at once with a message; --build-arg REQUIRE_MODEL=0 builds a model-less image
# that serves only a model mounted at $SLPRNET_MODEL_PATH. Details: docker/README.md.

ARG BASE_IMAGE=python:3.11-slim

# ---- model: the shipped model; first, so that a missing one fails the build within seconds ------------
FROM ${BASE_IMAGE} AS model
ARG REQUIRE_MODEL=1
COPY model_export/ /tmp/model_export/
RUN set -eu; \
    src=/tmp/model_export/artifacts; \
    mkdir -p /opt/slprnet/model; \
    if [ -s "$src/slprnet.onnx" ]; then \
        for f in slprnet.onnx slprnet.onnx.data slprnet_rotation.onnx slprnet_segment.onnx slprnet_calibration.json slprnet.card.json; do \
            if [ -e "$src/$f" ]; then cp "$src/$f" /opt/slprnet/model/; fi; \
        done; \
    elif [ "$REQUIRE_MODEL" = "1" ]; then \
        echo "error: no shipped model at model_export/artifacts/slprnet.onnx: export one first" \
             "(slprnet export ...), or build with --build-arg REQUIRE_MODEL=0 for an image that" \
             "serves only a model mounted at SLPRNET_MODEL_PATH" >&2; \
        exit 1; \
    else \
        echo "warning: REQUIRE_MODEL=0: no model in the image; mount one and set SLPRNET_MODEL_PATH" >&2; \
    fi; \
    rm -rf /tmp/model_export

# ---- builder: /opt/venv with the base dependencies, then the project without extras -----------------------
FROM ${BASE_IMAGE} AS builder
SHELL ["/bin/bash", "-o", "pipefail", "-c"]
# pip trusts this bundle: the base image's own, or the host's when the build mounts it over /etc/ssl/certs
# (a TLS-inspecting proxy; see docker/README.md).
ARG PIP_CERT=/etc/ssl/certs/ca-certificates.crt
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /src
# `python3 -m venv` works on python:3.11-slim and on Debian's python3 + python3-venv alike; the final
# stages start from the same base, so the venv's interpreter link stays valid.
RUN python3 -m venv /opt/venv
# The dependency layer depends on pyproject.toml only, so code changes do not reinstall Open3D and friends.
COPY pyproject.toml docker/requirements.py ./
RUN python3 requirements.py pyproject.toml > requirements.txt \
    && /opt/venv/bin/pip install -r requirements.txt
COPY README.md ./
COPY slprnet/ slprnet/
COPY service/ service/
COPY model_export/ model_export/
# The model enters the image through the `model` stage, not inside the wheel (no second copy).
RUN rm -rf model_export/artifacts \
    && /opt/venv/bin/pip install --no-deps . \
    && /opt/venv/bin/pip check \
    && if /opt/venv/bin/pip show torch > /dev/null 2>&1; then \
        echo "error: torch is in the serving environment" >&2; exit 1; fi

# ---- demo-builder: the serving environment plus the simulation extra and the client SDK ------------------
FROM builder AS demo-builder
ARG DEMO_EXTRAS=sim
COPY clients/ clients/
RUN python3 requirements.py pyproject.toml "$DEMO_EXTRAS" > requirements-demo.txt \
    && /opt/venv/bin/pip install -r requirements-demo.txt \
    && /opt/venv/bin/pip install --no-deps ./clients \
    && /opt/venv/bin/pip check \
    && if /opt/venv/bin/pip show torch > /dev/null 2>&1; then \
        echo "error: torch is in the demo environment" >&2; exit 1; fi

# ---- base-runtime: what the service and the demo images share ---------------------------------------------
FROM ${BASE_IMAGE} AS base-runtime
SHELL ["/bin/bash", "-o", "pipefail", "-c"]
# open3d-cpu links libusb-1.0 and, for its renderer even when nothing is drawn, libGL / libEGL (ldd of
# libOpen3D.so). Debian's libgl1 and libegl1 depend on Mesa's drivers and LLVM (~330 MB) that a headless
# server never loads, so only glvnd's three dispatch libraries are unpacked from those packages
# (dpkg-deb -x): they resolve the symbols at load time, and no GL context is ever created. Versions follow
# the base image's Debian release.
WORKDIR /tmp/gl
# hadolint ignore=DL3008
RUN apt-get update \
    && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends \
        libusb-1.0-0 libglvnd0 libx11-6 \
    && apt-get download libgl1 libglx0 libegl1 \
    && for deb in ./*.deb; do dpkg-deb -x "$deb" root; done \
    && cp -a root/usr/lib/*/libGL.so.1* root/usr/lib/*/libGLX.so.0* root/usr/lib/*/libEGL.so.1* /usr/local/lib/ \
    && ldconfig \
    && apt-get clean \
    && rm -rf /tmp/gl /var/lib/apt/lists/* /var/cache/apt/*.bin \
    && groupadd --system --gid 10001 slprnet \
    && useradd --system --uid 10001 --gid slprnet --create-home --home-dir /home/slprnet \
        --shell /usr/sbin/nologin slprnet
# Bytecode is compiled at install time; at run time nothing needs to write (read-only root filesystems).
ENV PATH=/opt/venv/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin \
    PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1
COPY docker/healthcheck.py /opt/slprnet/healthcheck.py
WORKDIR /home/slprnet

# ---- demo: the simulated UR5 bin-picking demo, as a client of a running service -------------------------
FROM base-runtime AS demo
ARG VERSION=0.1.0
ARG REVISION=unknown
ARG CREATED=unknown
LABEL org.opencontainers.image.title="slprnet-demo" \
      org.opencontainers.image.description="Simulated UR5e bin-picking demo, a client of the SLPRNet pose service" \
      org.opencontainers.image.version="${VERSION}" \
      org.opencontainers.image.revision="${REVISION}" \
      org.opencontainers.image.created="${CREATED}" \
      org.opencontainers.image.licenses="Apache-2.0"
COPY --from=demo-builder /opt/venv /opt/venv
RUN install -d -o slprnet -g slprnet /out
USER 10001:10001
CMD ["slprnet", "demo", "--server", "http://slprnet:8000", "--out", "/out"]

# ---- runtime: the pose service (default target) -----------------------------------------------------------
FROM base-runtime AS runtime
ARG BASE_IMAGE
ARG VERSION=0.1.0
ARG REVISION=unknown
ARG CREATED=unknown
LABEL org.opencontainers.image.title="slprnet" \
      org.opencontainers.image.description="SLPRNet 6D pose estimation for bin picking: HTTP :8000 and gRPC :50051" \
      org.opencontainers.image.version="${VERSION}" \
      org.opencontainers.image.revision="${REVISION}" \
      org.opencontainers.image.created="${CREATED}" \
      org.opencontainers.image.licenses="Apache-2.0" \
      org.opencontainers.image.base.name="${BASE_IMAGE}"
COPY --from=builder /opt/venv /opt/venv
COPY --from=model /opt/slprnet/model /opt/slprnet/model
# Override with a mounted model: -v DIR:/models:ro -e SLPRNET_MODEL_PATH=/models/NAME.onnx
ENV SLPRNET_MODEL_PATH=/opt/slprnet/model/slprnet.onnx
USER 10001:10001
EXPOSE 8000 50051
STOPSIGNAL SIGTERM
HEALTHCHECK --interval=15s --timeout=5s --start-period=120s --retries=3 \
    CMD ["python", "/opt/slprnet/healthcheck.py", "/healthz"]
CMD ["slprnet", "serve"]
