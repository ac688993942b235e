# One image for every MIND-CAVs service; compose picks the service by its command
# (cloud-audit, mec-arbiter, vehicle-agent, sim-conductor, rerun-bridge, mindcavs, rerun). Build: docker compose build.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_ROOT_USER_ACTION=ignore \
    MPLCONFIGDIR=/tmp/matplotlib \
    PYGAME_HIDE_SUPPORT_PROMPT=1
# constraints.txt pins torch==2.13.0+cpu: that CPU-only build is on PyTorch's own index, not on PyPI.
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu

RUN useradd --create-home --uid 1000 --user-group mindcavs \
    && install -d -o mindcavs -g mindcavs /runs /var/lib/mindcavs/arbiter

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
RUN mkdir -p src proto/src services/sim-conductor/src services/vehicle-agent/src services/mec-arbiter/src \
        services/cloud-audit/src services/rerun-bridge/src \
    && pip install --extra-index-url "$TORCH_INDEX_URL" -c constraints.txt \
        ./proto ./services/sim-conductor ./services/vehicle-agent ./services/mec-arbiter ./services/cloud-audit \
        ./services/rerun-bridge .

# 2. The packages' code (fast: no dependency is resolved again).
COPY proto/ proto/
COPY services/ services/
COPY src/ src/
RUN pip install --no-deps --force-reinstall \
        ./proto ./services/sim-conductor ./services/vehicle-agent ./services/mec-arbiter ./services/cloud-audit \
        ./services/rerun-bridge . \
    && rm -rf /opt/mindcavs/*

USER mindcavs
WORKDIR /home/mindcavs
CMD ["mindcavs", "--help"]
