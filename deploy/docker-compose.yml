# worldfly-server + Prometheus + Grafana on one host.
#
#   docker compose -f deploy/docker-compose.yml up --build
#
# Ports on the host (loopback only; change "127.0.0.1:" to publish wider):
#   50051  gRPC: worldfly.v1.Planner (Plan, Info), grpc.health.v1, reflection
#   9464   worldfly-server /metrics (Prometheus text format)
#   9090   Prometheus UI / API
#   3000   Grafana (admin / admin on first login; dashboard "WorldFly planner")
#
# Another model: put it in a host folder and mount it over the bundled one, e.g.
#   volumes: ["/srv/models/my-model:/models/custom:ro"]
#   environment: { WORLDFLY_MODEL: /models/custom }
# GPU: build deploy/Dockerfile.cuda instead (see the commented block below).
name: worldfly

services:
  worldfly-server:
    build:
      context: ..
      dockerfile: deploy/Dockerfile
    image: worldfly-server:latest
    environment:
      # The image already binds 0.0.0.0:50051 / 0.0.0.0:9464 inside the container.
      WORLDFLY_LOG_FORMAT: json
      # WORLDFLY_API_KEY: set it in an env file: `env_file: worldfly.env`
      # WORLDFLY_DENOISING_STEPS: "10"
    ports:
      - "127.0.0.1:50051:50051"
      - "127.0.0.1:9464:9464"
    # Longer than --drain-timeout (30 s by default) so in-flight Plans finish.
    stop_grace_period: 40s
    restart: unless-stopped
    # GPU (with deploy/Dockerfile.cuda and the NVIDIA container toolkit):
    # environment: { WORLDFLY_DEVICE: "cuda:0" }
    # deploy:
    #   resources:
    #     reservations:
    #       devices: [{ driver: nvidia, count: 1, capabilities: [gpu] }]

  prometheus:
    image: prom/prometheus:v2.53.2
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.path=/prometheus
      - --storage.tsdb.retention.time=15d
      - --web.enable-lifecycle
    volumes:
      - ./prometheus/prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - ./prometheus/alerts.yml:/etc/prometheus/alerts.yml:ro
      - prometheus-data:/prometheus
    ports:
      - "127.0.0.1:9090:9090"
    depends_on:
      - worldfly-server
    restart: unless-stopped

  grafana:
    image: grafana/grafana:11.2.0
    environment:
      GF_AUTH_ANONYMOUS_ENABLED: "false"
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /var/lib/grafana/dashboards/worldfly.json
    volumes:
      - ./grafana/provisioning:/etc/grafana/provisioning:ro
      - ./grafana/worldfly.json:/var/lib/grafana/dashboards/worldfly.json:ro
      - grafana-data:/var/lib/grafana
    ports:
      - "127.0.0.1:3000:3000"
    depends_on:
      - prometheus
    restart: unless-stopped

volumes:
  prometheus-data:
  grafana-data:
