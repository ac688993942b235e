#!/usr/bin/env bash
# Container engine for the offline compose test: `engine.sh start` installs Debian's docker.io and starts dockerd
# when no engine answers; `engine.sh stop` stops it again, but only if `start` started it (STATE_DIR remembers);
# `engine.sh can-start` says whether `start` can work here.
set -euo pipefail
STATE_DIR=${ENGINE_STATE_DIR:-/run/mindcavs-engine}
PACKAGES=(docker.io iptables debootstrap docker-compose)

engine_answers() { docker info >/dev/null 2>&1; }

install_packages() {
  local missing=()
  for pkg in "${PACKAGES[@]}"; do
    dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || missing+=("$pkg")
  done
  ((${#missing[@]} == 0)) && return 0
  [[ $(id -u) == 0 ]] || { echo "engine.sh: need root to install ${missing[*]}" >&2; exit 1; }
  echo "engine.sh: installing ${missing[*]}" >&2
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
}

start() {
  install_packages
  if engine_answers; then
    echo "engine.sh: an engine already answers; using it and leaving it running" >&2
    return 0
  fi
  [[ $(id -u) == 0 ]] || { echo "engine.sh: need root to start dockerd" >&2; exit 1; }
  mkdir -p "$STATE_DIR"
  # Our own pidfile: a stale /var/run/docker.pid from another daemon must not be mistaken for ours.
  setsid dockerd --pidfile "$STATE_DIR/dockerd.pid" >"$STATE_DIR/dockerd.log" 2>&1 < /dev/null &
  for _ in $(seq 1 60); do
    if engine_answers; then
      touch "$STATE_DIR/started-by-us"
      echo "engine.sh: dockerd started (log: $STATE_DIR/dockerd.log)" >&2
      return 0
    fi
    sleep 0.5
  done
  echo "engine.sh: dockerd did not answer within 30 s; its log:" >&2
  tail -20 "$STATE_DIR/dockerd.log" >&2
  exit 1
}

stop() {
  [[ -f $STATE_DIR/started-by-us ]] || return 0
  local pid
  pid=$(cat "$STATE_DIR/dockerd.pid" 2>/dev/null || true)
  if [[ -n $pid ]] && kill -0 "$pid" 2>/dev/null; then
    kill -TERM "$pid"
    # dockerd stops its containers (10 s grace each, in parallel) and its own containerd before it exits.
    for _ in $(seq 1 60); do kill -0 "$pid" 2>/dev/null || break; sleep 0.5; done
    kill -0 "$pid" 2>/dev/null && { echo "engine.sh: dockerd $pid still running after 30 s" >&2; exit 1; }
  fi
  # The default bridge outlives the daemon; it is the daemon's, so it goes with it.
  ip link show docker0 >/dev/null 2>&1 && ip link delete docker0 || true
  rm -f "$STATE_DIR/started-by-us"
  echo "engine.sh: dockerd stopped" >&2
}

# Exit 0 when an engine answers or `start` could install and start one (root, with apt or dockerd).
can_start() {
  engine_answers && return 0
  [[ $(id -u) == 0 ]] && { command -v dockerd >/dev/null || command -v apt-get >/dev/null; }
}

case "${1:-}" in
  start) start ;;
  can-start) can_start ;;
  stop) stop ;;
  *) echo "usage: $0 start|stop|can-start" >&2; exit 2 ;;
esac
