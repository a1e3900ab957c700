# Grafana dashboard provider: loads every JSON file of grafana/dashboards/, which
# docker-compose.yml mounts read-only at /etc/dagcraft/grafana-dashboards.
apiVersion: 1

providers:
  - name: dagcraft
    folder: dagcraft
    type: file
    disableDeletion: true
    allowUiUpdates: false
    updateIntervalSeconds: 30
    options:
      path: /etc/dagcraft/grafana-dashboards
      foldersFromFilesStructure: false
