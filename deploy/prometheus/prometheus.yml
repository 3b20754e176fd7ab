# Prometheus configuration for worldfly-server (used by deploy/docker-compose.yml,
# and, with the target rewritten to a loopback port, by
# deploy/scripts/prometheus-roundtrip.sh, which CI runs).
#
# The server serves Prometheus text format on GET /metrics at --metrics-addr
# (env WORLDFLY_METRICS_ADDR; default 127.0.0.1:9464, 0.0.0.0:9464 in the image).
global:
  scrape_interval: 15s
  evaluation_interval: 15s

rule_files:
  - alerts.yml

scrape_configs:
  - job_name: worldfly-server
    metrics_path: /metrics
    static_configs:
      # One line per replica; with several servers list them all (the dashboard
      # and the alerts aggregate by `instance`).
      - targets:
          - worldfly-server:9464
