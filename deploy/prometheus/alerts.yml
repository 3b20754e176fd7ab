# Alert rules for worldfly-server. Checked by `promtool check rules` and
# `promtool test rules deploy/prometheus/alerts_test.yml` (see
# deploy/scripts/prometheus-roundtrip.sh, run by CI).
#
# Thresholds are starting points: the p99 bound suits the bundled `small` model
# on a few CPU cores at 10 denoising steps; on a GPU lower it (the paper's model
# plans a chunk in well under a second).
groups:
  - name: worldfly-server
    rules:
      - alert: WorldFlyTargetDown
        expr: up{job="worldfly-server"} == 0
        for: 1m
        labels:
          severity: critical
        annotations:
          summary: "worldfly-server {{ $labels.instance }} cannot be scraped"
          description: "Prometheus has failed to scrape /metrics on {{ $labels.instance }} for 1 minute: the process is down or the metrics port is unreachable."

      - alert: WorldFlyNotServing
        # worldfly_serving is 1 while grpc.health.v1 reports SERVING for
        # worldfly.v1.Planner: 0 while the model loads / warms up and once a
        # shutdown (drain) began. Loading takes seconds, so 2 minutes at 0 means
        # the model failed to load or the server is stuck draining.
        expr: worldfly_serving{job="worldfly-server"} == 0
        for: 2m
        labels:
          severity: critical
        annotations:
          summary: "worldfly-server {{ $labels.instance }} reports NOT_SERVING"
          description: "The Planner health status has been NOT_SERVING for 2 minutes (model not loaded, warm-up failed, or stuck in shutdown)."

      - alert: WorldFlyPlanLatencyP99High
        expr: |
          histogram_quantile(0.99,
            sum by (instance, le) (rate(worldfly_plan_duration_seconds_bucket{job="worldfly-server"}[5m]))
          ) > 2.5
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "Plan p99 latency above 2.5 s on {{ $labels.instance }}"
          description: "p99 of worldfly_plan_duration_seconds over 5 minutes is {{ $value | humanizeDuration }} (threshold 2.5 s). Check queue depth and batch size panels; add replicas or lower --denoising-steps."

      - alert: WorldFlyErrorRateHigh
        # Everything that is not OK, except the caller's own mistakes
        # (InvalidArgument, Unauthenticated) and calls the caller abandoned
        # (Cancelled). ResourceExhausted (queue full) and DeadlineExceeded count:
        # they mean the server is overloaded.
        expr: |
          sum by (instance) (rate(worldfly_requests_total{job="worldfly-server", code!~"Ok|InvalidArgument|Unauthenticated|Cancelled"}[5m]))
            /
          sum by (instance) (rate(worldfly_requests_total{job="worldfly-server"}[5m]))
          > 0.05
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "More than 5% of Planner calls fail on {{ $labels.instance }}"
          description: "{{ $value | humanizePercentage }} of Plan/Info calls ended with a server-side error code (Internal, ResourceExhausted, DeadlineExceeded, Unavailable, ...) over 5 minutes."
