# compose.regions.yaml without Docker Hub, as compose.override.yaml is for compose.yaml. `make compose-test` uses it;
# by hand (after deploy/offline/prepare.sh, see compose.override.yaml):
#   docker-compose -p mindcavs-regions -f compose.yaml -f deploy/offline/compose.override.yaml \
#     -f compose.regions.yaml -f deploy/offline/compose.regions.override.yaml up --build
# What differs from compose.regions.yaml: the region's router is the project's own (`python -m mindcavs.router`,
# as `mindcavs run --region-routers` starts it) instead of eclipse/zenoh, and the app services build offline.

x-offline-build: &offline-build
  build:
    context: .
    dockerfile: Dockerfile
    args:
      BASE_IMAGE: ${OFFLINE_PYTHON_BASE:?set by deploy/offline/prepare.sh}
      PIP_INDEX_OPTIONS: --no-index

services:
  zenoh-r2:
    <<: *offline-build
    image: mindcavs:local
    init: true
    # keys-init's zenoh-router-r2.json5 (its clients' logins, its TLS certificate, its own login to the road's
    # router), linked to the road's router over TLS.
    command: ["python", "-m", "mindcavs.router", "--listen", "tls/0.0.0.0:7447", "--connect", "tls/zenoh:7447",
              "--config", "/keys/zenoh-router-r2.json5"]
    healthcheck:
      test: ["CMD", "python", "-c", "import socket; socket.create_connection(('127.0.0.1', 7447), 2)"]

  mec-arbiter-r2: *offline-build
  vehicle-agent-v3: *offline-build
  vehicle-agent-v4: *offline-build
  vehicle-agent-v5: *offline-build
  vehicle-agent-v6: *offline-build
