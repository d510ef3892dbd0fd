#!/usr/bin/env bash
# The whole test suite: lint, Rust unit tests, Python unit tests, end-to-end tests against the
# real server binary. Installs what it needs on first use.
source "$(dirname "$0")/bootstrap.sh"
install_python_env
install_system_packages
build_server
cd "$ROOT"
log "cargo clippy"
cargo clippy --release --locked --all-targets --quiet -- -D warnings
log "cargo test"
cargo test --release --locked --quiet
log "pytest: Python unit tests and end-to-end tests against the real server"
python -m pytest -q client-py/tests tests "$@"
