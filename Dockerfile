# thermodepth for CPU machines: Debian bookworm (Python 3.11), CPU-only torch, non-root user.
#   docker build -t thermodepth .                 public build (CPU torch from PyTorch's index)
#   docker run --rm thermodepth                   runs `dvc repro` on the embedded synthetic default
#   docker run --rm thermodepth make test         runs the test suite
# docker/smoke.sh builds the same file with podman on machines with wheels on disk and a
# TLS-intercepting proxy (local base image, mounted wheel dir and CA bundle); see docs/docker.md.
ARG BASE_IMAGE=debian:bookworm-slim
FROM ${BASE_IMAGE}

# Where pip finds the CPU torch wheel (torch==2.13.0+cpu in requirements.lock): PyTorch's CPU
# index, and/or a wheel directory mounted at build time. Empty disables either.
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
ARG EXTRA_FIND_LINKS=
# CA bundle file for pip (mounted at build time) behind a TLS-intercepting proxy; empty = certifi.
ARG PIP_CA_BUNDLE=

SHELL ["/bin/bash", "-o", "pipefail", "-c"]

# Debian's python3 is 3.11 (pyproject: >=3.11,<3.12). git: dvc needs the workspace to be a git
# repository. make: `make test` / `make repro`. Versions pinned to bookworm's (apt-cache policy).
RUN apt-get update \
    && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends \
        python3=3.11.2-1+b1 \
        python3-venv=3.11.2-1+b1 \
        git=1:2.39.5-0+deb12u3 \
        make=4.3-4.1 \
    && rm -rf /var/lib/apt/lists/* \
    && useradd --create-home --uid 1000 --shell /bin/bash thermo

ENV PATH=/app/.venv/bin:$PATH \
    MLFLOW_DISABLE_TELEMETRY=true \
    DVC_NO_ANALYTICS=1 \
    DO_NOT_TRACK=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_NO_CACHE_DIR=1

WORKDIR /app

# Dependencies first (own layer, rebuilt only when the lock changes). The venv is where the
# Makefile expects it (.venv), so `make test` finds its bootstrap stamp and installs nothing.
COPY requirements.lock ./
RUN opts=(--no-cache-dir); \
    if [[ -n "${TORCH_INDEX}" ]]; then opts+=(--extra-index-url "${TORCH_INDEX}"); fi; \
    if [[ -n "${EXTRA_FIND_LINKS}" ]]; then opts+=(--find-links "${EXTRA_FIND_LINKS}"); fi; \
    if [[ -n "${PIP_CA_BUNDLE}" ]]; then opts+=(--cert "${PIP_CA_BUNDLE}"); fi; \
    python3 -m venv /app/.venv \
    && /app/.venv/bin/pip install "${opts[@]}" pip==26.3 setuptools==84.2.1 \
    && /app/.venv/bin/pip install "${opts[@]}" -r requirements.lock \
    && /app/.venv/bin/python -c "import torch; assert not torch.cuda.is_available()"

# The project itself (.dockerignore keeps out .git, .venv, data, DVC cache, MLflow store).
COPY --chown=thermo:thermo . /app/
RUN /app/.venv/bin/pip install --no-cache-dir --no-deps --no-build-isolation -e /app \
    && touch /app/.venv/.installed \
    && chown -R thermo:thermo /app/src \
    && chown thermo:thermo /app

USER thermo
# A one-commit repository of the copied tree, so dvc (which requires git) works in the image.
RUN git init -q -b main \
    && git add -A \
    && git -c user.name=thermodepth -c user.email=thermodepth@localhost commit -q -m "image build"

CMD ["dvc", "repro"]
