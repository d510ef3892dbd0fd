"""The serving benchmark in one run: for every bundle of a models directory, the in-process Python
baselines, then the Rust server (default flags and each `--variant`) and the plain Python grpcio
server, both driven by the Rust load generator (`policystop-loadgen`); writes `results.json` (one
object per run) and `machine.json` to `--out` and rewrites the results section of BENCHMARKS.md.

    python -m bench.serving.run_all --models bench/out/models --out bench/out/results
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import socket
import subprocess
import sys
import time
from pathlib import Path

from bench.serving.baselines import inprocess, prefix_loop, streams
from bench.serving.report import write_benchmarks_md
from policystop.serve import LocalServer, free_port

REPO = Path(__file__).resolve().parents[2]


def wait_port(port: int, process: subprocess.Popen, timeout_s: float = 120.0) -> None:
    """Until the grpcio reference server listens (it has no health service to ask)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise RuntimeError(f"server exited with {process.returncode}")
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.2)
    raise TimeoutError(f"port {port} not listening after {timeout_s} s")


class Bench:
    def __init__(self, args: argparse.Namespace):
        self.args = args
        self.out = Path(args.out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.results: list[dict] = []
        self.loadgen = Path(args.loadgen)
        self.server_bin = Path(args.server_bin)

    def record(self, result: dict) -> dict:
        self.results.append(result)
        (self.out / "results.json").write_text(json.dumps(self.results, indent=1))
        print(json.dumps(result)[:400], flush=True)
        return result

    def start_rust(self, *extra: str) -> LocalServer:
        port = free_port()
        return LocalServer(self.args.models, self.out / f"rust-server-{port}.log",
                           binary=self.server_bin, port=port,
                           extra_args=("--max-sessions", "2048", *extra),
                           env={"RUST_LOG": "warn"}, start_timeout_s=180.0).start()

    def start_python(self) -> tuple[subprocess.Popen, str]:
        port = free_port()
        with open(self.out / f"grpcio-server-{port}.log", "wb") as log:
            process = subprocess.Popen(
                [sys.executable, "-m", "bench.serving.grpcio_server", "--models",
                 str(self.args.models), "--listen", f"127.0.0.1:{port}", "--threads", "1"],
                stdout=log, stderr=subprocess.STDOUT, cwd=REPO)
        wait_port(port, process)
        return process, f"127.0.0.1:{port}"

    def loadgen_run(self, target: str, pid: int, label: str, *command: str,
                    timeout_s: float = 600) -> dict:
        out = subprocess.run(
            [str(self.loadgen), "--target", f"http://{target}", "--server-pid", str(pid),
             "--label", label, *command], capture_output=True, text=True, timeout=timeout_s)
        if out.returncode != 0:
            return self.record({"mode": "loadgen_failed", "label": label, "command": command,
                                "stderr": out.stderr[-2000:]})
        result = json.loads(out.stdout.strip().splitlines()[-1])
        return self.record(result)

    @staticmethod
    def stop_python(process: subprocess.Popen) -> None:
        process.terminate()
        try:
            process.wait(15)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()

    def run(self) -> None:
        a = self.args
        detectors = sorted(p.name for p in Path(a.models).iterdir() if (p / "manifest.json").exists())
        if a.detectors:
            detectors = [d for d in detectors if d in a.detectors.split(",")]
        steps = str(a.steps)
        # (a) and (c): in-process Python
        for d in detectors:
            self.record(inprocess(Path(a.models) / d, a.inprocess_episodes, a.steps, 1, a.max_seconds))
            if streams(Path(a.models) / d):
                self.record(inprocess(Path(a.models) / d, a.inprocess_episodes, a.steps, 1,
                                      a.max_seconds, stream=True))
            self.record(prefix_loop(Path(a.models) / d, a.test_episodes, a.steps, 1,
                                    a.prefix_loop_seconds))
        # the Rust server, every configuration the report needs
        for config_name, extra in self.server_configs():
            server = self.start_rust(*extra)
            try:
                label = f"rust:{config_name}"
                for d in detectors:
                    run = lambda *c: self.loadgen_run(server.target, server.process.pid,  # noqa: E731
                                                      label, *c)
                    run("stop-check", "--detector", d, "--sessions", "1", "--episodes",
                        str(a.single_episodes), "--steps", steps, "--rate-hz", "0",
                        "--max-seconds", str(a.max_seconds))
                    if config_name != "default":
                        run("stop-check", "--detector", d, "--sessions", "64", "--steps", steps,
                            "--rate-hz", "10", "--warmup-episodes", "0",
                            "--max-seconds", str(a.steps / 10 + 15))
                        continue
                    for n in (64, 256):
                        run("stop-check", "--detector", d, "--sessions", str(n), "--steps", steps,
                            "--rate-hz", "10", "--warmup-episodes", "0",
                            "--max-seconds", str(a.steps / 10 + 15))
                    for n in a.saturation_sessions:
                        run("stop-check", "--detector", d, "--sessions", str(n), "--episodes", "50",
                            "--steps", steps, "--rate-hz", "0", "--warmup-episodes", "0",
                            "--max-seconds", str(a.saturation_seconds))
                    run("score-episodes", "--detector", d, "--episodes", str(a.test_episodes),
                        "--steps", steps, "--max-seconds", str(a.max_seconds * 2))
                    run("memory", "--detector", d, "--sessions", "512", "--steps", "1")
                    if d == "mlp_ensemble":  # cheapest module: 512 full episodes stay quick
                        run("memory", "--detector", d, "--sessions", "512", "--steps", steps)
            finally:
                server.stop(15)
        # (b) the Python grpcio server
        process, target = self.start_python()
        try:
            for d in detectors:
                run = lambda *c: self.loadgen_run(target, process.pid, "python-grpcio", *c)  # noqa: E731
                run("stop-check", "--detector", d, "--sessions", "1", "--episodes",
                    str(a.single_episodes), "--steps", steps, "--rate-hz", "0",
                    "--max-seconds", str(a.max_seconds))
                run("stop-check", "--detector", d, "--sessions", "64", "--steps", steps,
                    "--rate-hz", "10", "--warmup-episodes", "0", "--max-seconds", str(a.steps / 10 + 15))
                for n in a.saturation_sessions:
                    run("stop-check", "--detector", d, "--sessions", str(n), "--episodes", "50",
                        "--steps", steps, "--rate-hz", "0", "--warmup-episodes", "0",
                        "--max-seconds", str(a.saturation_seconds))
        finally:
            self.stop_python(process)
        meta = machine()
        (self.out / "machine.json").write_text(json.dumps(meta, indent=1))
        if a.benchmarks_md:
            write_benchmarks_md(Path(a.benchmarks_md), self.results, meta, a)

    def server_configs(self) -> list[tuple[str, list[str]]]:
        configs = [("default", [])]
        for spec in self.args.variant or []:
            name, _, flags = spec.partition("=")
            configs.append((name, flags.split()))
        return configs


def machine() -> dict:
    cpu = ""
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("model name"):
            cpu = line.split(":", 1)[1].strip()
            break
    return {"nproc": os.cpu_count(), "cpu_model": cpu, "uptime": subprocess.run(
        ["uptime"], capture_output=True, text=True).stdout.strip(),
        "python": platform.python_version(), "date": time.strftime("%Y-%m-%d %H:%M:%S %Z")}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="bench.serving.run_all", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--models", type=Path, required=True)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--detectors", default="", help="comma list; default all bundles")
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--server-bin", default=str(REPO / "target/release/policystop-server"))
    parser.add_argument("--loadgen", default=str(REPO / "target/release/policystop-loadgen"))
    parser.add_argument("--inprocess-episodes", type=int, default=10)
    parser.add_argument("--single-episodes", type=int, default=10)
    parser.add_argument("--test-episodes", type=int, default=200)
    parser.add_argument("--prefix-loop-seconds", type=float, default=15)
    parser.add_argument("--saturation-sessions", type=int, nargs="+", default=[8])
    parser.add_argument("--saturation-seconds", type=float, default=15)
    parser.add_argument("--max-seconds", type=float, default=60)
    parser.add_argument("--variant", action="append",
                        help="NAME=FLAGS: also measure one session with these server flags")
    parser.add_argument("--benchmarks-md", default=str(REPO / "BENCHMARKS.md"))
    Bench(parser.parse_args(argv)).run()
    return 0


if __name__ == "__main__":
    sys.exit(main())
