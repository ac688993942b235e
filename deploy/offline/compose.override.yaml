# compose.yaml without Docker Hub and without network in the image builds. `make compose-test` uses it; by hand:
#   deploy/offline/prepare.sh            # base images from Debian's packages + the wheelhouse; prints two exports
#   docker compose -f compose.yaml -f deploy/offline/compose.override.yaml up --build
# Paths below are relative to the repository root (compose resolves them from the first file's folder).
# What differs from compose.yaml: the base image (Debian bookworm's python3 instead of python:3.11-slim), pip
# installing only from deploy/offline/wheelhouse/, PostgreSQL 15 from Debian's package instead of postgres:15, and
# the router is the project's own (`python -m mindcavs.router`, as `mindcavs run` starts it) instead of
# eclipse/zenoh. Everything else, the services' commands and settings included, is compose.yaml's.

x-offline-build: &offline-build
  build:
    context: .
    dockerfile: Dockerfile
    args:
      BASE_IMAGE: ${OFFLINE_PYTHON_BASE:?set by deploy/offline/prepare.sh}
      PIP_INDEX_OPTIONS: --no-index

services:
  zenoh:
    <<: *offline-build
    image: mindcavs:local
    init: true
    # The router of `mindcavs run`, listening for the containers, on keys-init's config (users, access rules;
    # zenoh-python ignores its REST plugin section). It runs as the image's user, who owns the key volume's files.
    command: ["python", "-m", "mindcavs.router", "--listen", "tls/0.0.0.0:7447", "--config", "/keys/zenoh-router.json5"]
    healthcheck:
      # No REST plugin in zenoh-python (and no wget in the image): healthy once the port accepts connections.
      test: ["CMD", "python", "-c", "import socket; socket.create_connection(('127.0.0.1', 7447), 2)"]

  postgres:
    image: mindcavs-postgres:local
    build:
      context: deploy/offline/postgres
      args:
        BASE_IMAGE: ${OFFLINE_POSTGRES_BASE:?set by deploy/offline/prepare.sh}
    init: true

  keys-init: *offline-build
  cloud-audit: *offline-build
  mec-arbiter: *offline-build
  vehicle-agent-v1: *offline-build
  vehicle-agent-v2: *offline-build
  sim-conductor: *offline-build
  viewer: *offline-build
