# Loads every dashboard JSON mounted at /var/lib/grafana/dashboards
# (deploy/docker-compose.yml mounts deploy/grafana/worldfly.json there).
apiVersion: 1
providers:
  - name: worldfly
    orgId: 1
    folder: WorldFly
    type: file
    disableDeletion: true
    allowUiUpdates: false
    updateIntervalSeconds: 60
    options:
      path: /var/lib/grafana/dashboards
      foldersFromFilesStructure: false
