#!/usr/bin/env bash
# A two-node Ray cluster on this machine: a head (no arena) and a second node that owns the
# arena (`arena: 1`), both on 127.0.0.1, token authentication on.
#
#   deploy/local-cluster.sh start        # prints the address to give platform.submit
#   python -m platform.submit examples/quickstart.yaml --address 127.0.0.1:6390
#   deploy/local-cluster.sh stop
#
# Ports: GCS 6390, dashboard 8266 (127.0.0.1 only). The token lives in ~/.ray/auth_token
# (created on first start); clients need RAY_AUTH_MODE=token, which platform.submit sets.
set -euo pipefail
cd "$(dirname "$0")/.."
RAY="${RAY:-.venv/bin/ray}"
PORT="${RAY_PORT:-6390}"
DASHBOARD_PORT="${RAY_DASHBOARD_PORT:-8266}"
HEAD_CPUS="${HEAD_CPUS:-1}"
ARENA_CPUS="${ARENA_CPUS:-1}"
export RAY_AUTH_MODE=token
# jobs submitted with --detach run `python -m platform.submit` on the head: the project's venv first
[ -d .venv/bin ] && export PATH="$PWD/.venv/bin:$PATH"

case "${1:-}" in
  start)
    [ -f "$HOME/.ray/auth_token" ] || "$RAY" get-auth-token --generate >/dev/null
    "$RAY" start --head --node-ip-address=127.0.0.1 --port="$PORT" --num-cpus="$HEAD_CPUS" \
      --dashboard-host=127.0.0.1 --dashboard-port="$DASHBOARD_PORT" --disable-usage-stats
    # the second node: its own raylet on the same machine, carrying the arena
    "$RAY" start --address="127.0.0.1:$PORT" --node-ip-address=127.0.0.1 --num-cpus="$ARENA_CPUS" \
      --resources='{"arena": 1}' --disable-usage-stats
    echo "cluster up: --address 127.0.0.1:$PORT (dashboard http://127.0.0.1:$DASHBOARD_PORT)"
    ;;
  stop)
    "$RAY" stop --force
    ;;
  *)
    echo "usage: $0 start|stop" >&2
    exit 2
    ;;
esac
