# Sourced by the other scripts: makes the pinned Python environment and builds the server.
# Idempotent: a stamp records what was installed, so a second run costs seconds.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="${POLICYSTOP_VENV:-$ROOT/.venv}"
PYTHON="${PYTHON:-python3}"

log() { printf '\033[1m[policystop]\033[0m %s\n' "$*" >&2; }

install_python_env() {
  if [ ! -x "$VENV/bin/python" ]; then
    log "creating the Python environment in $VENV"
    "$PYTHON" -m venv "$VENV"
  fi
  local want stamp="$VENV/.policystop-installed"
  want="$(cat "$ROOT/client-py/constraints.txt" "$ROOT/client-py/pyproject.toml" "$ROOT/client-py/setup.py" \
          "$ROOT"/proto/policystop/v1/*.proto | sha256sum | cut -c1-16)"
  if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ]; then
    return
  fi
  log "installing pinned Python packages (torch ${TORCH_VERSION:-2.13.0} is ~5 GB the first time)"
  "$VENV/bin/python" -m pip install --quiet --upgrade "pip==26.3" >/dev/null
  "$VENV/bin/pip" install --quiet -c "$ROOT/client-py/constraints.txt" setuptools grpcio-tools
  # No build isolation: the stub generator uses the pinned grpcio-tools installed above.
  "$VENV/bin/pip" install --quiet -c "$ROOT/client-py/constraints.txt" --no-build-isolation \
    -e "$ROOT/client-py[pipeline,dev]"
  echo "$want" > "$stamp"
}

# Debian packages the tests run for real: HAProxy, the fleet's balancer (tests/test_k8s_manifests.py
# checks its configuration with `haproxy -c`; bench/serving/fleet.py measures through it); Xvfb and
# xdotool, the X server and the key events client-py/tests/test_teleop.py drives `policystop teleop`'s
# pybullet window with, and the OpenGL that window draws with in software on a machine without a
# GPU (libGL, Mesa's GLX and its llvmpipe driver). Each missing one is installed; none missing costs
# a dpkg query per package.
SYSTEM_PACKAGES=(haproxy xvfb xdotool libgl1 libglx-mesa0 libgl1-mesa-dri)

install_system_packages() {
  local package missing=()
  for package in "${SYSTEM_PACKAGES[@]}"; do
    dpkg-query -W -f='${Status}' "$package" 2>/dev/null | grep -q "ok installed" || missing+=("$package")
  done
  [ "${#missing[@]}" -eq 0 ] && return 0
  local sudo=""; [ "$(id -u)" = 0 ] || sudo="sudo"
  log "installing ${missing[*]} (Debian's packages)"
  $sudo apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
}

build_server() {
  log "building policystop-server (release)"
  # torch-sys finds libtorch through the python3 on PATH (LIBTORCH_USE_PYTORCH).
  (cd "$ROOT" && PATH="$VENV/bin:$PATH" LIBTORCH_USE_PYTORCH=1 cargo build --release --locked --quiet)
}

export POLICYSTOP_SERVER_BIN="$ROOT/target/release/policystop-server"
export PATH="$VENV/bin:$PATH"
export LIBTORCH_USE_PYTORCH=1
