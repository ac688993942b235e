# One image for every MIND-CAVs service; compose picks the service by its command
# (cloud-audit, mec-arbiter, vehicle-agent, sim-conductor, rerun-bridge, mindcavs, rerun). Build: docker compose build.
# BASE_IMAGE is any Debian-like image with Python 3.11 and its venv module; without Docker Hub,
# deploy/offline builds one from Debian's packages and installs from a wheelhouse (docs/compose.md).
ARG BASE_IMAGE=python:3.11-slim

# ---- build: a virtualenv with every package, made in a stage of its own so the wheelhouse stays out of the image
FROM ${BASE_IMAGE} AS build
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_ROOT_USER_ACTION=ignore
# constraints.txt pins torch==2.13.0+cpu: that CPU-only build is on PyTorch's own index, not on PyPI.
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
# Where pip looks besides deploy/offline/wheelhouse/; the offline build sets "--no-index" (wheelhouse only).
ARG PIP_INDEX_OPTIONS="--extra-index-url ${TORCH_INDEX_URL}"
RUN python3 -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
WORKDIR /opt/mindcavs

# 1. Third-party dependencies, exactly as pinned in the lock. Only the lock and the pyprojects are copied, with
#    empty source folders, so this layer is rebuilt when dependencies change, not when code does.
COPY constraints.txt pyproject.toml ./
COPY proto/pyproject.toml proto/
COPY services/sim-conductor/pyproject.toml services/sim-conductor/
COPY services/vehicle-agent/pyproject.toml services/vehicle-agent/
COPY services/mec-arbiter/pyproject.toml services/mec-arbiter/
COPY services/cloud-audit/pyproject.toml services/cloud-audit/
COPY services/rerun-bridge/pyproject.toml services/rerun-bridge/
COPY deploy/offline/wheelhouse/ /wheelhouse/
RUN mkdir -p src proto/src services/sim-conductor/src services/vehicle-agent/src services/mec-arbiter/src \
        services/cloud-audit/src services/rerun-bridge/src \
    && pip install $PIP_INDEX_OPTIONS --find-links /wheelhouse -c constraints.txt \
        ./proto ./services/sim-conductor ./services/vehicle-agent ./services/mec-arbiter ./services/cloud-audit \
        ./services/rerun-bridge .

# 2. The packages' code (fast: no dependency is resolved again).
COPY proto/ proto/
COPY services/ services/
COPY src/ src/
RUN pip install $PIP_INDEX_OPTIONS --find-links /wheelhouse --no-deps --force-reinstall \
        ./proto ./services/sim-conductor ./services/vehicle-agent ./services/mec-arbiter ./services/cloud-audit \
        ./services/rerun-bridge .

# ---- runtime: the base image, a user and the virtualenv
FROM ${BASE_IMAGE}
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    MPLCONFIGDIR=/tmp/matplotlib \
    PYGAME_HIDE_SUPPORT_PROMPT=1 \
    NUMBA_CACHE_DIR=/var/cache/mindcavs/numba \
    PATH=/opt/venv/bin:$PATH

RUN useradd --create-home --uid 1000 --user-group mindcavs \
    && install -d -o mindcavs -g mindcavs /runs /var/lib/mindcavs/arbiter
COPY --from=build /opt/venv /opt/venv
# The arbiter's compiled kernel, compiled once here into a cache outside site-packages (which may be read-only);
# a machine with another CPU recompiles into the same writable directory at the arbiter's start.
RUN python3 -c "import mec_arbiter.domain.kernels as k; k.warm_up()" \
    && chown -R mindcavs:mindcavs /var/cache/mindcavs

USER mindcavs
WORKDIR /home/mindcavs
CMD ["mindcavs", "--help"]
