# syntax=docker/dockerfile:1.7
# worldfly-server, CPU image.
#
#   docker build -f deploy/Dockerfile -t worldfly-server .        (from the repo root)
#   docker run --rm -p 127.0.0.1:50051:50051 -p 127.0.0.1:9464:9464 worldfly-server
#
# (127.0.0.1: without WORLDFLY_API_KEY, Plan and Info are unauthenticated and
# /metrics is always open; publish beyond the host only with a key set, behind
# a proxy or network policy.)
#
# The bundled model (models/worldfly-small, written by the trainer) is copied
# into the image at /opt/worldfly/models/worldfly-small and is the default.
# Another model: mount it and point WORLDFLY_MODEL at it:
#   docker run -v /srv/models/mine:/models/mine:ro -e WORLDFLY_MODEL=/models/mine ...
# Build with a different bundled model: --build-arg MODEL_DIR=path/in/context
#
# Health check: the official grpc_health_probe (grpc-ecosystem/grpc-health-probe,
# a static Go binary, release asset checked against its SHA-256) asks
# grpc.health.v1 for the `worldfly.v1.Planner` service. We ship it rather than
# writing our own probe so the check does not depend on our own client code,
# and the same binary works for Kubernetes clusters older than native gRPC
# probes (`exec: [grpc_health_probe, -addr=:50051, -service=worldfly.v1.Planner]`).
# `docker stop` sends SIGTERM: the server turns NOT_SERVING, stops accepting and
# drains for --drain-timeout (30 s); give it time: `docker stop -t 40`.

ARG RUST_VERSION=1.95

FROM rust:${RUST_VERSION}-bookworm AS builder
ARG TARGETARCH=amd64
ARG GRPC_HEALTH_PROBE_VERSION=v0.4.37
# SHA-256 of grpc_health_probe-linux-amd64 for the version above; other
# architectures must pass their asset's checksum with --build-arg.
ARG GRPC_HEALTH_PROBE_SHA256=8302d54fc41d4ffbfea6871b6a04584265d5eabbe738aee2966f9a574b6f17d1
# sim-client's plots (plotters' ttf feature) link fontconfig and freetype.
RUN set -eux; \
    apt-get update; \
    apt-get install -y --no-install-recommends libfontconfig1-dev; \
    rm -rf /var/lib/apt/lists/*; \
    curl -fsSL -o /usr/local/bin/grpc_health_probe \
      "https://github.com/grpc-ecosystem/grpc-health-probe/releases/download/${GRPC_HEALTH_PROBE_VERSION}/grpc_health_probe-linux-${TARGETARCH}"; \
    echo "${GRPC_HEALTH_PROBE_SHA256}  /usr/local/bin/grpc_health_probe" | sha256sum -c -; \
    chmod 0755 /usr/local/bin/grpc_health_probe

WORKDIR /src
COPY . .
# protoc is vendored (protoc-bin-vendored), so no system protobuf is needed.
RUN --mount=type=cache,target=/usr/local/cargo/registry \
    --mount=type=cache,target=/src/target \
    set -eux; \
    cargo build --release --locked -p worldfly-server -p worldfly-sim-client; \
    mkdir -p /out; \
    cp target/release/worldfly-server target/release/sim-client /out/

FROM debian:bookworm-slim AS runtime
ARG MODEL_DIR=models/worldfly-small
RUN set -eux; \
    apt-get update; \
    # fontconfig + a font: the bundled sim-client draws its plots' labels.
    apt-get install -y --no-install-recommends ca-certificates libfontconfig1 fonts-dejavu-core; \
    rm -rf /var/lib/apt/lists/*; \
    groupadd --system --gid 10001 worldfly; \
    useradd --system --uid 10001 --gid worldfly --home-dir /opt/worldfly --shell /usr/sbin/nologin worldfly
COPY --from=builder /usr/local/bin/grpc_health_probe /usr/local/bin/grpc_health_probe
COPY --from=builder /out/worldfly-server /out/sim-client /usr/local/bin/
COPY --chown=root:root ${MODEL_DIR} /opt/worldfly/models/worldfly-small

ENV WORLDFLY_MODEL=/opt/worldfly/models/worldfly-small \
    WORLDFLY_ADDR=0.0.0.0:50051 \
    WORLDFLY_METRICS_ADDR=0.0.0.0:9464 \
    WORLDFLY_DEVICE=cpu \
    WORLDFLY_LOG_FORMAT=json \
    RUST_LOG=info

USER worldfly:worldfly
WORKDIR /opt/worldfly
# 50051: gRPC (Planner, grpc.health.v1, reflection); 9464: GET /metrics.
EXPOSE 50051 9464
STOPSIGNAL SIGTERM
# NOT_SERVING (exit 4) until the model is loaded and warmed up; start-period
# covers loading the bundled model.
HEALTHCHECK --interval=15s --timeout=5s --start-period=120s --retries=3 \
    CMD ["grpc_health_probe", "-addr=127.0.0.1:50051", "-service=worldfly.v1.Planner", "-connect-timeout=3s", "-rpc-timeout=3s"]
ENTRYPOINT ["/usr/local/bin/worldfly-server"]
