#!/usr/bin/env bash
# What the compose test needs on a bare machine of this kind, each step skipped when already done:
#   1. a Docker engine (Debian's docker.io; dockerd without bridge or iptables: containers use host networking),
#   2. a local base image, since no image registry is reachable: debootstrap a minimal bookworm with
#      python3 and python3-venv and `docker import` it as moddec-base:bookworm,
#   3. the wheelhouse docker/wheels/ (every Python dependency as a wheel, torch's CPU build included),
#      so that the image builds offline.
# `prepare.sh --stop-engine` stops a dockerd this script started.
set -euo pipefail
cd "$(dirname "$0")/../.."
PIDFILE=/tmp/moddec-dockerd.pid
PYTHON=${PYTHON:-.venv/bin/python}
# The Debian mirror for debootstrap: DEBIAN_MIRROR, else the first Debian archive in this machine's apt
# sources (deb822 .sources files or one-line .list files); none is hard-coded here.
debian_mirror() {
  if [ -n "${DEBIAN_MIRROR:-}" ]; then echo "$DEBIAN_MIRROR"; return 0; fi
  local f
  for f in /etc/apt/sources.list.d/*.sources; do
    if [ -f "$f" ]; then awk '/^URIs:/ {for (i = 2; i <= NF; i++) if ($i !~ /security/) print $i}' "$f"; fi
  done
  for f in /etc/apt/sources.list /etc/apt/sources.list.d/*.list; do
    if [ -f "$f" ]; then awk '$1 == "deb" {for (i = 2; i <= NF; i++) if ($i ~ /^(https?|file):/ && $i !~ /security/) {print $i; next}}' "$f"; fi
  done
  return 0
}

if [ "${1:-}" = "--stop-engine" ]; then
  if [ -f "$PIDFILE" ]; then kill "$(cat "$PIDFILE")" 2>/dev/null || true; rm -f "$PIDFILE"; echo "stopped dockerd"; fi
  exit 0
fi

if ! docker info >/dev/null 2>&1; then
  if ! command -v dockerd >/dev/null; then
    apt-get update -q >/dev/null
    DEBIAN_FRONTEND=noninteractive apt-get install -y -q docker.io >/dev/null
  fi
  nohup dockerd --bridge=none --iptables=false --ip6tables=false >/tmp/moddec-dockerd.log 2>&1 &
  echo $! >"$PIDFILE"
  for _ in $(seq 60); do docker info >/dev/null 2>&1 && break; sleep 1; done
  docker info >/dev/null 2>&1 || { tail -20 /tmp/moddec-dockerd.log; echo "dockerd did not start"; exit 1; }
  echo "started dockerd"
fi

if ! docker image inspect moddec-base:bookworm >/dev/null 2>&1; then
  if ! command -v debootstrap >/dev/null; then
    apt-get update -q >/dev/null
    DEBIAN_FRONTEND=noninteractive apt-get install -y -q debootstrap >/dev/null
  fi
  MIRROR=$(debian_mirror | head -n 1 || true)
  if [ -z "$MIRROR" ]; then
    echo "no Debian mirror: set DEBIAN_MIRROR (e.g. DEBIAN_MIRROR=http://HOST/debian) or add one to /etc/apt/sources.list.d/" >&2
    exit 1
  fi
  dir=$(mktemp -d)
  debootstrap --variant=minbase --include=python3,python3-venv,ca-certificates bookworm "$dir" "$MIRROR" >/tmp/moddec-debootstrap.log 2>&1 \
    || { tail -20 /tmp/moddec-debootstrap.log; exit 1; }
  tar -C "$dir" -c . | docker import - moddec-base:bookworm >/dev/null
  rm -rf "$dir"
  echo "built moddec-base:bookworm"
fi

"$PYTHON" -m pip wheel -q --wheel-dir docker/wheels . "setuptools>=68" wheel >/tmp/moddec-wheelhouse.log 2>&1 \
  || { tail -30 /tmp/moddec-wheelhouse.log; exit 1; }
rm -f docker/wheels/moddec-*.whl
echo "wheelhouse: $(ls docker/wheels/*.whl | wc -l) wheels, $(du -sh docker/wheels | cut -f1)"
