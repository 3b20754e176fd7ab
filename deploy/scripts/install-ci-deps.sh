#!/usr/bin/env bash
# Install what the deploy checks need on a Debian machine: Debian's
# `prometheus` package (the `prometheus` and `promtool` binaries) for
# deploy/scripts/prometheus-roundtrip.sh and tests/tests/deploy_prometheus.rs.
# Idempotent: does nothing when both binaries are already on PATH.
# Called by .ci/run.
set -euo pipefail

if command -v prometheus >/dev/null 2>&1 && command -v promtool >/dev/null 2>&1; then
  echo "install-ci-deps: prometheus and promtool present ($(promtool --version 2>&1 | head -n1))"
  exit 0
fi

if ! command -v apt-get >/dev/null 2>&1; then
  echo "install-ci-deps: prometheus/promtool missing and apt-get not available; install Prometheus 2.x so that both are on PATH" >&2
  exit 1
fi

SUDO=()
if [ "$(id -u)" -ne 0 ]; then
  if command -v sudo >/dev/null 2>&1; then
    SUDO=(sudo -n)
  else
    echo "install-ci-deps: need root (or sudo) to apt-get install prometheus" >&2
    exit 1
  fi
fi

echo "install-ci-deps: installing Debian's prometheus package (prometheus + promtool)"
export DEBIAN_FRONTEND=noninteractive
# Only refresh the package lists when the package is not known yet.
if ! apt-cache show prometheus >/dev/null 2>&1; then
  "${SUDO[@]}" apt-get update -q
fi
"${SUDO[@]}" apt-get install -y -q --no-install-recommends prometheus

# The package may start a system Prometheus on :9090; the checks never use it
# (they start their own on a free loopback port), so it is left as it is.
command -v prometheus >/dev/null && command -v promtool >/dev/null
echo "install-ci-deps: $(promtool --version 2>&1 | head -n1)"
