# Provisioned Prometheus data source (the compose file's `prometheus` service).
# The dashboard's $datasource variable defaults to this uid.
apiVersion: 1
datasources:
  - name: Prometheus
    uid: prometheus
    type: prometheus
    access: proxy
    url: http://prometheus:9090
    isDefault: true
    editable: false
    jsonData:
      timeInterval: 15s
