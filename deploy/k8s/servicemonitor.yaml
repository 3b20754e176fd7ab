# Prometheus Operator: scrape every worldfly-server pod's /metrics. The job
# label is set to `worldfly-server` so deploy/prometheus/alerts.yml and the
# Grafana dashboard (which select job="worldfly-server") work unchanged; load
# the rules with a PrometheusRule built from alerts.yml, e.g.
#   kubectl create configmap ... or wrap alerts.yml's `groups:` in a PrometheusRule.
apiVersion: monitoring.coreos.com/v1
kind: ServiceMonitor
metadata:
  name: worldfly-server
  labels:
    app.kubernetes.io/name: worldfly-server
    # Match your Prometheus' serviceMonitorSelector (kube-prometheus-stack: release=<name>).
    release: kube-prometheus-stack
spec:
  selector:
    matchLabels:
      app.kubernetes.io/name: worldfly-server
  # Both services match, but only the ClusterIP one has a `metrics` port, so
  # each pod is scraped once.
  namespaceSelector: {}
  jobLabel: app.kubernetes.io/name
  endpoints:
    - port: metrics
      path: /metrics
      interval: 15s
      scrapeTimeout: 10s
