#!/usr/bin/env bash
# CI step (separate from ./scripts/test.sh): builds the base image (if needed) and the images,
# runs a short compose benchmark to completion and checks the report folder.
#
#   deploy/test-compose.sh [--skip-build] [--fleet]
#
#   --skip-build   use the images as they are (fails if one is missing)
#   --fleet        also start the fleet (profile "fleet": POLICYSTOP_REPLICAS replicas of the
#                  server, default 2, the HAProxy balancer, client-2 through the balancer) and
#                  check client-2's report; then the failover drill (bench/failover.py, from this
#                  machine's .venv): 32 robots stream through the balancer, the last replica is
#                  killed with SIGKILL mid-episode and started again (report/failover.json)
# Environment:
#   BASE_IMAGE                    as for build-images.sh (default: the local debootstrap base)
#   POLICYSTOP_COMPOSE_TIMEOUT_S  bound on the compose run (default 2400 s)
#   POLICYSTOP_BUILD_TIMEOUT_S    bound on the image builds (default 3600 s; the first client build
#                                 downloads ~4 GB of wheels from PyPI)
#   POLICYSTOP_REPORT_DIR         where the report goes (default: a new folder under /tmp)
#   POLICYSTOP_PRESET, POLICYSTOP_TASKS, POLICYSTOP_SEED   passed to the benchmark (default smoke,
#                                 feeding, 0: every stage and report file in a few minutes;
#                                 POLICYSTOP_PRESET=small runs the README's main job in compose)
set -euo pipefail

DEPLOY="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
COMPOSE_TIMEOUT_S="${POLICYSTOP_COMPOSE_TIMEOUT_S:-2400}"
BUILD_TIMEOUT_S="${POLICYSTOP_BUILD_TIMEOUT_S:-3600}"
export POLICYSTOP_PRESET="${POLICYSTOP_PRESET:-smoke}"
PROJECT="${POLICYSTOP_COMPOSE_PROJECT:-policystop-test}"
export POLICYSTOP_CLIENT_IMAGE="${POLICYSTOP_CLIENT_IMAGE:-policystop/client:latest}"
export POLICYSTOP_SERVER_IMAGE="${POLICYSTOP_SERVER_IMAGE:-policystop/server:latest}"
export POLICYSTOP_BALANCER_IMAGE="${POLICYSTOP_BALANCER_IMAGE:-policystop/balancer:latest}"
SKIP_BUILD=0 FLEET=0
for arg in "$@"; do
  case "$arg" in
    --skip-build) SKIP_BUILD=1 ;;
    --fleet) FLEET=1 ;;
    *) echo "unknown argument $arg" >&2; exit 2 ;;
  esac
done

log() { printf '\033[1m[test-compose]\033[0m %s\n' "$*" >&2; }
fail() { log "FAILED: $*"; exit 1; }

if [ "$SKIP_BUILD" = 0 ]; then
  SERVER_IMAGE="$POLICYSTOP_SERVER_IMAGE" CLIENT_IMAGE="$POLICYSTOP_CLIENT_IMAGE" \
  BALANCER_IMAGE="$POLICYSTOP_BALANCER_IMAGE" \
    timeout "$BUILD_TIMEOUT_S" "$DEPLOY/build-images.sh" || fail "building the images"
fi
images=("$POLICYSTOP_SERVER_IMAGE" "$POLICYSTOP_CLIENT_IMAGE")
[ "$FLEET" = 1 ] && images+=("$POLICYSTOP_BALANCER_IMAGE")
for image in "${images[@]}"; do
  docker image inspect "$image" >/dev/null 2>&1 || fail "no image $image (run deploy/build-images.sh)"
done

files=(-f "$DEPLOY/docker-compose.yml")

if docker compose version >/dev/null 2>&1; then COMPOSE=(docker compose); else COMPOSE=(docker-compose); fi
profiles=()
up_args=()
if [ "$FLEET" = 1 ]; then
  profiles=(--profile fleet)
  up_args=(--scale "server=${POLICYSTOP_REPLICAS:-2}")
fi
compose() { "${COMPOSE[@]}" -p "$PROJECT" "${files[@]}" "${profiles[@]}" "$@"; }

export POLICYSTOP_REPORT_DIR="${POLICYSTOP_REPORT_DIR:-$(mktemp -d /tmp/policystop-compose-report.XXXXXX)}"
mkdir -p "$POLICYSTOP_REPORT_DIR"
REPORT="$(cd "$POLICYSTOP_REPORT_DIR" && pwd)"
export POLICYSTOP_REPORT_DIR="$REPORT"
log "preset $POLICYSTOP_PRESET, project $PROJECT, report $REPORT, bound ${COMPOSE_TIMEOUT_S} s"

followers=()
cleanup() {
  local pid
  for pid in "${followers[@]}"; do kill "$pid" 2>/dev/null || true; done
  compose down -v --remove-orphans >/dev/null 2>&1 || true
}
trap cleanup EXIT
compose down -v --remove-orphans >/dev/null 2>&1 || true

# `up --abort-on-container-exit` cannot be used: it aborts as soon as `prepare` exits (with 0, as
# it should). So: `up -d client` (it waits for prepare to complete and the server to be healthy,
# then starts the client), `docker wait` on the clients, logs followed meanwhile.
follow_prepare() {
  local cid=""
  while [ -z "$cid" ]; do sleep 1; cid="$(compose ps -q prepare 2>/dev/null || true)"; done
  docker logs -f "$cid" 2>&1 | sed -u 's/^/prepare | /'
}
follow_prepare & followers+=($!)

start=$SECONDS
clients=(client)
[ "$FLEET" = 1 ] && clients+=(client-2)
rc=0
timeout "$COMPOSE_TIMEOUT_S" "${COMPOSE[@]}" -p "$PROJECT" "${files[@]}" "${profiles[@]}" up -d "${up_args[@]}" "${clients[@]}" || rc=$?
if [ "$rc" != 0 ]; then
  compose logs --no-color --tail=50 || true
  [ "$rc" = 124 ] && fail "out of time (${COMPOSE_TIMEOUT_S} s) before the clients started"
  fail "compose up (prepare failed, or the server never became healthy)"
fi
log "prepare completed and the server is healthy after $(( SECONDS - start )) s; clients running"
compose logs -f --no-color server "${clients[@]}" & followers+=($!)

status=0
for service in "${clients[@]}"; do
  cid="$(compose ps -q "$service")"
  left=$(( COMPOSE_TIMEOUT_S - (SECONDS - start) ))
  [ "$left" -gt 0 ] || fail "out of time"
  code="$(timeout "$left" docker wait "$cid")" || fail "$service did not finish within the bound"
  log "$service exited with $code"
  [ "$code" = 0 ] || status=1
done
services=(server)
[ "$FLEET" = 1 ] && services+=(balancer)
for service in "${services[@]}"; do
  for cid in $(compose ps -q "$service"); do
    health="$(docker inspect -f '{{.State.Health.Status}}' "$cid")"
    log "$service ${cid:0:12} health at the end: $health"
    [ "$health" = healthy ] || status=1
  done
done
[ "$status" = 0 ] || fail "a client failed or the server is not healthy"

# The report folder.
check_report() { # dir
  local dir="$1"
  local kind
  for kind in md csv json png; do
    [ -n "$(find "$dir" -maxdepth 2 -name "*.$kind" -size +0 -print -quit)" ] \
      || fail "no .$kind file in $dir"
  done
  [ -s "$dir/summary.json" ] || fail "no summary.json in $dir"
  log "report $dir: $(find "$dir" -type f | wc -l) files"
}
check_report "$REPORT"
[ "$FLEET" = 1 ] && check_report "$REPORT/client-2"

if [ "$FLEET" = 1 ]; then
  ROOT="$(cd "$DEPLOY/.." && pwd)"
  PYTHON="${POLICYSTOP_PYTHON:-$ROOT/.venv/bin/python}"
  [ -x "$PYTHON" ] || fail "no $PYTHON for the failover drill (scripts/test.sh or the README's set-up makes it)"
  port="$(compose port balancer 50051 | awk -F: '{print $NF}')"
  replicas=($(compose ps -q server))
  [ "${#replicas[@]}" -ge 2 ] || fail "the fleet has ${#replicas[@]} server replica(s); the drill needs 2 or more"
  victim="${replicas[-1]}"
  # A replica's id (the policystop-replica header) is its host name: the container's.
  name="$(docker inspect -f '{{.Config.Hostname}}' "$victim")"
  log "failover drill through the balancer (127.0.0.1:$port): 32 robots over ${#replicas[@]} replicas, SIGKILL $name mid-episode"
  (cd "$ROOT" && timeout 600 "$PYTHON" -m bench.failover --target "127.0.0.1:$port" --victim "$name" \
      --kill "docker kill -s KILL $victim" --restart "docker start $victim" \
      --report "$REPORT/failover.json") || fail "the failover drill (report: $REPORT/failover.json)"
fi
log "OK: compose $POLICYSTOP_PRESET run completed in $(( SECONDS - start )) s; report in $REPORT"
