#!/usr/bin/env bash
# Prove the monitoring setup with real tools (Docker is not needed):
#
#   deploy/scripts/prometheus-roundtrip.sh [SERVER_BIN [MODEL_DIR]]
#
#  1. promtool check config / check rules / test rules on deploy/prometheus/.
#  2. deploy/grafana/worldfly.json parses.
#  3. starts SERVER_BIN (default target/release/worldfly-server) on free
#     loopback ports with MODEL_DIR (default models/worldfly-small), waits for
#     its `worldfly-server ready` line;
#  4. starts Debian's `prometheus` on a free loopback port with a config
#     generated from deploy/prometheus/prometheus.yml (same job and rules, the
#     target rewritten to the server's metrics port, 1 s scrape interval,
#     storage in a temporary folder);
#  5. drives Plan calls with the independent Python client
#     (tests/python/client.py: Health, Info, one valid Plan and one invalid one
#     per run), ROUNDTRIP_CLIENT_RUNS times (default 3);
#  6. polls Prometheus' HTTP query API until
#     worldfly_plan_duration_seconds_count{job="worldfly-server"} reaches the
#     number of Plan calls made (and the server's own count), checks `up`,
#     worldfly_serving, the loaded alert rules, and evaluates every dashboard
#     query through Prometheus;
#  7. checks that every worldfly_* metric name in the dashboard's queries and
#     in the alert rules is exported by the live server's /metrics.
#
# Exit 0 when everything passed. Processes are always cleaned up.
# Env: ROUNDTRIP_READY_TIMEOUT (s, default 300), ROUNDTRIP_CLIENT_RUNS (3),
#      ROUNDTRIP_KEEP=1 keeps the temporary folder (logs, generated config).
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
SERVER_BIN="${1:-$ROOT/target/release/worldfly-server}"
MODEL_DIR="${2:-$ROOT/models/worldfly-small}"
READY_TIMEOUT="${ROUNDTRIP_READY_TIMEOUT:-300}"
CLIENT_RUNS="${ROUNDTRIP_CLIENT_RUNS:-3}"
PROM_DIR="$ROOT/deploy/prometheus"
DASHBOARD="$ROOT/deploy/grafana/worldfly.json"
HELPER="$ROOT/deploy/scripts/promcheck.py"
CLIENT="$ROOT/tests/python/client.py"

say() { echo "== roundtrip: $*"; }
die() { echo "== roundtrip: FAIL: $*" >&2; exit 1; }

for tool in prometheus promtool python3; do
  command -v "$tool" >/dev/null 2>&1 || die "'$tool' not on PATH (deploy/scripts/install-ci-deps.sh installs prometheus/promtool)"
done
[ -x "$SERVER_BIN" ] || die "server binary '$SERVER_BIN' missing (cargo build --release -p worldfly-server)"
[ -d "$MODEL_DIR" ] || die "model directory '$MODEL_DIR' missing"
python3 -c 'import grpc, grpc_tools, grpc_health' 2>/dev/null \
  || die "python grpcio missing: python3 -m pip install -r tests/python/requirements.txt"

TMP="$(mktemp -d "${TMPDIR:-/tmp}/worldfly-roundtrip.XXXXXX")"
SERVER_PID=""
PROM_PID=""
cleanup() {
  local rc=$?
  for pid in "$PROM_PID" "$SERVER_PID"; do
    if [ -n "$pid" ] && kill -0 "$pid" 2>/dev/null; then
      kill -TERM "$pid" 2>/dev/null || true
    fi
  done
  for pid in "$PROM_PID" "$SERVER_PID"; do
    if [ -n "$pid" ]; then
      # Give each up to 15 s to exit cleanly, then SIGKILL.
      for _ in $(seq 1 150); do kill -0 "$pid" 2>/dev/null || break; sleep 0.1; done
      kill -KILL "$pid" 2>/dev/null || true
      wait "$pid" 2>/dev/null || true
    fi
  done
  if [ "$rc" -ne 0 ]; then
    for log in server.out server.err prometheus.log; do
      [ -s "$TMP/$log" ] && { echo "---- $log (last 40 lines)"; tail -n 40 "$TMP/$log"; } >&2
    done
  fi
  if [ "${ROUNDTRIP_KEEP:-0}" = 1 ]; then echo "== roundtrip: kept $TMP" >&2; else rm -rf "$TMP"; fi
  exit "$rc"
}
trap cleanup EXIT
trap 'exit 130' INT
trap 'exit 143' TERM

# --- 1-2. static checks on the shipped files ---------------------------------
say "promtool check config deploy/prometheus/prometheus.yml"
promtool check config "$PROM_DIR/prometheus.yml"
say "promtool check rules deploy/prometheus/alerts.yml"
promtool check rules "$PROM_DIR/alerts.yml"
say "promtool test rules deploy/prometheus/alerts_test.yml"
(cd "$PROM_DIR" && promtool test rules alerts_test.yml)
RULE_COUNT="$(promtool check rules "$PROM_DIR/alerts.yml" 2>&1 | sed -n 's/.*SUCCESS: \([0-9]*\) rules found.*/\1/p' | head -n1)"
say "dashboard JSON"
python3 "$HELPER" dashboard "$DASHBOARD"
python3 "$HELPER" declared "$ROOT/server/src/metrics.rs" "$DASHBOARD" "$PROM_DIR/alerts.yml"

# --- 3. the server -----------------------------------------------------------
say "starting $SERVER_BIN --model $MODEL_DIR on free loopback ports"
# No API key (the client runs without one), loopback, port 0 = any free port.
: >"$TMP/server.out"; : >"$TMP/server.err"
env -u WORLDFLY_API_KEY -u WORLDFLY_TLS_CERT -u WORLDFLY_TLS_KEY \
  "$SERVER_BIN" --model "$MODEL_DIR" --addr 127.0.0.1:0 --metrics-addr 127.0.0.1:0 \
  >"$TMP/server.out" 2>"$TMP/server.err" &
SERVER_PID=$!
deadline=$((SECONDS + READY_TIMEOUT))
until grep -q '^worldfly-server ready' "$TMP/server.out"; do
  kill -0 "$SERVER_PID" 2>/dev/null || die "server exited before 'ready'"
  [ "$SECONDS" -lt "$deadline" ] || die "server not ready after ${READY_TIMEOUT} s"
  sleep 0.2
done
LISTEN_LINE="$(grep -m1 '^worldfly-server listening on ' "$TMP/server.out")" || die "no 'listening on' line"
GRPC_ADDR="$(sed -n 's/^worldfly-server listening on \([^ ]*\) .*/\1/p' <<<"$LISTEN_LINE")"
METRICS_URL="$(sed -n 's/.*(metrics on \(http:[^)]*\)).*/\1/p' <<<"$LISTEN_LINE")"
METRICS_ADDR="${METRICS_URL#http://}"; METRICS_ADDR="${METRICS_ADDR%%/*}"
[ -n "$GRPC_ADDR" ] && [ -n "$METRICS_ADDR" ] || die "cannot parse '$LISTEN_LINE'"
say "server ready: gRPC $GRPC_ADDR, metrics $METRICS_URL"

# --- 4. prometheus -----------------------------------------------------------
mkdir -p "$TMP/prom/data"
cp "$PROM_DIR/alerts.yml" "$TMP/prom/alerts.yml"
# Same file, two edits: the target and the intervals (1 s, for a quick test).
sed -e "s/- worldfly-server:9464\$/- \"$METRICS_ADDR\"/" \
    -e 's/^\(  *\)scrape_interval: .*/\1scrape_interval: 1s/' \
    -e 's/^\(  *\)evaluation_interval: .*/\1evaluation_interval: 1s/' \
    "$PROM_DIR/prometheus.yml" >"$TMP/prom/prometheus.yml"
grep -q "\"$METRICS_ADDR\"" "$TMP/prom/prometheus.yml" || die "target rewrite failed (deploy/prometheus/prometheus.yml changed shape?)"
grep -q 'job_name: worldfly-server' "$TMP/prom/prometheus.yml" || die "job worldfly-server missing"
promtool check config "$TMP/prom/prometheus.yml" >/dev/null || die "generated config invalid"
say "generated config: $(grep -c . "$TMP/prom/prometheus.yml") lines, target $METRICS_ADDR, scrape_interval 1s"

for attempt in 1 2 3; do
  PROM_PORT="$(python3 "$HELPER" free-port)"
  PROM_URL="http://127.0.0.1:$PROM_PORT"
  prometheus --config.file="$TMP/prom/prometheus.yml" --storage.tsdb.path="$TMP/prom/data" \
    --web.listen-address="127.0.0.1:$PROM_PORT" --log.level=warn >"$TMP/prometheus.log" 2>&1 &
  PROM_PID=$!
  if python3 "$HELPER" wait-ready "$PROM_URL" 60 2>/dev/null; then break; fi
  kill -TERM "$PROM_PID" 2>/dev/null || true; wait "$PROM_PID" 2>/dev/null || true; PROM_PID=""
  [ "$attempt" -lt 3 ] || die "prometheus did not start (see prometheus.log)"
done
say "prometheus $(prometheus --version 2>&1 | head -n1 | awk '{print $3}') ready on $PROM_URL"

# --- 5. traffic --------------------------------------------------------------
say "driving $CLIENT_RUNS runs of tests/python/client.py --addr $GRPC_ADDR"
for i in $(seq 1 "$CLIENT_RUNS"); do
  python3 "$CLIENT" --addr "$GRPC_ADDR" || die "python client run $i failed"
done
# Each run makes one valid and one invalid Plan; both are observed.
PLAN_CALLS=$((2 * CLIENT_RUNS))
SERVER_COUNT="$(python3 "$HELPER" server-count "$METRICS_URL" worldfly_plan_duration_seconds_count)"
say "server's own /metrics: worldfly_plan_duration_seconds_count = $SERVER_COUNT (Plan calls made: $PLAN_CALLS)"
[ "${SERVER_COUNT%.*}" -ge "$PLAN_CALLS" ] || die "server counted $SERVER_COUNT Plans, fewer than the $PLAN_CALLS made"

# --- 6. read it back through Prometheus ---------------------------------------
Q='worldfly_plan_duration_seconds_count{job="worldfly-server"}'
say "polling $PROM_URL/api/v1/query?query=$Q"
VALUE="$(python3 "$HELPER" wait-value "$PROM_URL" "$Q" "$SERVER_COUNT" 60)"
python3 "$HELPER" wait-value "$PROM_URL" 'up{job="worldfly-server"}' 1 30 >/dev/null
python3 "$HELPER" wait-value "$PROM_URL" 'worldfly_serving{job="worldfly-server"}' 1 30 >/dev/null
python3 "$HELPER" wait-value "$PROM_URL" 'sum(worldfly_plan_duration_seconds_bucket{job="worldfly-server", le="+Inf"})' "$SERVER_COUNT" 30 >/dev/null
python3 "$HELPER" rules "$PROM_URL" "$RULE_COUNT"
# Rates need two scrapes inside the window: the counters were scraped at 1 s.
sleep 3
python3 "$HELPER" dashboard-queries "$PROM_URL" "$DASHBOARD"

# --- 7. the names the dashboard and alerts use exist on the live server --------
say "metric names in dashboard + alerts vs live $METRICS_URL"
python3 "$HELPER" exported "$METRICS_URL" "$DASHBOARD" "$PROM_DIR/alerts.yml"

say "PASS: Prometheus read worldfly_plan_duration_seconds_count = $VALUE back from the server (>= $PLAN_CALLS Plan calls; server's own count $SERVER_COUNT)"
