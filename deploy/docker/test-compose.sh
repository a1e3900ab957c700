#!/usr/bin/env bash
# make test-compose: the compose deployment end to end (tests/test_compose_e2e.py), from a
# machine with no image registry. Installs docker.io + debootstrap + docker-compose (Debian
# packages) when missing, starts dockerd when none answers (and stops it again at the end),
# builds the images offline (a debootstrap Debian base, Debian's Prometheus, the dagcraft image
# from a wheelhouse made here), then runs the test. Needs root.
set -euo pipefail
cd "$(dirname "$0")/../.."
if [ "$(id -u)" != 0 ]; then echo "test-compose: needs root (apt-get, dockerd, debootstrap)"; exit 1; fi
missing=()
command -v dockerd >/dev/null || missing+=(docker.io)
command -v debootstrap >/dev/null || missing+=(debootstrap)
command -v docker-compose >/dev/null || missing+=(docker-compose)
if [ ${#missing[@]} -gt 0 ]; then
  echo "test-compose: installing ${missing[*]}"
  export DEBIAN_FRONTEND=noninteractive
  apt-get update -qq && apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
fi
started=""
if ! docker info >/dev/null 2>&1; then
  echo "test-compose: starting dockerd (log: /tmp/dagcraft-dockerd.log)"
  dockerd >/tmp/dagcraft-dockerd.log 2>&1 &
  started=$!
  for _ in $(seq 60); do docker info >/dev/null 2>&1 && break; sleep 1; done
  docker info >/dev/null 2>&1 || { tail -20 /tmp/dagcraft-dockerd.log; exit 1; }
fi
cleanup() { if [ -n "$started" ]; then kill "$started" 2>/dev/null; wait "$started" 2>/dev/null || true; fi; }
trap cleanup EXIT
t0=$(date +%s)
make --no-print-directory base-image prometheus-image
make --no-print-directory image BASE_IMAGE=dagcraft-base:bookworm
echo "test-compose: images ready in $(( $(date +%s) - t0 )) s"
DAGCRAFT_COMPOSE_E2E=1 .venv/bin/python -m pytest -p no:cacheprovider -m compose -s \
  tests/test_compose_e2e.py
echo "test-compose: done in $(( $(date +%s) - t0 )) s"
