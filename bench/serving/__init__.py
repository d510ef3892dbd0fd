"""The serving benchmark behind BENCHMARKS.md (`./scripts/bench.sh`), one module per job:

- `baselines`: the Python baselines scored in-process (`inprocess`, `prefix-loop`);
- `grpcio_server`: a plain Python grpcio StopCheck server, the reference the Rust server is
  driven against by the same load generator;
- `run_all`: the driver (servers + load generator + baselines -> results.json + BENCHMARKS.md);
- `report`: the writer of BENCHMARKS.md's results section from results.json.
"""
