#!/usr/bin/env bash
# Builds a Debian bookworm base image from Debian's packages (debootstrap + docker import), for machines without
# Docker Hub. `base-image.sh python|postgres` prints the image tag. The tag carries a hash of this script and the
# package list, so an image that exists is reused and only a change to either builds a new one.
set -euo pipefail
SUITE=bookworm
COMMON=(ca-certificates)
case "${1:-}" in
  # python3-venv brings ensurepip (the image builds its own venv); libgomp1 is what torch's CPU wheel links to.
  python) PACKAGES=("${COMMON[@]}" python3 python3-venv libgomp1) ;;
  postgres) PACKAGES=("${COMMON[@]}" postgresql-15) ;;
  *) echo "usage: $0 python|postgres" >&2; exit 2 ;;
esac
NAME=$1
HASH=$( (cat "$0"; echo "$NAME $SUITE ${PACKAGES[*]}") | sha256sum | cut -c1-12)
TAG="mindcavs-base-$NAME:$SUITE-$HASH"

if docker image inspect "$TAG" >/dev/null 2>&1; then
  echo "$TAG"
  exit 0
fi

# The Debian mirror this machine's apt uses (deb822 .sources or one-line sources.list), read at run time.
mirror() {
  local uri
  uri=$(cat /etc/apt/sources.list.d/*.sources 2>/dev/null | awk '
      /^URIs:/ {u=$2} /^Suites:/ {for (i=2;i<=NF;i++) if ($i=="'$SUITE'" && u!="") {print u; exit}}')
  [[ -n $uri ]] || uri=$(cat /etc/apt/sources.list /etc/apt/sources.list.d/*.list 2>/dev/null | awk '
      $1=="deb" && $0 ~ / '$SUITE' / {for (i=2;i<=NF;i++) if ($i ~ /^(http|https|file):/) {print $i; exit}}')
  [[ -n $uri ]] || { echo "base-image.sh: no '$SUITE' mirror in /etc/apt/sources.list*" >&2; exit 1; }
  echo "$uri"
}

command -v debootstrap >/dev/null || { echo "base-image.sh: debootstrap is not installed" >&2; exit 1; }
ROOTFS=$(mktemp -d /tmp/mindcavs-rootfs.XXXXXX)
trap 'rm -rf "$ROOTFS"' EXIT
include=$(IFS=,; echo "${PACKAGES[*]}")
echo "base-image.sh: debootstrap $SUITE with $include" >&2
debootstrap --variant=minbase --include="$include" "$SUITE" "$ROOTFS" "$(mirror)" >"$ROOTFS.log" 2>&1 \
  || { tail -20 "$ROOTFS.log" >&2; exit 1; }
rm -f "$ROOTFS.log"
# Nothing of the build host stays in the image: apt lists and the package cache go.
rm -rf "$ROOTFS"/var/lib/apt/lists/* "$ROOTFS"/var/cache/apt/archives/*.deb
tar -C "$ROOTFS" -c . | docker import \
  -c 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin LANG=C.UTF-8' \
  -c 'CMD ["/bin/bash"]' - "$TAG" >/dev/null
echo "$TAG"
