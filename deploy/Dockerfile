# syntax=docker/dockerfile:1
#
# The coaegis image: every coaegis service (optimiser, learner, rollout worker, monitor, certs)
# on a slim Python base. The router uses the official eclipse/zenoh image (docker-compose.yml).
#
#   docker build -f deploy/Dockerfile -t coaegis .          # CPU PyTorch (default)
#   docker build -f deploy/Dockerfile -t coaegis:cuda \
#       --build-arg TORCH_INDEX_URL=https://download.pytorch.org/whl/cu128 .   # a CUDA build
#
# Build arguments:
#   PYTHON_VERSION   Python of the base image (default 3.11; the project needs >= 3.10)
#   TORCH_VERSION    PyTorch version (default 2.13.0, as the Makefile pins)
#   TORCH_INDEX_URL  where PyTorch comes from: the CPU index by default; a CUDA index
#                    (.../whl/cu126, .../whl/cu128, ...) for a GPU learner. A CUDA image also
#                    needs the NVIDIA container toolkit on the host and a GPU reservation on the
#                    learner service (docs/deploy.md).
#
# Two stages: the first builds a virtual environment (with whatever a source build might need),
# the second copies only that environment onto a fresh slim base: no compiler, no pip cache,
# no pip. The services run as the unprivileged user `coaegis` (uid 10001).

ARG PYTHON_VERSION=3.11

FROM python:${PYTHON_VERSION}-slim-bookworm AS build
ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
# Build tools only in this stage, for any dependency without a wheel on this platform.
RUN apt-get update \
 && apt-get install -y --no-install-recommends build-essential \
 && rm -rf /var/lib/apt/lists/*
RUN python -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
# PyTorch first, from its own index, so the project's `torch>=2.1` is already satisfied and no
# multi-GB default (CUDA) wheel is pulled from PyPI.
RUN pip install --index-url "${TORCH_INDEX_URL}" "torch==${TORCH_VERSION}"
COPY pyproject.toml README.md /src/
COPY common /src/common
COPY services /src/services
COPY src /src/src
# The glider's numba kernels are compiled here into their on-disk cache, so that no container
# compiles them at start; numba only uses a cache directory its user can write to, so the
# cache lives outside the (root-owned) environment and is handed to the service user below.
ENV NUMBA_CACHE_DIR=/opt/numba-cache
RUN pip install /src \
 && python -m coaegis.common.cases.glider.warmup \
 && pip uninstall -y pip setuptools wheel \
 && find /opt/venv -name '*.pyc' -delete

FROM python:${PYTHON_VERSION}-slim-bookworm
LABEL org.opencontainers.image.title="coaegis" \
      org.opencontainers.image.description="co-design RL services (optimiser, learner, rollout worker, monitor) over Eclipse Zenoh"
COPY --from=build /opt/venv /opt/venv
# The mount points of the compose file's volumes exist and belong to the service user, so that
# fresh named volumes are created writable by it.
RUN groupadd --system --gid 10001 coaegis \
 && useradd --system --uid 10001 --gid coaegis --home-dir /home/coaegis --create-home --shell /usr/sbin/nologin coaegis \
 && install -d -o coaegis -g coaegis -m 0755 /data \
 && install -d -o coaegis -g coaegis -m 0700 /certs
COPY --from=build --chown=10001:10001 /opt/numba-cache /opt/numba-cache
ENV PATH=/opt/venv/bin:$PATH \
    NUMBA_CACHE_DIR=/opt/numba-cache \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    OMP_NUM_THREADS=1
USER coaegis
WORKDIR /home/coaegis
# The dashboard's port (coaegis monitor); the services themselves only dial out to the router.
EXPOSE 8080
CMD ["coaegis", "--help"]
