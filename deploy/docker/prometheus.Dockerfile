# Prometheus from Debian's package, for a machine with no registry (docker-compose.local.yml):
#   docker build -f deploy/docker/prometheus.Dockerfile -t dagcraft-prometheus:local deploy/docker
# The base is deploy/docker/debian-base.sh's image, which has the prometheus package in it.
ARG BASE_IMAGE=dagcraft-base:bookworm
FROM ${BASE_IMAGE}
ENTRYPOINT ["/usr/bin/prometheus"]
CMD ["--config.file=/etc/prometheus/prometheus.yml", "--storage.tsdb.path=/prometheus", \
     "--web.listen-address=0.0.0.0:9090"]
