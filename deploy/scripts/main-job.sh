#!/usr/bin/env bash
# The main job: evaluate the bundled WorldFly-small model on TEST-EASY over gRPC.
#
#   bash deploy/scripts/main-job.sh            # README's first command
#   SPLIT=hard OUT=runs/main-hard bash deploy/scripts/main-job.sh --action-voting
#
# Builds the release binaries, starts worldfly-server with the bundled model
# (models/worldfly-small), waits until grpc.health.v1 says SERVING, runs
# `sim-client --split $SPLIT` against it (extra arguments are passed on),
# which prints the table and writes episodes.jsonl, summary.json and the
# report under $OUT, and stops the server on exit, Ctrl-C or kill.
# Rerunning after an interruption resumes: finished episodes are kept.
set -euo pipefail
cd "$(dirname "$0")/../.."

SPLIT="${SPLIT:-easy}"
OUT="${OUT:-runs/main-$SPLIT}"
PORT="${PORT:-50051}"
METRICS_PORT="${METRICS_PORT:-9464}"
MODEL="${MODEL:-models/worldfly-small}"

cargo build --release --locked -p worldfly-server -p worldfly-sim-client

# Whether a Planner on $PORT says SERVING now.
healthy() {
    target/release/worldfly-health --server "http://127.0.0.1:$PORT" --wait 0 >/dev/null 2>&1
}

mkdir -p "$OUT"
# Another Planner already on the port would answer the health check below and
# be evaluated in place of this model (ours would fail to bind and exit).
if healthy; then
    echo "main-job: a Planner server already answers on port $PORT; stop it or set PORT=" >&2
    exit 1
fi
target/release/worldfly-server --model "$MODEL" --addr "127.0.0.1:$PORT" \
    --metrics-addr "127.0.0.1:$METRICS_PORT" >"$OUT/server.log" 2>&1 &
SERVER_PID=$!
CLIENT_PID=""
# Stop the client (finished episodes are already on disk) and the server on
# any exit. Both children run in the background and the script `wait`s, so a
# signal is handled at once instead of after the child exits.
stop_all() {
    for pid in $CLIENT_PID $SERVER_PID; do
        if kill -0 "$pid" 2>/dev/null; then
            kill -TERM "$pid" 2>/dev/null || true
            wait "$pid" 2>/dev/null || true
        fi
    done
}
trap stop_all EXIT
trap 'exit 130' INT
trap 'exit 143' TERM

# Ready = our server process is still running and health says SERVING.
ready=0
for _ in $(seq 300); do
    if ! kill -0 "$SERVER_PID" 2>/dev/null; then
        break
    fi
    if healthy; then
        kill -0 "$SERVER_PID" 2>/dev/null && ready=1
        break
    fi
    sleep 1
done
if [ "$ready" != 1 ]; then
    echo "main-job: the server did not become ready; its log ($OUT/server.log):" >&2
    # (the log's end, without a RUST_BACKTRACE=1 stack trace after the error)
    sed -n '/^[Ss]tack backtrace:/q;p' "$OUT/server.log" | tail -n 20 >&2
    exit 1
fi

target/release/sim-client --split "$SPLIT" --policy server --server "http://127.0.0.1:$PORT" \
    --out "$OUT" --resume "$@" &
CLIENT_PID=$!
status=0
wait "$CLIENT_PID" || status=$?
CLIENT_PID=""
exit "$status"
