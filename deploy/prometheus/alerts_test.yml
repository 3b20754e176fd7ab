# Unit tests for alerts.yml: `promtool test rules deploy/prometheus/alerts_test.yml`
rule_files:
  - alerts.yml
evaluation_interval: 1m
tests:
  # Target down for longer than 1 minute fires; a healthy target does not.
  - interval: 1m
    input_series:
      - series: 'up{job="worldfly-server", instance="a:9464"}'
        values: '0x5'
      - series: 'up{job="worldfly-server", instance="b:9464"}'
        values: '1x5'
    alert_rule_test:
      # Down since 0m: pending, not yet firing (`for: 1m`).
      - eval_time: 0m
        alertname: WorldFlyTargetDown
        exp_alerts: []
      - eval_time: 3m
        alertname: WorldFlyTargetDown
        exp_alerts:
          - exp_labels: {severity: critical, job: worldfly-server, instance: "a:9464"}
            exp_annotations:
              summary: "worldfly-server a:9464 cannot be scraped"
              description: "Prometheus has failed to scrape /metrics on a:9464 for 1 minute: the process is down or the metrics port is unreachable."

  # NOT_SERVING: a short warm-up does not fire, a long one does.
  - interval: 1m
    input_series:
      - series: 'worldfly_serving{job="worldfly-server", instance="a:9464"}'
        values: '0 1 1 1 1 1 1'
      - series: 'worldfly_serving{job="worldfly-server", instance="b:9464"}'
        values: '0 0 0 0 0 0 0'
    alert_rule_test:
      - eval_time: 1m
        alertname: WorldFlyNotServing
        exp_alerts: []
      - eval_time: 5m
        alertname: WorldFlyNotServing
        exp_alerts:
          - exp_labels: {severity: critical, job: worldfly-server, instance: "b:9464"}
            exp_annotations:
              summary: "worldfly-server b:9464 reports NOT_SERVING"
              description: "The Planner health status has been NOT_SERVING for 2 minutes (model not loaded, warm-up failed, or stuck in shutdown)."

  # p99 latency: every Plan of instance a takes 2.5..5 s (fires), b 0.1..0.25 s.
  - interval: 1m
    input_series:
      - series: 'worldfly_plan_duration_seconds_bucket{job="worldfly-server", instance="a:9464", le="0.25"}'
        values: '0x20'
      - series: 'worldfly_plan_duration_seconds_bucket{job="worldfly-server", instance="a:9464", le="2.5"}'
        values: '0x20'
      - series: 'worldfly_plan_duration_seconds_bucket{job="worldfly-server", instance="a:9464", le="5"}'
        values: '0+60x20'
      - series: 'worldfly_plan_duration_seconds_bucket{job="worldfly-server", instance="a:9464", le="+Inf"}'
        values: '0+60x20'
      - series: 'worldfly_plan_duration_seconds_bucket{job="worldfly-server", instance="b:9464", le="0.25"}'
        values: '0+60x20'
      - series: 'worldfly_plan_duration_seconds_bucket{job="worldfly-server", instance="b:9464", le="2.5"}'
        values: '0+60x20'
      - series: 'worldfly_plan_duration_seconds_bucket{job="worldfly-server", instance="b:9464", le="5"}'
        values: '0+60x20'
      - series: 'worldfly_plan_duration_seconds_bucket{job="worldfly-server", instance="b:9464", le="+Inf"}'
        values: '0+60x20'
    alert_rule_test:
      - eval_time: 5m
        alertname: WorldFlyPlanLatencyP99High
        exp_alerts: []
      - eval_time: 16m
        alertname: WorldFlyPlanLatencyP99High
        exp_alerts:
          - exp_labels: {severity: warning, instance: "a:9464"}
            exp_annotations:
              summary: "Plan p99 latency above 2.5 s on a:9464"
              description: "p99 of worldfly_plan_duration_seconds over 5 minutes is 4.975s (threshold 2.5 s). Check queue depth and batch size panels; add replicas or lower --denoising-steps."

  # Error rate: a fails 10% of its calls with Internal (fires); b only has
  # InvalidArgument (the caller's mistake, does not fire).
  - interval: 1m
    input_series:
      - series: 'worldfly_requests_total{job="worldfly-server", instance="a:9464", code="Ok"}'
        values: '0+90x10'
      - series: 'worldfly_requests_total{job="worldfly-server", instance="a:9464", code="Internal"}'
        values: '0+10x10'
      - series: 'worldfly_requests_total{job="worldfly-server", instance="b:9464", code="Ok"}'
        values: '0+50x10'
      - series: 'worldfly_requests_total{job="worldfly-server", instance="b:9464", code="InvalidArgument"}'
        values: '0+50x10'
    alert_rule_test:
      # Above 5% since 1m (the first rate): pending until `for: 5m` has passed.
      - eval_time: 4m
        alertname: WorldFlyErrorRateHigh
        exp_alerts: []
      - eval_time: 8m
        alertname: WorldFlyErrorRateHigh
        exp_alerts:
          - exp_labels: {severity: warning, instance: "a:9464"}
            exp_annotations:
              summary: "More than 5% of Planner calls fail on a:9464"
              description: "10% of Plan/Info calls ended with a server-side error code (Internal, ResourceExhausted, DeadlineExceeded, Unavailable, ...) over 5 minutes."
