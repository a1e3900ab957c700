# Prometheus scrape config for the compose deployment (docker-compose.yml mounts it at
# /etc/prometheus/prometheus.yml). One job per dagcraft service; the targets are compose
# service names on the private `dagcraft` network, each on the default /metrics port of that
# service (dagcraft/metrics.py: monitor 9100, commander 9101, learner 9102, sim worker i 9103+i;
# `--metrics-port` changes it). The job names are what the Grafana dashboard shows as {{job}}.
#
# metrics_path is /metrics/ with the trailing slash: dagcraft's servers (prometheus-client's
# start_http_server) answer on any path, and prometheus-client's ASGI app, mounted at /metrics,
# answers /metrics with a redirect to /metrics/, so this path works with either.
#
# Validate: promtool check config prometheus/prometheus.yml

global:
  scrape_interval: 5s
  evaluation_interval: 5s

scrape_configs:
  - job_name: monitor
    metrics_path: /metrics/
    static_configs:
      - targets: ["monitor:9100"]

  - job_name: commander
    metrics_path: /metrics/
    static_configs:
      - targets: ["commander:9101"]

  - job_name: learner
    metrics_path: /metrics/
    static_configs:
      - targets: ["learner:9102"]

  # sim-1 runs with `--profile two-sims`; more workers: list each one (sim-2:9105, ...).
  - job_name: sim
    metrics_path: /metrics/
    static_configs:
      - targets: ["sim:9103", "sim-1:9104"]

  - job_name: prometheus
    static_configs:
      - targets: ["localhost:9090"]
