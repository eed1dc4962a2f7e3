#!/usr/bin/env bash
# A two-node Ray cluster on this machine: a head (no arena) and a second node that owns the
# arena (`arena: 1`), both on 127.0.0.1, token authentication on.
#
#   deploy/local-cluster.sh start        # prints the address to give platform.submit
#   python -m platform.submit examples/quickstart.yaml --address 127.0.0.1:6390
#   deploy/local-cluster.sh stop         # stops the two nodes this script started, nothing else
#
# Ports: GCS 6390, dashboard 8266 (127.0.0.1 only), Ray client 10001, dashboard agents 52365 and
# 52366; each can be moved (RAY_PORT, RAY_DASHBOARD_PORT, RAY_CLIENT_PORT, RAY_AGENT_PORT_HEAD,
# RAY_AGENT_PORT_ARENA) to run beside another Ray on the same machine. The token lives in
# ~/.ray/auth_token (created on first start); clients need RAY_AUTH_MODE=token, which
# platform.submit sets.
#
# Each node is a `ray start --block` process in the background; their PIDs are recorded in
# $STATE_DIR (default /tmp/racing-local-cluster-<port>), and `stop` sends SIGTERM to exactly
# those (a blocking `ray start` stops the processes of its node when it is terminated). It never
# runs `ray stop`, which would stop every Ray node of every user on the machine.
# Bound: the dashboard on 127.0.0.1; everything else (GCS, raylets, agents, workers) on all
# interfaces: Ray swaps --node-ip-address=127.0.0.1 for the machine's address, and a second node
# cannot start with Ray's cluster mode off. Keep the machine behind a firewall; the token is on.
# Ray's files live in a private temp dir (<RAY_TMPDIR or /tmp>/racing-ray-<uid>/cluster-<port>,
# the parent mode 0700).
set -euo pipefail
cd "$(dirname "$0")/.."
RAY="${RAY:-.venv/bin/ray}"
PORT="${RAY_PORT:-6390}"
DASHBOARD_PORT="${RAY_DASHBOARD_PORT:-8266}"
CLIENT_PORT="${RAY_CLIENT_PORT:-10001}"
AGENT_PORT_HEAD="${RAY_AGENT_PORT_HEAD:-52365}"
AGENT_PORT_ARENA="${RAY_AGENT_PORT_ARENA:-52366}"
HEAD_CPUS="${HEAD_CPUS:-1}"
ARENA_CPUS="${ARENA_CPUS:-1}"
STATE_DIR="${STATE_DIR:-/tmp/racing-local-cluster-$PORT}"
START_TIMEOUT_S="${START_TIMEOUT_S:-120}"
export RAY_AUTH_MODE=token
PRIVATE="${RAY_TMPDIR:-/tmp}/racing-ray-$(id -u)"
TEMP_DIR="$PRIVATE/cluster-$PORT"
# jobs submitted with --detach run `python -m platform.submit` on the head: the project's venv first
[ -d .venv/bin ] && export PATH="$PWD/.venv/bin:$PATH"

# start_node NAME ARGS...: a blocking `ray start` in its own session, its PID in $STATE_DIR/NAME.pid;
# returns once the node is up (or fails if the process ends first or it takes too long)
start_node() {
  local name="$1"; shift
  local log="$STATE_DIR/$name.log"
  setsid "$RAY" start "$@" --block >"$log" 2>&1 < /dev/null &
  local pid=$!
  echo "$pid" >"$STATE_DIR/$name.pid"
  local waited=0
  until grep -q "Ray runtime started" "$log" 2>/dev/null; do
    if ! kill -0 "$pid" 2>/dev/null; then
      echo "the $name node did not start; its log ($log):" >&2
      cat "$log" >&2
      return 1
    fi
    if [ "$waited" -ge $((START_TIMEOUT_S * 5)) ]; then
      echo "the $name node did not start within ${START_TIMEOUT_S} s (log: $log)" >&2
      return 1
    fi
    sleep 0.2
    waited=$((waited + 1))
  done
}

# stop_node NAME: SIGTERM to the recorded PID (only if it still is a `ray start`), SIGKILL after 30 s
stop_node() {
  local file="$STATE_DIR/$1.pid"
  [ -f "$file" ] || return 0
  local pid
  pid="$(cat "$file")"
  if kill -0 "$pid" 2>/dev/null && tr '\0' ' ' <"/proc/$pid/cmdline" 2>/dev/null | grep -q "ray start"; then
    kill -TERM "$pid"
    for _ in $(seq 150); do
      kill -0 "$pid" 2>/dev/null || break
      sleep 0.2
    done
    kill -0 "$pid" 2>/dev/null && kill -KILL "$pid"
  fi
  rm -f "$file"
}

# `ray start` records the head's address for ray.init() to find: a stale one would send every
# embedded ray.init() on the machine to a dead cluster (`ray stop` removes it; so does this)
forget_address() {
  local current
  for current in "${RAY_TMPDIR:-/tmp}/ray/ray_current_cluster" "$TEMP_DIR/ray_current_cluster"; do
    if [ -f "$current" ] && grep -q ":$PORT\$" "$current"; then
      rm -f "$current"
    fi
  done
}

case "${1:-}" in
  start)
    if [ -f "$STATE_DIR/head.pid" ] && kill -0 "$(cat "$STATE_DIR/head.pid")" 2>/dev/null; then
      echo "a cluster started by this script already runs (PIDs in $STATE_DIR); stop it first" >&2
      exit 1
    fi
    mkdir -p "$STATE_DIR"
    [ -n "${RAY_AUTH_TOKEN:-}${RAY_AUTH_TOKEN_PATH:-}" ] || [ -f "$HOME/.ray/auth_token" ] \
      || "$RAY" get-auth-token --generate >/dev/null
    mkdir -p -m 700 "$PRIVATE"
    if [ ! -O "$PRIVATE" ] || [ -L "$PRIVATE" ]; then echo "$PRIVATE is not a directory of yours" >&2; exit 2; fi
    chmod 700 "$PRIVATE"
    if ! start_node head --head --node-ip-address=127.0.0.1 --port="$PORT" --num-cpus="$HEAD_CPUS" \
        --dashboard-host=127.0.0.1 --dashboard-port="$DASHBOARD_PORT" --ray-client-server-port="$CLIENT_PORT" \
        --dashboard-agent-listen-port="$AGENT_PORT_HEAD" --disable-usage-stats --temp-dir="$TEMP_DIR"; then
      stop_node head
      forget_address
      exit 1
    fi
    # the second node: its own raylet on the same machine, carrying the arena
    if ! start_node arena --address="127.0.0.1:$PORT" --node-ip-address=127.0.0.1 --num-cpus="$ARENA_CPUS" \
        --resources='{"arena": 1}' --dashboard-agent-listen-port="$AGENT_PORT_ARENA" --disable-usage-stats \
        --temp-dir="$TEMP_DIR"; then
      stop_node arena
      stop_node head
      forget_address
      exit 1
    fi
    token_env="RAY_AUTH_MODE=token${RAY_AUTH_TOKEN_PATH:+ RAY_AUTH_TOKEN_PATH=$RAY_AUTH_TOKEN_PATH}"
    echo "cluster up: --address 127.0.0.1:$PORT (dashboard http://127.0.0.1:$DASHBOARD_PORT)"
    echo "status:     $token_env $RAY status --address 127.0.0.1:$PORT"
    ;;
  stop)
    stop_node arena
    stop_node head
    # and any process left of this cluster: only those whose command line names its private temp dir
    pids=$(pgrep -f -- "$TEMP_DIR/" || true)
    [ -n "$pids" ] && kill $pids 2>/dev/null || true
    forget_address
    echo "stopped the nodes recorded in $STATE_DIR"
    ;;
  *)
    echo "usage: $0 start|stop" >&2
    exit 2
    ;;
esac
