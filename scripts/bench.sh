#!/usr/bin/env bash
# The serving benchmark (bench/serving/) in one command: builds the server and the load generator,
# makes the benchmark bundles (bench/make_bench_bundles.sh: every detector kind and the two
# combinations, briefly trained, obs 25 / act 7 / horizon 200; plan_forecast's steps also carry the
# policy's plan of 8 actions), runs the load generator against the Rust server and
# against a plain Python grpcio server, runs the in-process Python baselines, and rewrites the
# results section of BENCHMARKS.md. Two server variants run besides the defaults: `before` (no
# batching, profiling executor on: the server before the serving work) and `every5`
# (`--score-every 5` for the detectors without a streaming window, an option that costs up to 4
# steps of detection delay). Extra arguments go to `bench.serving.run_all`
# (e.g. --detectors mlp_ensemble,tranad).
set -euo pipefail
cd "$(dirname "$0")/.."
export PATH="$PWD/.venv/bin:$PATH" LIBTORCH_USE_PYTORCH=1
cargo build --release -p policystop-server -p policystop-loadgen
bench/make_bench_bundles.sh bench/out
.venv/bin/python -m bench.serving.run_all --models bench/out/models \
    --out bench/out/results --benchmarks-md BENCHMARKS.md \
    --variant "before=--max-batch 1 --jit-profiling true" --variant "every5=--score-every 5" "$@"
