#!/usr/bin/env bash
# Builds the images of deploy/docker-compose.yml:
#   policystop/server:latest   policystop-server + the libtorch libraries it links + the health probe
#   policystop/client:latest   python3 + the pinned venv + the policystop package (stubs generated)
#   policystop/balancer:latest Debian's HAProxy + the health probe (profile "fleet")
#
#   deploy/build-images.sh                  base = policystop/base:bookworm, made here with
#                                           debootstrap + docker import (no registry needed)
#   BASE_IMAGE=debian:bookworm-slim deploy/build-images.sh
#                                           base = the public image (needs a registry)
#   deploy/build-images.sh server|client|balancer    one image only
#
# The server is not compiled inside Docker (that would need Rust in an image): the host's release
# build is staged, stripped, with the libraries `ldd` resolves into the torch wheel. By default it
# is target/release/policystop-server, brought up to date first by scripts/bootstrap.sh's
# build_server (cargo: seconds when nothing changed); POLICYSTOP_SERVER_BIN=PATH stages that
# binary as it is instead.
# Build contexts: deploy/.stage/{server,client,balancer} (git-ignored, rebuilt on every run).
# Environment: BASE_IMAGE, SERVER_IMAGE, CLIENT_IMAGE, BALANCER_IMAGE, POLICYSTOP_SERVER_BIN.
set -euo pipefail

DEPLOY="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
ROOT="$(cd "$DEPLOY/.." && pwd)"
STAGE="$DEPLOY/.stage"
LOCAL_BASE="${POLICYSTOP_BASE_IMAGE:-policystop/base:bookworm}"
BASE_IMAGE="${BASE_IMAGE:-$LOCAL_BASE}"
SERVER_IMAGE="${SERVER_IMAGE:-policystop/server:latest}"
CLIENT_IMAGE="${CLIENT_IMAGE:-policystop/client:latest}"
BALANCER_IMAGE="${BALANCER_IMAGE:-policystop/balancer:latest}"
SERVER_BIN="${POLICYSTOP_SERVER_BIN:-$ROOT/target/release/policystop-server}"
WHAT="${1:-all}"

log() { printf '\033[1m[build-images]\033[0m %s\n' "$*" >&2; }
size() { docker image inspect -f '{{.Size}}' "$1" | awk '{printf "%.0f MB", $1/1e6}'; }

if [ "$BASE_IMAGE" = "$LOCAL_BASE" ]; then
  POLICYSTOP_BASE_IMAGE="$LOCAL_BASE" "$DEPLOY/base/make-base-image.sh"
fi

PROBE="$ROOT/target/health-probe/release/policystop-health-probe"
build_probe() {
  log "building the health probe (standard library only)"
  cargo build --quiet --release --locked --offline --manifest-path "$DEPLOY/health-probe/Cargo.toml" \
    --target-dir "$ROOT/target/health-probe"
}

stage_balancer() {
  build_probe
  rm -rf "$STAGE/balancer" && mkdir -p "$STAGE/balancer/bin"
  cp "$PROBE" "$DEPLOY/balancer/grpc-health-check" "$STAGE/balancer/bin/"
  strip --strip-unneeded "$STAGE/balancer/bin/policystop-health-probe"
  cp "$DEPLOY/balancer/haproxy.cfg" "$STAGE/balancer/"
  log "staged balancer: $(du -sh "$STAGE/balancer" | cut -f1)"
}

stage_server() {
  if [ -z "${POLICYSTOP_SERVER_BIN:-}" ]; then
    # The workspace's release build, brought up to date (seconds when it already is).
    # shellcheck source=/dev/null
    (source "$ROOT/scripts/bootstrap.sh" && install_python_env && build_server)
  fi
  [ -x "$SERVER_BIN" ] || { log "no server binary $SERVER_BIN"; exit 1; }
  build_probe
  rm -rf "$STAGE/server" && mkdir -p "$STAGE/server/bin" "$STAGE/server/lib"
  cp "$SERVER_BIN" "$PROBE" "$STAGE/server/bin/"
  strip --strip-unneeded "$STAGE/server/bin/policystop-server"
  # Every library the loader resolves outside the system directories (libtorch_cpu, libc10,
  # libgomp from torch/lib; libcudart, libcupti from nvidia/cu13/lib), under its soname.
  local name path
  while read -r name path; do
    case "$path" in
      /lib/*|/lib64/*|/usr/lib/*|/usr/lib64/*|"") continue ;;
    esac
    cp -L "$path" "$STAGE/server/lib/$name"
    strip --strip-unneeded "$STAGE/server/lib/$name"
  done < <(ldd "$SERVER_BIN" | awk '$2 == "=>" && $3 ~ /^\// { print $1, $3 }')
  if ldd "$SERVER_BIN" | grep -q 'not found'; then
    ldd "$SERVER_BIN" >&2; log "unresolved libraries"; exit 1
  fi
  log "staged server: $(du -sh "$STAGE/server" | cut -f1) ($(ls "$STAGE/server/lib" | tr '\n' ' '))"
}

stage_client() {
  rm -rf "$STAGE/client" && mkdir -p "$STAGE/client/extra-ca"
  # Tracked and untracked-but-not-ignored files: no venv, build output or generated stubs.
  (cd "$ROOT" && git ls-files -co --exclude-standard -z client-py proto | xargs -0 tar -c) \
    | tar -x -C "$STAGE/client"
  # A TLS-intercepting egress proxy's CA (this machine has one): without it pip cannot reach PyPI.
  for ca in /usr/local/share/ca-certificates/*.crt; do
    [ -f "$ca" ] && cp "$ca" "$STAGE/client/extra-ca/"
  done
  echo "CA certificates added to the client image (may be empty)" > "$STAGE/client/extra-ca/README"
  log "staged client: $(du -sh "$STAGE/client" | cut -f1)"
}

build() { # image dockerfile context
  local start=$SECONDS
  log "docker build $1 (FROM $BASE_IMAGE)"
  docker build --force-rm --build-arg BASE_IMAGE="$BASE_IMAGE" \
    --build-arg POLICYSTOP_GIT_COMMIT="$(git -C "$ROOT" rev-parse HEAD 2>/dev/null || true)" \
    -t "$1" -f "$2" "$3"
  log "built $1 in $(( SECONDS - start )) s: $(size "$1")"
}

case "$WHAT" in
  all|server) stage_server; build "$SERVER_IMAGE" "$DEPLOY/server.Dockerfile" "$STAGE/server" ;;
esac
case "$WHAT" in
  all|client) stage_client; build "$CLIENT_IMAGE" "$DEPLOY/client.Dockerfile" "$STAGE/client" ;;
esac
case "$WHAT" in
  all|balancer) stage_balancer; build "$BALANCER_IMAGE" "$DEPLOY/balancer.Dockerfile" "$STAGE/balancer" ;;
esac
