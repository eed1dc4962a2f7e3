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
# Bound: the dashboard on 127.0.0.1; everything else (GCS, raylets, agents, workers) on all
# interfaces: Ray swaps --node-ip-address=127.0.0.1 for the machine's address, and a second node
# cannot start with Ray's cluster mode off. Keep the machine behind a firewall; the token is on.
# Its files live in a private temp dir (<RAY_TMPDIR or /tmp>/racing-ray-<uid>/cluster-<port>, the
# parent mode 0700); `stop` ends the processes of this cluster only (never `ray stop`, which ends
# every Ray on the machine, other users' and embedded runs' included).
set -euo pipefail
cd "$(dirname "$0")/.."
RAY="${RAY:-.venv/bin/ray}"
PORT="${RAY_PORT:-6390}"
DASHBOARD_PORT="${RAY_DASHBOARD_PORT:-8266}"
HEAD_CPUS="${HEAD_CPUS:-1}"
ARENA_CPUS="${ARENA_CPUS:-1}"
export RAY_AUTH_MODE=token
PRIVATE="${RAY_TMPDIR:-/tmp}/racing-ray-$(id -u)"
TEMP_DIR="$PRIVATE/cluster-$PORT"
# jobs submitted with --detach run `python -m platform.submit` on the head: the project's venv first
[ -d .venv/bin ] && export PATH="$PWD/.venv/bin:$PATH"

case "${1:-}" in
  start)
    [ -n "${RAY_AUTH_TOKEN:-}${RAY_AUTH_TOKEN_PATH:-}" ] || [ -f "$HOME/.ray/auth_token" ] \
      || "$RAY" get-auth-token --generate >/dev/null
    mkdir -p -m 700 "$PRIVATE"
    if [ ! -O "$PRIVATE" ] || [ -L "$PRIVATE" ]; then echo "$PRIVATE is not a directory of yours" >&2; exit 2; fi
    chmod 700 "$PRIVATE"
    "$RAY" start --head --node-ip-address=127.0.0.1 --port="$PORT" --num-cpus="$HEAD_CPUS" \
      --dashboard-host=127.0.0.1 --dashboard-port="$DASHBOARD_PORT" --disable-usage-stats --temp-dir="$TEMP_DIR"
    # the second node: its own raylet on the same machine, carrying the arena
    "$RAY" start --address="127.0.0.1:$PORT" --node-ip-address=127.0.0.1 --num-cpus="$ARENA_CPUS" \
      --resources='{"arena": 1}' --disable-usage-stats --temp-dir="$TEMP_DIR"
    token_env="RAY_AUTH_MODE=token${RAY_AUTH_TOKEN_PATH:+ RAY_AUTH_TOKEN_PATH=$RAY_AUTH_TOKEN_PATH}"
    echo "cluster up: --address 127.0.0.1:$PORT (dashboard http://127.0.0.1:$DASHBOARD_PORT)"
    echo "status:     $token_env $RAY status --address 127.0.0.1:$PORT"
    ;;
  stop)
    # the processes of this cluster: those whose command line names its temp dir (GCS, raylets,
    # agents, monitors); its workers exit with their raylet
    pids=$(pgrep -f -- "$TEMP_DIR/" || true)
    [ -n "$pids" ] && kill $pids 2>/dev/null || true
    for _ in $(seq 1 30); do
      pids=$(pgrep -f -- "$TEMP_DIR/" || true)
      [ -z "$pids" ] && break
      sleep 0.5
    done
    [ -n "$pids" ] && kill -9 $pids 2>/dev/null || true
    echo "cluster on port $PORT stopped"
    ;;
  *)
    echo "usage: $0 start|stop" >&2
    exit 2
    ;;
esac
