# For a machine with no image registry (this project's CI): the images docker-compose.yml names
# that cannot be pulled here are swapped for local ones, everything else is the project's file.
#
#   make image BASE_IMAGE=dagcraft-base:bookworm   # base-image + wheelhouse + dagcraft:latest
#   make prometheus-image                           # dagcraft-prometheus:local (Debian's)
#   docker-compose -f docker-compose.yml -f docker-compose.local.yml up
#
# - zenohd: `dagcraft router` from the dagcraft image (a Python Zenoh router) on the same
#   generated config instead of the eclipse/zenoh image;
# - prometheus: Debian's prometheus package in a local image (deploy/docker/prometheus.Dockerfile);
# - grafana: left out (behind a profile no one enables here).
services:
  zenohd:
    image: dagcraft:latest
    command: ["dagcraft", "router", "--config", "/etc/zenoh/router.json5"]

  prometheus:
    image: dagcraft-prometheus:local

  grafana:
    profiles: ["grafana"]
