# MIND-CAVs under compose: `docker compose up` runs S2 in mind mode and writes ./runs/results.json.
# SCENARIO, MODE, RUNS, SEED (and the rest of .env.example) choose others. docs/compose.md explains it all.
#
# This file follows src/mindcavs/stackspec.py, the stack description the local launcher uses too; the tests in
# tests/unit/deploy/ fail when the two disagree (services, commands, settings) or when a variable here is not a
# setting of its service. Every setting is listed in docs/settings.md.

x-app: &app
  build:
    context: .
    dockerfile: Dockerfile
  image: mindcavs:local
  init: true # tini as PID 1: signals reach the service, zombies are reaped

x-healthcheck: &healthcheck # = stackspec.HEALTHCHECK_TIMING
  interval: 5s
  timeout: 10s
  retries: 12
  start_period: 30s

x-after-router: &after-router
  zenoh:
    condition: service_healthy

x-agent-env: &agent-env
  AGENT_ZENOH_CONNECT: tls/zenoh:7447
  AGENT_ZENOH_MODE: client
  AGENT_ZENOH_TLS_ROOT_CA_FILE: /keys/tls/ca.pem
  AGENT_REGION: local
  AGENT_TRUST_BUNDLE: /keys/trust.json

# The key set of keys-init: every service reads its own key, certificate, Zenoh password and trust.json there.
x-keys: &keys keys:/keys:ro

services:
  # A key set in the `keys` volume on the first `up` (kept on later ones): keys and certificates, Zenoh logins,
  # and the router's config (its users and default-deny access rules). Runs as root only to give each service's
  # files to the user that service runs as (the conductor runs as HOST_UID). docs/security.md.
  # It then stays up, idle, healthy once the key set is complete: `up --exit-code-from sim-conductor` stops the
  # whole stack when any container exits under compose v1 (Debian's docker-compose), a finished one-shot included.
  keys-init:
    <<: *app
    user: "0:0"
    entrypoint: ["sh", "-c", "\"$$@\" && touch /keys/.ready && exec sleep infinity", "keys-init"]
    command: ["mindcavs", "keys", "init", "/keys", "--reuse", "--router-rest", "127.0.0.1:8000",
              "--tls-host", "zenoh", "--router-listen", "tls/0.0.0.0:7447",
              "--owner", "*=1000:1000", "--owner", "sim-conductor=${HOST_UID:-1000}:${HOST_GID:-1000}"]
    volumes:
      - keys:/keys
    healthcheck:
      test: ["CMD", "test", "-f", "/keys/.ready"]
      interval: 1s
      timeout: 5s
      retries: 120

  zenoh:
    image: eclipse/zenoh:1.10.2
    command: ["-c", "/keys/zenoh-router.json5"]
    volumes:
      - *keys
    depends_on:
      keys-init:
        condition: service_healthy
    healthcheck:
      # The router's REST plugin answers on the container's loopback only; busybox wget is in the image.
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:8000/@/*/router"]
      <<: *healthcheck

  postgres:
    image: postgres:15
    environment:
      POSTGRES_USER: mindcavs
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:-mindcavs}
      POSTGRES_DB: mindcavs
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "mindcavs", "-d", "mindcavs"]
      <<: *healthcheck

  cloud-audit:
    <<: *app
    command: ["cloud-audit"]
    restart: on-failure:3
    stop_grace_period: 35s # the writer may take up to 30 s to flush at shutdown
    environment:
      AUDIT_ZENOH_CONNECT: tls/zenoh:7447
      AUDIT_ZENOH_MODE: client
      AUDIT_ZENOH_TLS_ROOT_CA_FILE: /keys/tls/ca.pem
      AUDIT_REGION: local
      AUDIT_DATABASE_URL: postgresql+psycopg://mindcavs:${POSTGRES_PASSWORD:-mindcavs}@postgres:5432/mindcavs
      AUDIT_API_HOST: 0.0.0.0
      AUDIT_API_PORT: "8088"
      AUDIT_API_TOKENS: ${API_TOKENS:-} # no open reads: without a token every route answers 401
      AUDIT_API_OPEN_READS: "false"
      AUDIT_KEY_FILE: /keys/participants/cloud-audit.key.pem
      AUDIT_CERT_FILE: /keys/participants/cloud-audit.cert.json
      AUDIT_TRUST_BUNDLE: /keys/trust.json
      AUDIT_ZENOH_USERNAME: cloud-audit
      AUDIT_ZENOH_PASSWORD_FILE: /keys/participants/cloud-audit.zenoh-password
    volumes:
      - *keys
    ports:
      - "${API_PORT:-8088}:8088"
    depends_on:
      <<: *after-router
      postgres:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "mindcavs", "health", "cloud-audit", "--instance", "main", "--region", "local",
             "--connect", "tls/zenoh:7447", "--zenoh-user", "cloud-audit",
             "--zenoh-password-file", "/keys/participants/cloud-audit.zenoh-password",
             "--tls-root-ca", "/keys/tls/ca.pem"]
      <<: *healthcheck

  mec-arbiter:
    <<: *app
    command: ["mec-arbiter"]
    restart: on-failure:3
    environment:
      ARBITER_ZENOH_CONNECT: tls/zenoh:7447
      ARBITER_ZENOH_MODE: client
      ARBITER_ZENOH_TLS_ROOT_CA_FILE: /keys/tls/ca.pem
      ARBITER_REGION: local
      ARBITER_MEC_ID: mec-1
      ARBITER_STATE_DIR: /var/lib/mindcavs/arbiter
      ARBITER_KEY_FILE: /keys/participants/mec-1.key.pem
      ARBITER_CERT_FILE: /keys/participants/mec-1.cert.json
      ARBITER_TRUST_BUNDLE: /keys/trust.json
      ARBITER_ZENOH_USERNAME: mec-1
      ARBITER_ZENOH_PASSWORD_FILE: /keys/participants/mec-1.zenoh-password
    volumes:
      # The audit chain position lives as long as the audit store does (both are volumes).
      - arbiter-state:/var/lib/mindcavs/arbiter
      - *keys
    depends_on: *after-router
    healthcheck:
      test: ["CMD", "mindcavs", "health", "mec-arbiter", "--instance", "mec-1", "--region", "local",
             "--connect", "tls/zenoh:7447", "--zenoh-user", "mec-1",
             "--zenoh-password-file", "/keys/participants/mec-1.zenoh-password",
             "--tls-root-ca", "/keys/tls/ca.pem"]
      <<: *healthcheck

  # One agent per vehicle, each with its id: S1-S3 have V1 and V2. Other vehicles: docs/compose.md.
  vehicle-agent-v1:
    <<: *app
    command: ["vehicle-agent"]
    environment:
      <<: *agent-env
      AGENT_VEHICLE_ID: V1
      AGENT_KEY_FILE: /keys/participants/V1.key.pem
      AGENT_CERT_FILE: /keys/participants/V1.cert.json
      AGENT_ZENOH_USERNAME: V1
      AGENT_ZENOH_PASSWORD_FILE: /keys/participants/V1.zenoh-password
    volumes:
      - *keys
    depends_on: *after-router
    healthcheck:
      test: ["CMD", "mindcavs", "health", "vehicle-agent", "--instance", "V1", "--region", "local",
             "--connect", "tls/zenoh:7447", "--zenoh-user", "V1",
             "--zenoh-password-file", "/keys/participants/V1.zenoh-password",
             "--tls-root-ca", "/keys/tls/ca.pem"]
      <<: *healthcheck

  vehicle-agent-v2:
    <<: *app
    command: ["vehicle-agent"]
    environment:
      <<: *agent-env
      AGENT_VEHICLE_ID: V2
      AGENT_KEY_FILE: /keys/participants/V2.key.pem
      AGENT_CERT_FILE: /keys/participants/V2.cert.json
      AGENT_ZENOH_USERNAME: V2
      AGENT_ZENOH_PASSWORD_FILE: /keys/participants/V2.zenoh-password
    volumes:
      - *keys
    depends_on: *after-router
    healthcheck:
      test: ["CMD", "mindcavs", "health", "vehicle-agent", "--instance", "V2", "--region", "local",
             "--connect", "tls/zenoh:7447", "--zenoh-user", "V2",
             "--zenoh-password-file", "/keys/participants/V2.zenoh-password",
             "--tls-root-ca", "/keys/tls/ca.pem"]
      <<: *healthcheck

  # Runs the experiment, writes RESULTS_DIR (./runs) and exits; the other services stay up for the audit API.
  sim-conductor:
    <<: *app
    command: ["sim-conductor"]
    user: "${HOST_UID:-1000}:${HOST_GID:-1000}"
    environment:
      CONDUCTOR_ZENOH_CONNECT: tls/zenoh:7447
      CONDUCTOR_ZENOH_MODE: client
      CONDUCTOR_ZENOH_TLS_ROOT_CA_FILE: /keys/tls/ca.pem
      CONDUCTOR_REGION: local
      CONDUCTOR_SCENARIO: ${SCENARIO:-S2}
      CONDUCTOR_MODE: ${MODE:-mind}
      CONDUCTOR_RUNS: ${RUNS:-1}
      CONDUCTOR_SEED: ${SEED:-0}
      CONDUCTOR_OUT_DIR: /runs
      CONDUCTOR_RESUME: ${RESUME:-false}
      CONDUCTOR_KEY_FILE: /keys/participants/sim-conductor.key.pem
      CONDUCTOR_CERT_FILE: /keys/participants/sim-conductor.cert.json
      CONDUCTOR_TRUST_BUNDLE: /keys/trust.json
      CONDUCTOR_ZENOH_USERNAME: sim-conductor
      CONDUCTOR_ZENOH_PASSWORD_FILE: /keys/participants/sim-conductor.zenoh-password
    volumes:
      - ${RESULTS_DIR:-./runs}:/runs
      - *keys
    depends_on:
      cloud-audit:
        condition: service_healthy
      mec-arbiter:
        condition: service_healthy
      vehicle-agent-v1:
        condition: service_healthy
      vehicle-agent-v2:
        condition: service_healthy

  # `docker compose --profile viewer up`: Rerun's web viewer at http://localhost:9090 (gRPC proxy on 9876).
  viewer:
    <<: *app
    profiles: ["viewer"]
    command: ["rerun", "--serve-web", "--bind", "0.0.0.0", "--port", "9876", "--web-viewer-port", "9090"]
    ports:
      - "${VIEWER_PORT:-9090}:9090"
      - "${VIEWER_GRPC_PORT:-9876}:9876"

volumes:
  pgdata:
  arbiter-state:
  keys: # keys-init's key set; `docker volume rm <project>_keys` (or keys-init --force) rotates it
