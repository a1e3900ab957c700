# Grafana datasource for the compose deployment: the `prometheus` service on the private
# `dagcraft` network (docker-compose.yml). The dashboard JSON refers to it by this uid.
apiVersion: 1

datasources:
  - name: Prometheus
    type: prometheus
    uid: prometheus
    access: proxy
    url: http://prometheus:9090
    isDefault: true
    editable: false
    jsonData:
      timeInterval: 5s  # = prometheus/prometheus.yml's scrape_interval ($__rate_interval >= 4x)
