#!/usr/bin/env bash
# A Debian bookworm base image made offline from Debian's packages (no image registry needed):
# python3 + venv for the dagcraft image, and Debian's prometheus for a local Prometheus image.
#
#   deploy/docker/debian-base.sh [IMAGE]     # default dagcraft-base:bookworm; needs root,
#                                            # debootstrap and a running Docker engine
# The mirror is the one apt uses here (DEBIAN_MIRROR overrides it).
set -euo pipefail
IMAGE=${1:-dagcraft-base:bookworm}
if docker image inspect "$IMAGE" >/dev/null 2>&1 && [ -z "${REBUILD:-}" ]; then
  echo "base image $IMAGE exists (REBUILD=1 to make it again)"; exit 0
fi
# (comments skipped: a deb822 file may name a snapshot there; || true: grep exits 2 where one
# of the files is missing, e.g. no /etc/apt/sources.list)
MIRROR=${DEBIAN_MIRROR:-$( (grep -h -v '^[[:space:]]*#' /etc/apt/sources.list.d/*.sources \
  /etc/apt/sources.list 2>/dev/null || true) | grep -o 'http[^ ]*/debian\b' | head -1 || true)}
MIRROR=${MIRROR:-http://deb.debian.org/debian}
ROOT=$(mktemp -d /tmp/dagcraft-base.XXXXXX)
trap 'rm -rf "$ROOT"' EXIT
debootstrap --variant=minbase --include=python3,python3-venv,prometheus,ca-certificates \
  bookworm "$ROOT" "$MIRROR" >"$ROOT.log" 2>&1 || { tail -20 "$ROOT.log"; exit 1; }
rm -rf "$ROOT"/var/cache/apt/archives/*.deb "$ROOT"/var/lib/apt/lists/* "$ROOT"/usr/share/doc/*
tar -C "$ROOT" -c . | docker import - "$IMAGE" >/dev/null
rm -f "$ROOT.log"
echo "base image $IMAGE: $(docker image inspect -f '{{.Size}}' "$IMAGE" | awk '{printf "%.0f MB", $1/1e6}')"
